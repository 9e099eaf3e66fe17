"""Soak runner: the full stack (recorder, slow guidance, fast planner) under the Supervisor with stand-in models and
a synthetic realtime world for N minutes; reports RSS (VmRSS from /proc/<pid>/status) of every process at start
and end, restarts, plans received and guidance modes.

    mimir soak --standins [--minutes 5] [--rate 8] [--json PATH]   (the CLI entry is in mimir/longrun.py)

The stand-in models come from `mimir.standins`; the world is this process, publishing
`mimir.standins.synthetic_frame` frames at --rate Hz, so the stack runs exactly as in the fault tests.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from mimir.standins import synthetic_frame
from runtime.node import Node
from runtime.profiles import resolve_profile, units_for_profile
from runtime.supervisor import Supervisor
from runtime.transport import LocalNetwork, free_base_port
from runtime.units import DEFAULT_UNITS_DIR
from schemas.messages import Plan

UNITS = ("mimir-recorder.service", "mimir-slow-guidance.service", "mimir-fast-planner.service")


def vm_rss_kb(pid: int) -> int | None:
    """Resident set size of a process in kB from /proc/<pid>/status (None if it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def soak(minutes: float, rate_hz: float = 8.0, run_dir: Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Run the stack for `minutes`; returns RSS per process at start/end, restarts, plan counts and modes."""
    if not minutes > 0 or not rate_hz > 0:
        raise ValueError("minutes and rate must be > 0")
    run_dir = Path(run_dir or tempfile.mkdtemp(prefix="mimir-soak-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    port = free_base_port()
    profile = run_dir / "soak.toml"
    profile.write_text(
        f"units = {json.dumps(list(UNITS))}\n"
        f'[env]\nMIMIR_ZENOH_BASE_PORT = "{port}"\n'
        '[unit."mimir-slow-guidance.service"]\nargs = ["--model-factory", "mimir.standins:make_guidance", '
        '"--log-level", "WARNING"]\n'
        '[unit."mimir-fast-planner.service"]\nargs = ["--model-factory", "mimir.standins:make_planner", '
        '"--log-level", "WARNING"]\n'
        '[unit."mimir-recorder.service"]\nargs = ["--no-viz", "--log-level", "WARNING"]\n'
    )
    units = units_for_profile(resolve_profile(str(profile)), DEFAULT_UNITS_DIR)
    modes: Counter[str] = Counter()
    latencies: list[float] = []
    lock = threading.Lock()

    def on_plan(msg: Plan) -> None:
        with lock:
            modes[msg.guidance_mode] += 1
            latencies.append(msg.e2e_latency_ms)

    with Supervisor(units, run_dir / "run") as sup:
        if not sup.start(timeout=180):
            raise RuntimeError("stack did not start:\n" + "\n".join(sup.status_lines()))
        node = Node("world", network=LocalNetwork(base_port=port), stats_period_s=0)
        try:
            node.subscribe("plan", on_plan, depth=256)
            time.sleep(1.0)
            pub = node.publisher("sensors/frame")
            pids = sup.pids()
            me = {"world(soak)": __import__("os").getpid()}
            rss_start = {name: vm_rss_kb(pid) for name, pid in {**pids, **me}.items()}
            period = 1.0 / rate_hz
            t0 = time.monotonic()
            t_end = t0 + minutes * 60.0
            n = 0
            next_report = t0 + 30.0
            while time.monotonic() < t_end:
                pub.put(synthetic_frame(n, period))
                n += 1
                time.sleep(max(0.0, t0 + n * period - time.monotonic()))
                if progress and time.monotonic() >= next_report:
                    next_report += 30.0
                    with lock:
                        done = sum(modes.values())
                    print(f"soak: {time.monotonic() - t0:.0f}s frames {n} plans {done}", file=sys.stderr, flush=True)
            time.sleep(1.0)
            pids_end = sup.pids()
            rss_end = {name: vm_rss_kb(pid) for name, pid in {**pids_end, **me}.items()}
            status = {s.name: s for s in sup.status()}
        finally:
            node.close()
        recordings = sorted((run_dir / "run" / "state" / "mimir" / "recordings").glob("*.mcap"))
    lat = sorted(latencies)
    plans = len(lat)
    return {
        "minutes": minutes,
        "rate_hz": rate_hz,
        "frames": n,
        "plans": plans,
        "plan_share": round(plans / n, 4) if n else 0.0,
        "modes": dict(modes),
        "e2e_ms_p50": round(lat[plans // 2], 2) if lat else None,
        "e2e_ms_p99": round(lat[min(plans - 1, int(plans * 0.99))], 2) if lat else None,
        "rss_kb_start": rss_start,
        "rss_kb_end": rss_end,
        "rss_growth_kb": {k: (rss_end.get(k) or 0) - (v or 0) for k, v in rss_start.items()},
        "restarts": {name: s.restarts for name, s in status.items()},
        "same_pids": pids == pids_end,
        "recording_bytes": sum(p.stat().st_size for p in recordings),
        "run_dir": str(run_dir),
    }


def run(args: argparse.Namespace) -> int:
    """`mimir soak --standins`: args.minutes, args.rate, args.run_dir, args.json."""
    try:
        result = soak(args.minutes, args.rate, Path(args.run_dir) if args.run_dir else None)
    except RuntimeError as exc:
        raise ValueError(str(exc)) from None  # the CLI prints it as one line
    from mimir.bench.machine import machine_block

    result["machine"] = machine_block()
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0
