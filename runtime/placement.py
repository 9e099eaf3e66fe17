"""CPU placement of a unit: systemd's `CPUAffinity=`, `Nice=`, `CPUSchedulingPolicy=` and `CPUSchedulingPriority=`
(systemd.exec(5)), parsed from the unit file and applied to the child before it execs the service.

On two shared cores the planner and the guidance fight each other and every other job for the same core, and
the tails of the transport and of the plan collapse (issue 14). The units declare where each process runs;
under systemd systemd applies it, under `mimir launch` the supervisor starts the unit through
`python -m runtime.placement ... -- ARGV`, which applies the settings to itself (one thread, so every thread the
service starts later inherits them) and execs ARGV in place (same pid, same process group).

Invalid values are refused when the unit is parsed, with one line. Settings the machine does not allow (a
negative Nice= or a real-time policy without CAP_SYS_NICE, CPUs this machine does not have) give one warning
line on stderr and the service starts with what it inherited, as a service must still run on a laptop.

Pinning and the real-time policy go together (issue 26): pinned to one core at nice 0 a service cannot move
away from a busy loop on that core, so pinning without SCHED_RR made the guidance transport tail worse than no
placement at all. `without_unpermitted_realtime` therefore checks once, at launch, whether the real-time policy
is permitted (tried on a short-lived thread of the launcher itself) and, when it is not, drops both from every
placement that asks for it, with one warning line naming what to grant.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

POLICIES = {
    "other": os.SCHED_OTHER,
    "batch": os.SCHED_BATCH,
    "idle": os.SCHED_IDLE,
    "fifo": os.SCHED_FIFO,
    "rr": os.SCHED_RR,
}
REALTIME_POLICIES = ("fifo", "rr")
MAX_CPU = 4095


@dataclass(frozen=True)
class Placement:
    """CPU placement of one process; None leaves a setting as inherited."""

    cpus: tuple[int, ...] | None = None
    nice: int | None = None
    policy: str | None = None
    priority: int | None = None

    def empty(self) -> bool:
        return self.cpus is None and self.nice is None and self.policy is None and self.priority is None

    def argv(self) -> list[str]:
        """Arguments of `python -m runtime.placement` for this placement."""
        out: list[str] = []
        if self.cpus is not None:
            out += ["--cpus", ",".join(map(str, self.cpus))]
        if self.nice is not None:
            out += ["--nice", str(self.nice)]
        if self.policy is not None:
            out += ["--policy", self.policy]
        if self.priority is not None:
            out += ["--priority", str(self.priority)]
        return out

    def describe(self) -> str:
        parts = []
        if self.cpus is not None:
            parts.append(f"CPUAffinity={' '.join(map(str, self.cpus))}")
        if self.nice is not None:
            parts.append(f"Nice={self.nice}")
        if self.policy is not None:
            parts.append(f"CPUSchedulingPolicy={self.policy}")
        if self.priority is not None:
            parts.append(f"CPUSchedulingPriority={self.priority}")
        return " ".join(parts) or "inherited"


def parse_cpu_list(text: str) -> tuple[int, ...]:
    """systemd's CPU list: indices and ranges separated by spaces or commas ("0 1", "0,2-3") -> sorted indices."""
    cpus: set[int] = set()
    words = text.replace(",", " ").split()
    if not words:
        raise ValueError(f"CPUAffinity={text!r} names no CPU (e.g. CPUAffinity=0 or 0-1)")
    for word in words:
        lo, sep, hi = word.partition("-")
        try:
            first, last = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise ValueError(f"CPUAffinity={text!r}: {word!r} is not a CPU index or range (e.g. 0 or 0-3)") from None
        if first < 0 or last < first or last > MAX_CPU:
            raise ValueError(f"CPUAffinity={text!r}: {word!r} is not a valid CPU range (0..{MAX_CPU}, low-high)")
        cpus.update(range(first, last + 1))
    return tuple(sorted(cpus))


def parse_nice(text: str) -> int:
    """Nice= is an integer from -20 (highest priority) to 19 (lowest)."""
    try:
        value = int(text.strip())
    except ValueError:
        raise ValueError(f"Nice={text!r} is not an integer between -20 and 19") from None
    if not -20 <= value <= 19:
        raise ValueError(f"Nice={text!r} is not an integer between -20 and 19")
    return value


def parse_policy(text: str) -> str:
    value = text.strip().lower()
    if value not in POLICIES:
        raise ValueError(f"CPUSchedulingPolicy={text!r} is not one of {', '.join(POLICIES)}")
    return value


def parse_priority(text: str) -> int:
    """CPUSchedulingPriority= is 1..99 for the real-time policies (systemd.exec(5)); 0 is the only other value."""
    try:
        value = int(text.strip())
    except ValueError:
        raise ValueError(f"CPUSchedulingPriority={text!r} is not an integer between 1 and 99") from None
    if not 0 <= value <= 99:
        raise ValueError(f"CPUSchedulingPriority={text!r} is not an integer between 1 and 99")
    return value


def make_placement(
    cpus: tuple[int, ...] | None, nice: int | None, policy: str | None, priority: int | None
) -> Placement:
    """A checked Placement: a priority > 0 needs a real-time policy, and a real-time policy gets priority 1
    when none is given (as chrt does; the kernel refuses 0 there)."""
    if priority is not None and priority > 0 and policy not in REALTIME_POLICIES:
        raise ValueError(
            f"CPUSchedulingPriority={priority} needs CPUSchedulingPolicy=fifo or rr, got {policy or 'none'}"
        )
    if policy in REALTIME_POLICIES and not priority:
        priority = 1
    return Placement(cpus, nice, policy, priority)


def apply(placement: Placement, pid: int = 0, *, warn: bool = True) -> list[str]:
    """Apply a placement to the thread `pid` (0: the calling thread); -> the warnings (also printed to stderr).

    On Linux affinity, nice and policy are per thread and inherited by threads and processes created later,
    which is why the wrapper applies them before exec, while the process still has one thread."""
    warnings: list[str] = []
    if placement.cpus is not None:
        available = os.sched_getaffinity(pid) | set(range(os.cpu_count() or 1))
        usable = set(placement.cpus) & available
        missing = sorted(set(placement.cpus) - usable)
        if not usable:
            warnings.append(
                f"CPUAffinity={' '.join(map(str, placement.cpus))}: no such CPU on this machine "
                f"(it has {os.cpu_count()}); keeping the inherited affinity"
            )
        else:
            if missing:
                warnings.append(f"CPUAffinity: CPUs {missing} do not exist here; using {sorted(usable)}")
            try:
                os.sched_setaffinity(pid, usable)
            except OSError as exc:
                warnings.append(
                    f"CPUAffinity={sorted(usable)} not applied ({exc.strerror}); keeping the inherited affinity"
                )
    if placement.nice is not None:
        try:
            os.setpriority(os.PRIO_PROCESS, pid, placement.nice)
        except OSError as exc:
            warnings.append(
                f"Nice={placement.nice} not permitted ({exc.strerror}; needs CAP_SYS_NICE to go below "
                f"the inherited nice); keeping nice {os.getpriority(os.PRIO_PROCESS, pid)}"
            )
    if placement.policy is not None:
        prio = placement.priority or 0
        try:
            os.sched_setscheduler(pid, POLICIES[placement.policy], os.sched_param(prio))
        except OSError as exc:
            warnings.append(
                f"CPUSchedulingPolicy={placement.policy} (priority {prio}) not permitted "
                f"({exc.strerror}); continuing with the inherited policy"
            )
    if warn:
        for line in warnings:
            print(f"mimir placement: warning: {line}", file=sys.stderr, flush=True)
    return warnings


def apply_to_process(placement: Placement, pid: int) -> list[str]:
    """Apply to every thread of a running process (the benches place themselves and processes they started)."""
    warnings: list[str] = []
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        tids = [pid]
    for tid in tids:
        try:
            warnings += apply(placement, tid, warn=False)
        except ProcessLookupError:
            continue  # the thread ended meanwhile
    return sorted(set(warnings))


GRANT = ("grant CAP_SYS_NICE (AmbientCapabilities=CAP_SYS_NICE, or `setcap cap_sys_nice+ep` on the "
         "interpreter) or an RLIMIT_RTPRIO of at least {priority} (LimitRTPRIO=), or let systemd run the units as root")


def realtime_permitted(priority: int = 1) -> bool:
    """Whether this process may take SCHED_RR at `priority`: tried on a short-lived thread of its own (the
    policy is per thread, so the caller keeps its own), which answers for root, CAP_SYS_NICE, RLIMIT_RTPRIO
    and a container or cgroup that forbids real-time scheduling alike."""
    answer: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
            answer.append(True)
        except OSError:
            answer.append(False)

    thread = threading.Thread(target=probe, name="rt-probe", daemon=True)
    thread.start()
    thread.join(timeout=5.0)
    return bool(answer and answer[0])


def without_unpermitted_realtime(
    placements: Mapping[str, Placement], permitted: bool | None = None
) -> tuple[dict[str, Placement], str | None]:
    """The placements to apply, and the warning line when they differ from those asked for.

    When a placement asks for a real-time policy and this process may not take it (`permitted`: the answer of
    realtime_permitted at the highest priority asked, unless given), neither that policy nor its CPU pinning
    is applied (Nice= still is): pinned without the policy a service is worse off than unplaced."""
    asking = {name: p for name, p in placements.items() if p.policy in REALTIME_POLICIES}
    if not asking:
        return dict(placements), None
    priority = max(p.priority or 1 for p in asking.values())
    if permitted is None:
        permitted = realtime_permitted(priority)
    if permitted:
        return dict(placements), None
    out = dict(placements)
    for name, p in asking.items():
        out[name] = dataclasses.replace(p, cpus=None, policy=None, priority=None)
    policies = "/".join(sorted({str(p.policy) for p in asking.values()}))
    warning = (f"mimir placement: warning: CPUSchedulingPolicy={policies} (priority {priority}) is not permitted "
               f"for this user, so neither it nor the CPU pinning of {', '.join(sorted(asking))} is applied "
               f"(pinning alone makes the latency tail worse); to get both, {GRANT.format(priority=priority)}")
    return out, warning


def current(pid: int = 0) -> Placement:
    """The placement a thread runs with now (what a test or a bench checks after applying one)."""
    policy = {v: k for k, v in POLICIES.items()}.get(os.sched_getscheduler(pid) & 0xFF, "other")
    return Placement(
        tuple(sorted(os.sched_getaffinity(pid))),
        os.getpriority(os.PRIO_PROCESS, pid),
        policy,
        os.sched_getparam(pid).sched_priority,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m runtime.placement [--cpus L] [--nice N] [--policy P] [--priority N] -- ARGV...`: apply, exec."""
    args = list(sys.argv[1:] if argv is None else argv)
    if "--" not in args:
        print("mimir placement: usage: python -m runtime.placement [options] -- PROGRAM [ARGS...]", file=sys.stderr)
        return 2
    split = args.index("--")
    own, command = args[:split], args[split + 1 :]
    parser = argparse.ArgumentParser(prog="python -m runtime.placement")
    parser.add_argument("--cpus", default=None)
    parser.add_argument("--nice", default=None)
    parser.add_argument("--policy", default=None)
    parser.add_argument("--priority", default=None)
    opts = parser.parse_args(own)
    if not command:
        print("mimir placement: no program to run after --", file=sys.stderr)
        return 2
    try:
        placement = make_placement(
            None if opts.cpus is None else parse_cpu_list(opts.cpus),
            None if opts.nice is None else parse_nice(opts.nice),
            None if opts.policy is None else parse_policy(opts.policy),
            None if opts.priority is None else parse_priority(opts.priority),
        )
    except ValueError as exc:
        print(f"mimir placement: {exc}", file=sys.stderr)
        return 2
    apply(placement)
    try:
        os.execvp(command[0], command)
    except OSError as exc:
        print(f"mimir placement: cannot run {command[0]}: {exc.strerror}", file=sys.stderr)
        return 127
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main())
