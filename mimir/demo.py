"""`mimir demo`: the main job. Launch the `sim` profile on the shipped checkpoint, drive a mix of scenarios
closed-loop, show a live table, and write runs/<stamp>/ (session.mcap, report.md, report.json, BEV pictures).

Everything runs as real processes under the built-in supervisor (the same unit files systemd would use):
recorder, slow guidance, fast planner and world, on unix sockets in the run's own 0700 runtime directory
(`--tcp`: a free loopback port range instead), so several demos can share a machine. The demo itself is a
connect-only zenoh tool that listens to the stats and episode topics.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import shlex
import sys
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from mimir.stats import format_stats_table, guidance_line
from mimir.viz import render_recording
from modelio.checkpoint import check_pair, shipped_dir
from runtime.live import DEFAULT_LIVE_PORT, RECORDER_UNIT, add_live_arguments, live_port_of, with_live
from runtime.node import Node
from runtime.profiles import resolve_profile, units_for_profile
from runtime.recording_read import iter_messages, summary
from runtime.supervisor import Supervisor
from runtime.transport import BASE_PORT_ENV, LocalNetwork, free_base_port, unix_dir_in
from schemas.codec import MessageError, decode
from schemas.messages import Episode, ModuleStats
from schemas.service_table import stats_key
from world.splits import parse_scenarios, parse_seeds

DEFAULT_SCENARIOS = "highway,exit,roundabout,intersection"
WORLD_UNIT = "mimir-world.service"


def file_sha(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


class Monitor:
    """Collects the latest ModuleStats per node and the episode events, as a connect-only zenoh tool."""

    def __init__(self, namespace: str, network: Any) -> None:
        self.node = Node("mimir-demo", namespace, network, listen=False, stats_period_s=0)
        self.latest: dict[str, ModuleStats] = {}
        self.episodes: list[Episode] = []
        self._lock = threading.Lock()
        self.node.subscribe("stats/*", self._on_stats, depth=64, key_expr=stats_key(namespace, "*"))
        self.node.subscribe("episode", self._on_episode, depth=64)

    def _on_stats(self, msg: ModuleStats) -> None:
        with self._lock:
            self.latest[msg.node] = msg

    def _on_episode(self, msg: Episode) -> None:
        with self._lock:
            self.episodes.append(msg)

    def snapshot(self) -> tuple[dict[str, ModuleStats], list[Episode]]:
        with self._lock:
            return dict(self.latest), list(self.episodes)

    def close(self) -> None:
        self.node.close()


def live_text(latest: dict[str, ModuleStats], episodes: list[Episode], total: int, elapsed_s: float) -> str:
    done = [e for e in episodes if e.event == "end"]
    lines = [f"mimir demo: {len(done)}/{total} episodes, {elapsed_s:.0f} s", format_stats_table(latest)]
    planner = latest.get("fast_planner")
    if planner is not None:
        modes = {k[5:]: v for k, v in planner.counters.items() if k.startswith("mode_")}
        lines.append("guidance modes so far: " + ", ".join(f"{k} {v}" for k, v in sorted(modes.items())))
    for e in done[-6:]:
        s = e.scores
        lines.append(
            f"  episode {e.episode} {e.scenario:<12} seed {e.seed}: driving score "
            f"{s.get('driving_score', float('nan')):.3f}  route {s.get('route_completion', 0):.2f}  "
            f"off-road {bool(s.get('off_road'))}  crashed {bool(s.get('crashed'))}  "
            f"EPDMS {s.get('epdms', float('nan')):.3f}  ({e.reason})"
        )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenarios", default=DEFAULT_SCENARIOS, help="comma list (world.splits.SCENARIOS)")
    parser.add_argument("--episodes", type=int, default=4, help="episodes, round-robin over the scenarios")
    parser.add_argument("--seeds", default="900000:900100", help="A:B (default: the holdout split)")
    parser.add_argument("--duration", type=float, default=15.0, help="simulated seconds per episode")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--rate", type=float, default=2.0, help="realtime: frames per wall-clock second")
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--checkpoint-dir", default=None,
                        help="guidance.safetensors + planner.safetensors (default: shipped)")
    parser.add_argument("--out", default="runs", help="parent directory of runs/<stamp>/")
    parser.add_argument("--timeout", type=float, default=1500.0, help="give up after this many seconds")
    parser.add_argument("--pictures", type=int, default=16, help="BEV pictures to draw (0: none)")
    parser.add_argument(
        "--tcp",
        action="store_true",
        help="loopback TCP on a free port range instead of unix sockets in a 0700 directory",
    )
    add_live_arguments(parser)


def run(args: argparse.Namespace) -> int:
    scenarios = parse_scenarios(args.scenarios)
    seeds = parse_seeds(args.seeds)
    if args.episodes <= 0 or args.episodes > len(seeds):
        raise ValueError(f"--episodes must be in 1..{len(seeds)} (the number of --seeds)")
    ckpt_dir = Path(args.checkpoint_dir) if args.checkpoint_dir else shipped_dir(args.preset)
    ckpts = {kind: ckpt_dir / f"{kind}.safetensors" for kind in ("guidance", "planner")}
    for kind, path in ckpts.items():
        if not path.is_file():
            raise ValueError(f"no {kind} checkpoint at {path} (train one: see docs/results.md, `make checkpoint`)")
    check_pair(ckpts["guidance"], ckpts["planner"], args.preset)  # before any process starts: one line
    live_port = live_port_of(args)
    out = Path(args.out) / datetime.now().strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=False)
    port = free_base_port() if args.tcp else None  # default: unix sockets in the units' 0700 RuntimeDirectory
    metadata = {
        "command": "mimir demo " + " ".join(shlex.quote(a) for a in sys.argv[2:]),
        "checkpoints": {k: {"path": str(p), "sha256_16": file_sha(p)} for k, p in ckpts.items()},
        "preset": args.preset,
        "mode": args.mode,
        "scenarios": list(scenarios),
        "seeds": args.seeds,
    }
    common = ["--mode", args.mode, "--log-level", "WARNING"]
    profile = resolve_profile("sim")
    profile = dataclasses.replace(
        profile,
        env={**profile.env, **({BASE_PORT_ENV: str(port)} if port else {})},
        unit_args={
            WORLD_UNIT: (
                *common,
                "--preset",
                args.preset,
                "--scenarios",
                ",".join(scenarios),
                "--episodes",
                str(args.episodes),
                "--seeds",
                args.seeds,
                "--duration",
                str(args.duration),
                "--rate",
                str(args.rate),
                "--results",
                str(out / "episodes.jsonl"),
            ),
            "mimir-slow-guidance.service": (*common, "--preset", args.preset, "--checkpoint", str(ckpts["guidance"])),
            "mimir-fast-planner.service": (*common, "--preset", args.preset, "--checkpoint", str(ckpts["planner"])),
            # one session.mcap: a demo is minutes long, so the unit's 5-minute file series is not needed
            RECORDER_UNIT: ("--log-level", "WARNING", "--out", str(out), "--split-s", "0",
                            "--metadata", json.dumps(metadata)),
        },
    )
    if live_port is not None:
        profile = with_live(profile, live_port)
    units = units_for_profile(profile)
    print(f"mimir demo: {args.episodes} episodes of {', '.join(scenarios)} in {args.mode} mode -> {out}", flush=True)
    supervisor = Supervisor(units, out / "launch")
    network = LocalNetwork(base_port=port) if port else LocalNetwork(unix_dir=unix_dir_in(supervisor.runtime_root))
    monitor = Monitor("default", network)
    t0 = time.monotonic()
    ok = False
    try:
        print("starting recorder, guidance, planner and world (loading models takes a few seconds) ...", flush=True)
        if not supervisor.start(timeout=240):
            raise ValueError("the stack did not start: " + "; ".join(s.line() for s in supervisor.status()))
        if live_port is not None:
            print(
                f"live view: open Foxglove, connect to ws://127.0.0.1:{live_port}, import the layout "
                "deploy/foxglove/mimir-layout.json",
                flush=True,
            )
        ok = watch(supervisor, monitor, args, t0)
    finally:
        supervisor.stop()
        supervisor.close()
        latest, episodes = monitor.snapshot()
        monitor.close()
    report = write_report(out, args, latest, episodes, time.monotonic() - t0)
    print(f"\nwrote {out}/report.md, report.json, session.mcap and {report['pictures']} BEV pictures")
    o = report["overall"]
    print(
        f"overall: driving score {o.get('driving_score', float('nan')):.3f}, off-road {o['off_road']}/"
        f"{o['episodes']} episodes, collisions {o['collisions']}, route completion "
        f"{o.get('route_completion', 0):.2f}, PDMS {o.get('pdms', float('nan')):.3f}, "
        f"EPDMS {o.get('epdms', float('nan')):.3f}"
    )
    return 0 if ok else 1


def live_port_of_args(args: argparse.Namespace) -> int | None:
    """The live port a run asked for (already checked free by `run`)."""
    if not getattr(args, "live", False) and getattr(args, "live_port", None) is None:
        return None
    return DEFAULT_LIVE_PORT if args.live_port is None else args.live_port


def watch(supervisor: Any, monitor: Monitor, args: argparse.Namespace, t0: float) -> bool:
    """Redraw the live table until the world has driven every episode (it then exits) or the timeout."""
    interactive = sys.stdout.isatty()
    last_print = 0.0
    while True:
        time.sleep(1.0)
        latest, episodes = monitor.snapshot()
        now = time.monotonic()
        status = {s.name: s for s in supervisor.status()}
        world = status[WORLD_UNIT]
        if interactive or now - last_print >= 10.0:
            text = live_text(latest, episodes, args.episodes, now - t0)
            if live_port_of_args(args) is not None:
                text += f"\nlive view: ws://127.0.0.1:{live_port_of_args(args)} (Foxglove)"
            print(("\x1b[2J\x1b[H" if interactive else "\n") + text, flush=True)
            last_print = now
        if world.active_state in ("inactive", "failed") and world.sub_state in ("dead", "failed"):
            if world.result != "success":
                print(f"mimir demo: the world stopped: {world.line()}", file=sys.stderr)
            return world.result == "success"
        if now - t0 > args.timeout:
            print(f"mimir demo: timed out after {args.timeout:.0f} s", file=sys.stderr)
            return False


def recorded_stats(path: Path) -> dict[str, ModuleStats]:
    """The last ModuleStats of each node in a recording (the recorder hears nodes the demo may have missed).

    The demo's monitor only connects out, with zenoh's retry back-off; a node that starts late and lives a few
    seconds (the world in a short lockstep run) can be gone before the monitor reaches it, while every node
    connects to the already listening recorder itself."""
    out: dict[str, ModuleStats] = {}
    try:
        for topic, _log, _pub, payload in iter_messages(path):
            if "/stats/" not in topic:
                continue
            try:
                msg = decode(payload, ModuleStats)
            except MessageError:
                continue
            out[msg.node] = msg
    except (FileNotFoundError, ValueError, OSError):
        return {}
    return out


def write_report(
    out: Path, args: argparse.Namespace, latest: dict[str, ModuleStats], episodes: list[Episode], wall_s: float
) -> dict[str, Any]:
    for node, s in recorded_stats(out / "session.mcap").items():
        if node not in latest or s.frames_processed > latest[node].frames_processed:
            latest = {**latest, node: s}  # a later snapshot than the live one, or the only one
    results = []
    path = out / "episodes.jsonl"
    if path.is_file():
        results = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    modules = {
        node: {
            "fps": capacity_fps(s),
            "rate_hz_last_window": s.fps,
            "frames_processed": s.frames_processed,
            "frames_dropped": s.frames_dropped,
            "rejected": s.rejected,
            "rss_mb": s.rss_mb,
            "latency_ms": {m: {"p50": v.p50_ms, "p99": v.p99_ms} for m, v in s.latency.items()},
        }
        for node, s in sorted(latest.items())
    }
    modes: dict[str, int] = {}
    for r in results:
        for k, v in r.get("modes", {}).items():
            modes[k] = modes.get(k, 0) + v
    per_scenario: dict[str, dict[str, float]] = {}
    for scen in sorted({r["scenario"] for r in results}):
        rs = [r for r in results if r["scenario"] == scen]
        per_scenario[scen] = summarise(rs)
    overall = summarise(results)
    try:
        rec = summary(out / "session.mcap")
        recording = {
            "file": "session.mcap",
            "messages": rec["message_count"],
            "topics": {t: v["count"] for t, v in rec["topics"].items()},
        }
    except (FileNotFoundError, ValueError) as exc:
        recording = {"error": str(exc)}
    pictures = []
    if args.pictures > 0 and "error" not in recording:
        try:
            pictures = [
                p.name for p in render_recording(out / "session.mcap", out / "bev", every=6, max_pictures=args.pictures)
            ]
        except (ValueError, OSError) as exc:
            print(f"mimir demo: pictures failed: {exc}", file=sys.stderr)
    planner = latest.get("fast_planner")
    guidance_wait = guidance_report(planner) if planner is not None else None
    report = {"mode": args.mode, "preset": args.preset, "wall_s": wall_s, "episodes": results,
              "guidance_wait": guidance_wait,
              "per_scenario": per_scenario, "overall": overall, "guidance_modes": modes, "modules": modules,
              "recording": recording, "pictures": len(pictures)}
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "report.md").write_text(markdown_report(report, pictures))
    return report


def guidance_report(s: ModuleStats) -> dict[str, Any] | None:
    """The planner's guidance budget, fresh fraction of scheduled frames and waits (None before any scheduled frame)."""
    if "fresh_fraction" not in s.gauges:
        return None
    lat = {m: {"p50": s.latency[m].p50_ms, "p99": s.latency[m].p99_ms} for m in
           ("guidance_wait", "guidance_budget", "guidance_delay", "total") if m in s.latency}
    e2e = s.latency.get("e2e")
    return {"scheduled_frames": s.counters.get("scheduled_frames", 0),
            "scheduled_fresh": s.counters.get("scheduled_fresh", 0),
            "fresh_fraction": s.gauges["fresh_fraction"],
            "budget_ms_last": s.gauges.get("guidance_budget_ms"),
            "wait_max_ms": s.gauges.get("guidance_wait_max_ms"),
            "wait_over_budget_max_ms": s.gauges.get("wait_over_budget_max_ms"),
            "timeouts": s.counters.get("guidance_wait_timeouts", 0),
            "stalled_frames": s.counters.get("guidance_stalled_frames", 0),
            "latency_ms": lat, "e2e_ms": None if e2e is None else {"p50": e2e.p50_ms, "p99": e2e.p99_ms},
            "line": guidance_line(s.node, s)}


def capacity_fps(s: ModuleStats) -> float | None:
    """Frames per second the node can process: 1000 / median per-frame work ("total", waits excluded). The
    achieved rate in lockstep is set by the slowest node and the world, so it says less about the module."""
    total = s.latency.get("total")
    return 1000.0 / total.p50_ms if total is not None and total.p50_ms > 0 else None


def summarise(rs: list[dict[str, Any]]) -> dict[str, float]:
    scored = [r["mean_epdms"] for r in rs if r.get("mean_epdms") is not None]
    km = sum(r["distance_m"] for r in rs) / 1000.0
    crashes = sum(bool(r["crashed"]) for r in rs)
    out = {"episodes": len(rs), "collisions": crashes, "off_road": sum(bool(r["off_road"]) for r in rs), "km": km}
    if rs:
        out["driving_score"] = sum(r.get("driving_score", 0.0) for r in rs) / len(rs)
        out["off_road_time_s"] = sum(r.get("off_road_time_s", 0.0) for r in rs) / len(rs)
        out["max_off_road_m"] = max(r.get("max_off_road_m", 0.0) for r in rs)
        out["route_completion"] = sum(r["route_completion"] for r in rs) / len(rs)
        out["collisions_per_km"] = crashes / km if km > 0 else 0.0
    if scored:
        out["epdms"] = sum(scored) / len(scored)
        pd = [r["mean_pdms"] for r in rs if r.get("mean_pdms") is not None]
        out["pdms"] = sum(pd) / len(pd)
    return out


def markdown_report(report: dict[str, Any], pictures: list[str]) -> str:
    def f(v: Any, spec: str = ".3f") -> str:
        return format(v, spec) if isinstance(v, int | float) else "-"

    lines = [
        f"# mimir demo ({report['mode']}, preset {report['preset']})",
        "",
        f"{len(report['episodes'])} episodes in {report['wall_s']:.0f} s wall.",
        "",
        "## Per scenario",
        "",
        "Driving first: the driving score is route completion (on the route only) times 0.60 per collision and "
        "0.65 per off-road event; EPDMS scores each executed plan, failing DAC / NC where the ego left the road / "
        "collided while driving it (docs/world.md, \"Closed-loop scores\").",
        "",
        "| scenario | episodes | driving score | off-road episodes | off-road s / episode | max off-road m | "
        "collisions | collisions / km | route completion | PDMS | EPDMS |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for scen, s in [*report["per_scenario"].items(), ("**overall**", report["overall"])]:
        lines.append(
            f"| {scen} | {s['episodes']} | {f(s.get('driving_score'))} | {s['off_road']} | "
            f"{f(s.get('off_road_time_s'), '.1f')} | {f(s.get('max_off_road_m'), '.2f')} | {s['collisions']} | "
            f"{f(s.get('collisions_per_km'), '.2f')} | {f(s.get('route_completion'), '.2f')} | "
            f"{f(s.get('pdms'))} | {f(s.get('epdms'))} |"
        )
    lines += [
        "",
        "## Guidance modes (plans per mode)",
        "",
        ", ".join(f"{k}: {v}" for k, v in sorted(report["guidance_modes"].items())) or "-",
        "",
        "## Modules",
        "",
        "FPS = 1000 / median per-frame work of the node (its capacity); latencies over the last 4096 frames.",
        "",
        "| node | FPS | module latencies p50 / p99 ms |",
        "|---|---|---|",
    ]
    for node, m in report["modules"].items():
        lat = ", ".join(f"{k} {v['p50']:.1f}/{v['p99']:.1f}" for k, v in sorted(m["latency_ms"].items()))
        lines.append(f"| {node} | {f(m['fps'], '.1f')} | {lat} |")
    gw = report.get("guidance_wait")
    if gw:
        lines += ["", "## Guidance wait (planner)", "",
                  "Scheduled frames are those whose own guidance is due (n % k == 0); `fresh` = planned with it.", "",
                  f"`{gw['line']}`", ""]
        if gw.get("e2e_ms"):
            lines.append(f"Planner end-to-end latency (frame creation to plan) p50 / p99: "
                         f"{gw['e2e_ms']['p50']:.1f} / {gw['e2e_ms']['p99']:.1f} ms.")
    lines += ["", "## Episodes", "", "| # | scenario | seed | frames | driving score | route | off-road s | crashed | "
              "EPDMS | modes |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in report["episodes"]:
        lines.append(
            f"| {r['episode']} | {r['scenario']} | {r['seed']} | {r['frames']} | {f(r.get('driving_score'))} | "
            f"{r['route_completion']:.2f} | {f(r.get('off_road_time_s'), '.1f')} | {r['crashed']} | "
            f"{f(r.get('mean_epdms'))} | {r.get('modes', {})} |"
        )
    lines += ["", "## Recording", "", f"`session.mcap`: {report['recording']}", ""]
    if pictures:
        lines += [
            "## BEV pictures",
            "",
            "Goal as a cross, its Laplace uncertainty as a 2b ellipse, the 20 "
            "candidates faint, the chosen plan coloured by guidance mode.",
            "",
        ]
        lines += [f"![{p}](bev/{p})" for p in pictures]
    return "\n".join(lines) + "\n"
