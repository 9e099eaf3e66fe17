"""Drive the NAVSIM agent module as `run_pdm_score`'s worker does: instantiate, initialize(), get_sensor_config(),
then per token get_agent_input_from_token + compute_trajectory. Run as a script, under NAVSIM's Python (3.9) when
one is installed; imports the agent from its file path (as NAVSIM imports a copied agent) with stand-in classes.

NAVSIM's run_pdm_score iterates over a set of tokens, so --shuffle-seed adds a second pass over the same tokens
in a shuffled order (fresh agents, as another worker would make): its plans must equal the in-order ones.

Writes --out JSON: {"ok", "error", "elapsed_s", "tokens", "poses", "modes", "scene_modes", "fallbacks", "python"}
and with --shuffle-seed also "shuffled_tokens" and "shuffled_poses" (by token).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import random
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # for tests.navsim_standins and datasources.pcd (numpy-only modules)

from tests import navsim_standins as ns  # noqa: E402


def main(argv=None) -> int:  # noqa: ANN001 - 3.9-compatible script entry
    p = argparse.ArgumentParser()
    p.add_argument("--agent", required=True, help="path of the agent module file")
    p.add_argument("--root", required=True)
    p.add_argument("--split", default="mini")
    p.add_argument("--tokens", required=True, help="comma list of scene tokens, in call order")
    p.add_argument("--base-port", type=int, required=True)
    p.add_argument("--connect-timeout", type=float, default=60.0)
    p.add_argument("--plan-timeout", type=float, default=60.0)
    p.add_argument("--instances", type=int, default=1, help="agent instances, each taking a chunk of the tokens")
    p.add_argument("--shuffle-seed", type=int, default=None, help="also run the tokens in a shuffled order")
    p.add_argument("--no-lidar", action="store_true", help="the agent's `lidar: false`")
    p.add_argument("--log-root", default=None, help="the agent's navsim_log_path (default ROOT/navsim_logs/SPLIT)")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    report = {"ok": False, "error": None, "tokens": [], "poses": [], "modes": {}, "scene_modes": {}, "fallbacks": {},
              "python": sys.version.split()[0]}
    t0 = time.monotonic()
    agent = None
    try:
        spec = importlib.util.spec_from_file_location("mimir_agent", args.agent)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        mod.use_navsim_api(ns.SensorConfig, ns.Trajectory, ns.TrajectorySampling)
        tokens = args.tokens.split(",")
        log_root = args.log_root or str(Path(args.root) / "navsim_logs" / args.split)
        passes = [("", tokens)]
        if args.shuffle_seed is not None:
            shuffled = list(tokens)
            random.Random(args.shuffle_seed).shuffle(shuffled)
            passes.append(("shuffled_", shuffled))
        for prefix, order in passes:
            report[prefix + "tokens"], report[prefix + "poses"] = [], []
            size = -(-len(order) // args.instances)
            for chunk in [order[i:i + size] for i in range(0, len(order), size)]:
                # run_pdm_score instantiates the agent per chunk of work, then initialize() and one call per token
                agent = mod.MimirAgent(trajectory_sampling=ns.TrajectorySampling(time_horizon=4, interval_length=0.5),
                                       base_port=args.base_port, connect_timeout_s=args.connect_timeout,
                                       plan_timeout_s=args.plan_timeout, lidar=not args.no_lidar,
                                       navsim_log_path=log_root)
                agent.initialize()
                loader = ns.SceneLoader(args.root, args.split, agent.get_sensor_config(), tokens=chunk)
                for token in chunk:
                    traj = agent.compute_trajectory(loader.get_agent_input_from_token(token))
                    assert isinstance(traj, ns.Trajectory)
                    report[prefix + "tokens"].append(token)
                    report[prefix + "poses"].append(traj.poses.tolist())
                if not prefix:
                    for mode, n in agent.modes.items():
                        report["modes"][mode] = report["modes"].get(mode, 0) + n
                    for (log, step), mode in agent.scenes.items():
                        report["scene_modes"]["%s:%d" % (log, step)] = mode
                    for why, n in agent.fallbacks.items():
                        report["fallbacks"][why] = report["fallbacks"].get(why, 0) + n
        if args.shuffle_seed is not None:
            report["shuffled_poses"] = dict(zip(report.pop("shuffled_tokens"), report["shuffled_poses"]))
        report["ok"] = True
    except Exception as exc:  # noqa: BLE001 - the test reads the message
        report["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        report["elapsed_s"] = time.monotonic() - t0
        if agent is not None and hasattr(agent, "close"):
            agent.close()
    Path(args.out).write_text(json.dumps(report))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
