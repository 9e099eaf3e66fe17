"""systemd unit files: the syntax (line continuations, repeated keys, specifiers, time spans), the parsed
`Unit`, loading from deploy/systemd/ and the dependency start order. No processes are started here
(runtime/supervisor.py does that); runtime/launcher.py is the `mimir launch` command."""


from __future__ import annotations

import dataclasses
import math
import re
import shlex
import signal
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.placement import Placement, make_placement, parse_cpu_list, parse_nice, parse_policy, parse_priority

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_UNITS_DIR = REPO_ROOT / "deploy" / "systemd"

# systemd's compiled-in defaults (systemd-system.conf(5)).
DEFAULT_TIMEOUT_START_S = 90.0
DEFAULT_TIMEOUT_STOP_S = 90.0
DEFAULT_RESTART_S = 0.1
DEFAULT_START_LIMIT_INTERVAL_S = 10.0
DEFAULT_START_LIMIT_BURST = 5

RESTART_POLICIES = ("no", "always", "on-success", "on-failure", "on-abnormal", "on-watchdog", "on-abort")
SERVICE_TYPES = ("notify", "simple", "exec")


_TIME_UNITS = {
    "us": 1e-6, "usec": 1e-6, "µs": 1e-6,
    "ms": 1e-3, "msec": 1e-3,
    "s": 1.0, "sec": 1.0, "second": 1.0, "seconds": 1.0,
    "m": 60.0, "min": 60.0, "minute": 60.0, "minutes": 60.0,
    "h": 3600.0, "hr": 3600.0, "hour": 3600.0, "hours": 3600.0,
    "d": 86400.0, "day": 86400.0, "days": 86400.0,
    "w": 604800.0, "week": 604800.0, "weeks": 604800.0,
}
_TIME_TOKEN = re.compile(r"\s*([0-9]*\.?[0-9]+)\s*([a-zµ]*)", re.IGNORECASE)



def parse_timespan(text: str) -> float:
    """systemd.time(7) span -> seconds: "5", "500ms", "1min 30s", "infinity" (math.inf)."""
    value = text.strip()
    if value == "":
        raise ValueError("empty time span")
    if value == "infinity":
        return math.inf
    total = 0.0
    pos = 0
    while pos < len(value):
        match = _TIME_TOKEN.match(value, pos)
        if match is None or match.end() == pos:
            raise ValueError(f"invalid time span {text!r}")
        unit = match.group(2).lower() or "s"
        if unit not in _TIME_UNITS:
            raise ValueError(f"invalid time unit {match.group(2)!r} in time span {text!r}")
        total += float(match.group(1)) * _TIME_UNITS[unit]
        pos = match.end()
        while pos < len(value) and value[pos].isspace():
            pos += 1
    return total


def parse_unit_text(text: str, origin: str = "<unit>") -> dict[str, list[tuple[str, str]]]:
    """systemd.syntax(7): sections -> ordered (key, value) assignments, repeated keys kept in order.

    Comments are whole lines starting with # or ;, a trailing backslash continues the line (comment lines
    inside a continuation are skipped), and values keep inline '#' (systemd does not strip them).
    """
    sections: dict[str, list[tuple[str, str]]] = {}
    current: list[tuple[str, str]] | None = None
    pending = ""
    pending_line = 0
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if pending and line.startswith(("#", ";")):
            continue
        if not pending and (not line or line.startswith(("#", ";"))):
            continue
        if line.endswith("\\"):
            if not pending:
                pending_line = number
            pending += line[:-1] + " "
            continue
        if pending:
            line = pending + line
            number = pending_line
            pending = ""
        if line.startswith("["):
            if not line.endswith("]") or len(line) < 3:
                raise ValueError(f"{origin}:{number}: malformed section header {line!r}")
            current = sections.setdefault(line[1:-1], [])
            continue
        if current is None:
            raise ValueError(f"{origin}:{number}: assignment outside of a section: {line!r}")
        key, sep, value = line.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{origin}:{number}: expected KEY=VALUE, got {line!r}")
        current.append((key.strip(), value.strip()))
    if pending:
        current_section = current if current is not None else []
        key, sep, value = pending.strip().partition("=")
        if not sep:
            raise ValueError(f"{origin}: file ends inside a line continuation")
        current_section.append((key.strip(), value.strip()))
    return sections


def _last(assignments: list[tuple[str, str]], key: str) -> str | None:
    value = None
    for k, v in assignments:
        if k == key:
            value = v
    return value


def _list(assignments: list[tuple[str, str]], key: str) -> list[str]:
    """A whitespace-separated list key where repeats accumulate and an empty value resets."""
    items: list[str] = []
    for k, v in assignments:
        if k == key:
            if v == "":
                items = []
            else:
                items.extend(v.split())
    return items


def _bool(text: str, key: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "yes", "y", "true", "t", "on"):
        return True
    if lowered in ("0", "no", "n", "false", "f", "off"):
        return False
    raise ValueError(f"{key}= expects a boolean, got {text!r}")


def _signal(text: str, key: str) -> int:
    name = text.strip().upper()
    if name.isdigit():
        return int(name)
    if not name.startswith("SIG"):
        name = "SIG" + name
    try:
        return int(signal.Signals[name])
    except KeyError:
        raise ValueError(f"{key}= names an unknown signal {text!r}") from None


@dataclass(frozen=True)
class Unit:
    """One parsed unit: a service the supervisor runs, or a target that only groups others."""

    name: str
    path: Path | None
    kind: str  # "service" | "target"
    description: str = ""
    after: tuple[str, ...] = ()
    before: tuple[str, ...] = ()
    requires: tuple[str, ...] = ()
    wants: tuple[str, ...] = ()
    binds_to: tuple[str, ...] = ()
    part_of: tuple[str, ...] = ()
    start_limit_interval_s: float = DEFAULT_START_LIMIT_INTERVAL_S
    start_limit_burst: int = DEFAULT_START_LIMIT_BURST
    type: str = "simple"
    exec_start: str = ""
    exec_ignore_failure: bool = False
    environment: tuple[tuple[str, str], ...] = ()
    environment_files: tuple[str, ...] = ()
    working_directory: str | None = None
    restart: str = "no"
    restart_s: float = DEFAULT_RESTART_S
    timeout_start_s: float = DEFAULT_TIMEOUT_START_S
    timeout_stop_s: float = DEFAULT_TIMEOUT_STOP_S
    timeout_abort_s: float | None = None
    watchdog_s: float = 0.0
    kill_signal: int = int(signal.SIGTERM)
    watchdog_signal: int = int(signal.SIGABRT)
    send_sigkill: bool = True
    notify_access: str = "main"
    success_exit_status: tuple[int, ...] = ()
    limit_core: str | None = None
    state_directory: tuple[str, ...] = ()
    runtime_directory: tuple[str, ...] = ()
    runtime_directory_mode: int = 0o755  # RuntimeDirectoryMode= (systemd's default 0755)
    logs_directory: tuple[str, ...] = ()
    wanted_by: tuple[str, ...] = ()
    # CPUAffinity= / Nice= / CPUSchedulingPolicy= / CPUSchedulingPriority= (runtime/placement.py applies them)
    placement: Placement = Placement()
    extra_args: tuple[str, ...] = ()  # appended by a launch profile; not a systemd key

    @property
    def prefix(self) -> str:
        """Name without type suffix and instance (%p)."""
        stem = self.name.rsplit(".", 1)[0]
        return stem.split("@", 1)[0]

    @property
    def instance(self) -> str:
        """Instance string of a template instance (%i), '' for a plain unit."""
        stem = self.name.rsplit(".", 1)[0]
        return stem.split("@", 1)[1] if "@" in stem else ""

    def with_overrides(self, extra_args: Sequence[str] = (), env: Mapping[str, str] | None = None) -> Unit:
        """A copy with profile arguments appended to ExecStart and environment overrides added last."""
        merged = dict(self.environment)
        merged.update(env or {})
        return dataclasses.replace(
            self,
            extra_args=self.extra_args + tuple(extra_args),
            environment=tuple(merged.items()),
        )


def _parse_environment(values: Iterable[str], origin: str) -> tuple[tuple[str, str], ...]:
    env: dict[str, str] = {}
    for value in values:
        if value == "":
            env = {}
            continue
        for word in shlex.split(value):
            key, sep, val = word.partition("=")
            if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key):
                raise ValueError(f"{origin}: Environment= entry {word!r} is not VAR=value")
            env[key] = val
    return tuple(env.items())


def parse_unit(text: str, name: str, path: Path | None = None) -> Unit:
    """Build a Unit from unit-file text; `name` decides the kind (.service/.target) and %i."""
    origin = str(path) if path else name
    if name.endswith(".service"):
        kind = "service"
    elif name.endswith(".target"):
        kind = "target"
    else:
        raise ValueError(f"{origin}: only .service and .target units are supported")
    sections = parse_unit_text(text, origin)
    unit_sec = sections.get("Unit", [])
    svc = sections.get("Service", [])
    install = sections.get("Install", [])
    if kind == "service" and "Service" not in sections:
        raise ValueError(f"{origin}: a .service unit needs a [Service] section")

    def timespan(assignments: list[tuple[str, str]], key: str, default: float) -> float:
        value = _last(assignments, key)
        if value is None or value == "":
            return default
        try:
            span = parse_timespan(value)
        except ValueError as exc:
            raise ValueError(f"{origin}: {key}=: {exc}") from None
        return span

    # StartLimit* belong in [Unit] (v229+); the old [Service] spelling is accepted as systemd does.
    limit_interval = timespan(svc, "StartLimitInterval", DEFAULT_START_LIMIT_INTERVAL_S)
    limit_interval = timespan(unit_sec, "StartLimitIntervalSec", limit_interval)
    burst_text = _last(unit_sec, "StartLimitBurst") or _last(svc, "StartLimitBurst")
    try:
        burst = int(burst_text) if burst_text else DEFAULT_START_LIMIT_BURST
    except ValueError:
        raise ValueError(f"{origin}: StartLimitBurst= expects an integer, got {burst_text!r}") from None

    fields: dict[str, Any] = dict(
        name=name,
        path=path,
        kind=kind,
        description=_last(unit_sec, "Description") or "",
        after=tuple(_list(unit_sec, "After")),
        before=tuple(_list(unit_sec, "Before")),
        requires=tuple(_list(unit_sec, "Requires")),
        wants=tuple(_list(unit_sec, "Wants")),
        binds_to=tuple(_list(unit_sec, "BindsTo")),
        part_of=tuple(_list(unit_sec, "PartOf")),
        start_limit_interval_s=limit_interval,
        start_limit_burst=burst,
        wanted_by=tuple(_list(install, "WantedBy")),
    )
    if kind == "target":
        return Unit(**fields)

    service_type = _last(svc, "Type") or "simple"
    if service_type not in SERVICE_TYPES:
        raise ValueError(f"{origin}: Type={service_type} is not supported (use one of {', '.join(SERVICE_TYPES)})")
    exec_lines = [v for k, v in svc if k == "ExecStart"]
    exec_lines = exec_lines[len(exec_lines) - exec_lines[::-1].index(""):] if "" in exec_lines else exec_lines
    if len(exec_lines) != 1:
        raise ValueError(f"{origin}: exactly one ExecStart= is required for Type={service_type}, "
                         f"found {len(exec_lines)}")
    exec_start = exec_lines[0]
    ignore_failure = False
    while exec_start[:1] in ("-", "+", "!", ":", "@"):
        if exec_start[0] == "@":
            raise ValueError(f"{origin}: the '@' ExecStart= prefix is not supported")
        ignore_failure = ignore_failure or exec_start[0] == "-"
        exec_start = exec_start[1:]
    if not exec_start.strip():
        raise ValueError(f"{origin}: ExecStart= is empty")

    restart = _last(svc, "Restart") or "no"
    if restart not in RESTART_POLICIES:
        raise ValueError(f"{origin}: Restart={restart} is not one of {', '.join(RESTART_POLICIES)}")
    notify_access = _last(svc, "NotifyAccess") or "main"
    if notify_access not in ("none", "main", "exec", "all"):
        raise ValueError(f"{origin}: NotifyAccess={notify_access} is not none|main|exec|all")
    timeout_all = _last(svc, "TimeoutSec")
    base_timeout = parse_timespan(timeout_all) if timeout_all else DEFAULT_TIMEOUT_START_S
    timeout_start = timespan(svc, "TimeoutStartSec", base_timeout)
    timeout_stop = timespan(svc, "TimeoutStopSec", base_timeout if timeout_all else DEFAULT_TIMEOUT_STOP_S)
    abort_text = _last(svc, "TimeoutAbortSec")
    success_status: list[int] = []
    for word in _list(svc, "SuccessExitStatus"):
        if word.isdigit():
            success_status.append(int(word))
        else:
            success_status.append(-_signal(word, "SuccessExitStatus"))
    if timeout_start == 0:
        timeout_start = math.inf
    if timeout_stop == 0:
        timeout_stop = math.inf
    fields.update(
        type=service_type,
        exec_start=exec_start.strip(),
        exec_ignore_failure=ignore_failure,
        environment=_parse_environment([v for k, v in svc if k == "Environment"], origin),
        environment_files=tuple(v for k, v in svc if k == "EnvironmentFile" and v),
        working_directory=_last(svc, "WorkingDirectory") or None,
        restart=restart,
        restart_s=timespan(svc, "RestartSec", DEFAULT_RESTART_S),
        timeout_start_s=timeout_start,
        timeout_stop_s=timeout_stop,
        timeout_abort_s=parse_timespan(abort_text) if abort_text else None,
        watchdog_s=timespan(svc, "WatchdogSec", 0.0),
        kill_signal=_signal(_last(svc, "KillSignal") or "SIGTERM", "KillSignal"),
        watchdog_signal=_signal(_last(svc, "WatchdogSignal") or "SIGABRT", "WatchdogSignal"),
        send_sigkill=_bool(_last(svc, "SendSIGKILL") or "yes", "SendSIGKILL"),
        notify_access=notify_access,
        success_exit_status=tuple(success_status),
        limit_core=_last(svc, "LimitCORE") or None,
        state_directory=tuple(_list(svc, "StateDirectory")),
        runtime_directory=tuple(_list(svc, "RuntimeDirectory")),
        runtime_directory_mode=_mode(_last(svc, "RuntimeDirectoryMode") or "0755", origin),
        logs_directory=tuple(_list(svc, "LogsDirectory")),
        placement=_placement(svc, origin),
    )
    return Unit(**fields)


def _placement(svc: list[tuple[str, str]], origin: str) -> Placement:
    """CPUAffinity= accumulates over repeats (an empty value resets, as in systemd); the others: the last wins."""
    cpus: set[int] | None = None
    for k, v in svc:
        if k == "CPUAffinity":
            if v == "":
                cpus = None
                continue
            try:
                cpus = (cpus or set()) | set(parse_cpu_list(v))
            except ValueError as exc:
                raise ValueError(f"{origin}: {exc}") from None
    nice, policy, priority = (_last(svc, key) for key in ("Nice", "CPUSchedulingPolicy", "CPUSchedulingPriority"))
    try:
        return make_placement(
            None if cpus is None else tuple(sorted(cpus)),
            parse_nice(nice) if nice else None,
            parse_policy(policy) if policy else None,
            parse_priority(priority) if priority else None,
        )
    except ValueError as exc:
        raise ValueError(f"{origin}: {exc}") from None


def _mode(text: str, origin: str) -> int:
    """An octal file mode such as 0700 (RuntimeDirectoryMode=)."""
    if not re.fullmatch(r"[0-7]{3,4}", text):
        raise ValueError(f"{origin}: RuntimeDirectoryMode={text!r} is not an octal mode like 0700")
    return int(text, 8)


def load_unit(units_dir: Path, name: str) -> Unit:
    """Read `name` from units_dir; `foo@bar.service` falls back to the template `foo@.service`."""
    path = units_dir / name
    if not path.is_file() and "@" in name:
        prefix, rest = name.split("@", 1)
        path = units_dir / f"{prefix}@.{rest.rsplit('.', 1)[1]}"
    if not path.is_file():
        raise FileNotFoundError(f"unit {name} not found in {units_dir}")
    return parse_unit(path.read_text(encoding="utf-8"), name, path)


def load_units(units_dir: Path, names: Iterable[str]) -> list[Unit]:
    """Load the named units, expanding targets into the services they Want=/Require=.

    Services reachable through Wants=/Requires= of a *target* are pulled in (that is how `mimir.target`
    groups the stack); a service's own Wants= of a unit not named is left out, so a profile decides.
    """
    loaded: dict[str, Unit] = {}
    queue = list(names)
    while queue:
        name = queue.pop(0)
        if name in loaded:
            continue
        unit = load_unit(units_dir, name)
        loaded[name] = unit
        if unit.kind == "target":
            queue.extend(unit.wants + unit.requires)
    return [u for u in loaded.values() if u.kind == "service"]


def start_order(units: Sequence[Unit]) -> list[str]:
    """Topological order by After=/Before= among the given units (stable: ties keep input order).

    Ordering against a unit that is not loaded is a no-op, as in systemd; a cycle is an error.
    """
    names = [u.name for u in units]
    known = set(names)
    edges: dict[str, set[str]] = {n: set() for n in names}  # n -> units that must start before n
    for u in units:
        for dep in u.after:
            if dep in known and dep != u.name:
                edges[u.name].add(dep)
        for later in u.before:
            if later in known and later != u.name:
                edges[later].add(u.name)
    order: list[str] = []
    remaining = list(names)
    while remaining:
        ready = [n for n in remaining if edges[n] <= set(order)]
        if not ready:
            raise ValueError("ordering cycle between units: " + ", ".join(sorted(remaining)))
        order.append(ready[0])
        remaining.remove(ready[0])
    return order
