"""Expert episodes as 10 Hz EpisodeLogs: rollout, drop-and-count, save/load, comfort statistics.

An episode is dropped (None, with `last_drop_reason` set and counted in DROP_COUNTS) when the ego crashes
or leaves the drivable area: such episodes are not expert demonstrations. Logs are saved as one `.npz`
(arrays) plus a `.json` sidecar (scenario, seed, split, density, route, meta); the road geometry is *not*
serialised -- it is rebuilt from (scenario, seed, density), which is exact because the world is
deterministic and geometry depends only on the layout.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np

from schemas.world_types import AGENT_FIELDS, COMMANDS, EGO_FIELDS, EpisodeLog
from world.geometry import road_geometry
from world.scenarios import build_scenario, get_spec
from world.sim import DT_S, WorldSim
from world.splits import SPLITS, parse_scenarios, parse_seeds, split_of_seed

FORMAT_VERSION = 1
DROP_COUNTS: Counter[str] = Counter()  # reason -> number of dropped episodes in this process
last_drop_reason: str | None = None


def align_agent_frames(frames: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Per-tick (ids (N_t,), states (N_t, 6)) -> (ids (N,) sorted int64, agents (T, N, 6), NaN where absent)."""
    ids = np.array(sorted({int(i) for f_ids, _ in frames for i in f_ids}), dtype=np.int64)
    col = {int(v): k for k, v in enumerate(ids)}
    agents = np.full((len(frames), len(ids), len(AGENT_FIELDS)), np.nan)
    for t, (f_ids, states) in enumerate(frames):
        for i, row in zip(f_ids, states, strict=True):
            agents[t, col[int(i)]] = row
    return ids, agents


def rollout_episode(scenario: str, seed: int, split: str, duration_s: float = 20.0,
                    density: float = 1.0) -> EpisodeLog | None:
    """Drive the expert for `duration_s` at 10 Hz and log every vehicle; None (reason recorded) if dropped."""
    global last_drop_reason
    get_spec(scenario)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    if not np.isfinite(duration_s) or duration_s <= 0:
        raise ValueError(f"duration_s must be > 0, got {duration_s!r}")
    last_drop_reason = None
    sim = WorldSim(scenario, seed, density)
    n_steps = int(round(duration_s / DT_S)) + 1  # states at t = 0, 0.1, ..., duration
    ego = np.zeros((n_steps, len(EGO_FIELDS)))
    commands = np.zeros(n_steps, dtype=np.int8)
    frames: list[tuple[np.ndarray, np.ndarray]] = []
    reason: str | None = None
    for t in range(n_steps):
        if t > 0:
            sim.step()
        ego[t] = sim.ego_state()
        commands[t] = sim.command()
        frames.append(sim.agents())
        if sim.crashed:
            reason = "crashed"
            break
        if sim.off_road:
            reason = "off_road"
            break
    if reason is not None:
        last_drop_reason = reason
        DROP_COUNTS[reason] += 1
        return None
    ids, agents = align_agent_frames(frames)
    # the first sample has no finite difference: copy the second so accel / yaw rate do not jump at t = 0
    if n_steps > 1:
        ego[0, 4:6] = ego[1, 4:6]
    return EpisodeLog(
        scenario=scenario, seed=int(seed), split=split, geometry=sim.geometry,
        route_lanes=list(sim.route_lanes), route_centerline=sim.route_centerline.copy(),
        ego=ego, commands=commands, agents=agents, agent_ids=ids, dt_s=DT_S,
        meta={"density": float(density), "route_choice": sim.built.choice.name, "duration_s": float(duration_s),
              "route_progress_m": sim.route_progress_m, "seed_split": split_of_seed(int(seed)),
              "format_version": FORMAT_VERSION},
    )


def _paths(path: str | Path) -> tuple[Path, Path]:
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".npz", ".json") else p
    return stem.with_suffix(".npz"), stem.with_suffix(".json")


def save_log(log: EpisodeLog, path: str | Path) -> Path:
    """Write `<path>.npz` (arrays) and `<path>.json` (everything else); returns the .npz path."""
    npz, js = _paths(path)
    npz.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(npz, ego=log.ego, commands=log.commands, agents=log.agents, agent_ids=log.agent_ids,
                        route_centerline=log.route_centerline)
    header = {"format_version": FORMAT_VERSION, "scenario": log.scenario, "seed": log.seed, "split": log.split,
              "route_lanes": log.route_lanes, "dt_s": log.dt_s, "ego_length_m": log.ego_length_m,
              "ego_width_m": log.ego_width_m, "ego_fields": list(EGO_FIELDS), "agent_fields": list(AGENT_FIELDS),
              "commands": list(COMMANDS), "meta": log.meta}
    js.write_text(json.dumps(header, indent=1, default=float))
    return npz


def load_log(path: str | Path) -> EpisodeLog:
    """Read a log written by save_log; the geometry is rebuilt from the scenario layout."""
    npz, js = _paths(path)
    if not npz.exists() or not js.exists():
        raise FileNotFoundError(f"episode log needs both {npz} and {js}")
    header = json.loads(js.read_text())
    if header.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{js}: unsupported log format {header.get('format_version')!r}")
    if tuple(header["ego_fields"]) != EGO_FIELDS or tuple(header["agent_fields"]) != AGENT_FIELDS:
        raise ValueError(f"{js}: field layout differs from schemas.world_types (EGO_FIELDS / AGENT_FIELDS changed?)")
    with np.load(npz, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    meta = dict(header.get("meta", {}))
    built = build_scenario(header["scenario"], int(header["seed"]), float(meta.get("density", 1.0)))
    return EpisodeLog(
        scenario=header["scenario"], seed=int(header["seed"]), split=header["split"],
        geometry=road_geometry(built.road), route_lanes=list(header["route_lanes"]),
        route_centerline=arrays["route_centerline"], ego=arrays["ego"], commands=arrays["commands"],
        agents=arrays["agents"], agent_ids=arrays["agent_ids"], dt_s=float(header["dt_s"]),
        ego_length_m=float(header["ego_length_m"]), ego_width_m=float(header["ego_width_m"]), meta=meta,
    )


def expert_comfort_stats(logs: list[EpisodeLog]) -> dict[str, float]:
    """p99 / max of |lateral acc|, |yaw rate|, |yaw acc|, |jerk| and the lon-acc range over the logs' egos."""
    if not logs:
        raise ValueError("expert_comfort_stats needs at least one log")
    cols = {name: [] for name in ("lat_acc", "yaw_rate", "yaw_acc", "lon_acc", "jerk", "speed")}
    for log in logs:
        e = log.ego
        speed, yaw_rate, acc = e[:, 3], e[:, 5], e[:, 4]
        cols["lat_acc"].append(speed * yaw_rate)
        cols["yaw_rate"].append(yaw_rate)
        cols["yaw_acc"].append(np.diff(yaw_rate) / log.dt_s)
        cols["lon_acc"].append(acc)
        cols["jerk"].append(np.diff(acc) / log.dt_s)
        cols["speed"].append(speed)
    cat = {k: np.concatenate(v) for k, v in cols.items()}
    out: dict[str, float] = {"episodes": float(len(logs)), "samples": float(cat["speed"].size)}
    for k in ("lat_acc", "yaw_rate", "yaw_acc", "jerk"):
        out[f"p99_abs_{k}"] = float(np.percentile(np.abs(cat[k]), 99))
        out[f"max_abs_{k}"] = float(np.max(np.abs(cat[k])))
    out["p01_lon_acc"] = float(np.percentile(cat["lon_acc"], 1))
    out["p99_lon_acc"] = float(np.percentile(cat["lon_acc"], 99))
    out["min_speed"] = float(cat["speed"].min())
    return out


def benchmark_rollouts(scenarios: tuple[str, ...], seeds: range, split: str = "val", duration_s: float = 20.0,
                       density: float = 1.0) -> dict[str, dict[str, float]]:
    """Per scenario: 10 Hz steps/s of expert rollouts, drop rate by reason, and comfort stats of the kept logs."""
    import time

    out: dict[str, dict[str, float]] = {}
    for name in scenarios:
        kept: list[EpisodeLog] = []
        reasons: Counter[str] = Counter()
        steps, t0 = 0, time.perf_counter()
        for seed in seeds:
            log = rollout_episode(name, seed, split, duration_s, density)
            if log is None:
                reasons[last_drop_reason or "unknown"] += 1
            else:
                kept.append(log)
                steps += log.n_steps
        wall = time.perf_counter() - t0
        row: dict[str, float] = {"episodes": float(len(seeds)), "kept": float(len(kept)),
                                 "drop_rate": 1.0 - len(kept) / max(1, len(seeds)),
                                 "kept_steps_per_s": steps / wall if wall > 0 else 0.0}
        row.update({f"dropped_{k}": float(v) for k, v in reasons.items()})
        if kept:
            row.update(expert_comfort_stats(kept))
        out[name] = row
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--split", default="val", help="split the seeds belong to (default val)")
    parser.add_argument("--seeds", default="100000:100010", help="seed range A:B (default 100000:100010)")
    parser.add_argument("--scenarios", default="all", help="comma list of scenarios (default all)")
    parser.add_argument("--duration", type=float, default=20.0, help="episode length in seconds (default 20)")
    parser.add_argument("--json", dest="json_path", default="", help="write the table as JSON here")


def run(args: argparse.Namespace) -> int:
    """`mimir world expert`: per scenario, dropped episodes by reason and the expert's comfort (p99 / max)."""
    table = benchmark_rollouts(parse_scenarios(args.scenarios), parse_seeds(args.seeds), args.split, args.duration)
    cols = ["kept", "drop_rate", "p99_abs_lat_acc", "p99_abs_yaw_rate", "p99_abs_jerk", "p01_lon_acc", "p99_lon_acc",
            "min_speed", "kept_steps_per_s"]
    print("| scenario | " + " | ".join(cols) + " | dropped |")
    print("|---|" + "---|" * (len(cols) + 1))
    for name, row in table.items():
        drops = ", ".join(f"{k[len('dropped_'):]} {int(v)}" for k, v in row.items() if k.startswith("dropped_"))
        vals = " | ".join(f"{row[c]:.2f}" if c in row else "-" for c in cols)
        print(f"| {name} | {vals} | {drops or '-'} |")
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(table, indent=1))
    return 0
