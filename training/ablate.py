"""`mimir ablate`: the paper's ablation tables (Tables III, V, VI) and goal quality, as JSON and markdown.

Tables:
- `components` (Table III analog): M0 DiffusionDrive, M1 + goal injection (goalflow), M2 + Gaussian
  uncertainty (mimir-gauss), M3 + Laplace (mimir); PDMS/EPDMS open loop, EPDMS two-stage and closed loop
  (guidance every frame, k = 1).
- `extension` (Table V analog): closed loop, Gamma0 guidance every frame, Gamma1 MLP (mu_next), Gamma2 L-KE,
  Gamma3 DAC-KE, Gamma4 DAC-KE + next-step scale (b_next), guidance every 2nd frame for Gamma1-4; EPDMS and
  the extension latency (wall time of GoalCache.query on frames without fresh guidance).
- `horizon` (Table VI analog): open loop on logged frames. At frame t the guidance of frame t-n is extended to
  frame t by a GoalCache (L-KE or DAC-KE, max age large enough) whose latest plan is the planner's plan of
  frame t-1 (with fresh guidance there, like the paper's precomputed trajectories), then the planner plans
  with it and the plan is scored; n in {0, 3, 5, 10, 20} 2 Hz frames, plus the goal-free plan.
- `planners`: the open-loop table of every planner row on the same samples (one scoring scene per sample,
  shared by all planners, so the scene's reference/human metrics are computed once).
- `goal-response` (training/ablations/goal_response.py): one-path ADE goal-free / oracle goal / guidance goal, and
  the plan end's shift per metre of goal shift, lateral and longitudinal, at small and large b.
- `goals`: goal quality of a guidance net on a dataset: L2 error at 4 s of the raw and refined goal, Spearman
  correlation between the predicted b and the actual error, a b-vs-error plot and BEV pictures of confident
  and uncertain wrong goals.

Open-loop tables take samples from a dataset folder (--data, its logs) or roll out --split/--seeds; inputs
are rendered from the log (identical to the dataset's). Closed-loop episodes reuse training.evaluate's job
and cache each episode's result under --cache-dir, so a table can be rerun or extended cheaply.

Each table is one module of training/ablations/ (NAME, `table(args) -> report`, `markdown(report) -> lines`,
optionally `plot(report, dir) -> paths`) on the shared job and cache layer (training/jobs.py,
training/ablations/common.py); this file is the command line. A new table is one new module plus one line in
training/ablations/__init__.py.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import torch

from runtime.workers import add_worker_arguments, options_from_args
from training import evaluate
from training.ablations import TABLES
from training.ablations.horizon import HORIZONS
from training.ablations.planners import ALL_PLANNERS
from training.jobs import jsonable
from world.splits import SPLITS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = ("The paper's ablation tables: components (Table III), extension (Table V), horizon "
                          "(Table VI), plus planners (open loop, every row), goals (goal quality) and closed "
                          "(closed loop, every row, driving score first).")
    parser.add_argument("table", choices=list(TABLES))
    parser.add_argument("--split", default="test", choices=SPLITS)
    parser.add_argument("--seeds", default=None, help="seed range A:B inside the split; closed-loop tables also "
                        "take A:B,C:D (every seed of each range, pooled into one table with paired intervals)")
    parser.add_argument("--scenarios", default="all")
    parser.add_argument("--episodes", type=int, default=None, help="episodes (open-loop tables; default all of "
                        "--data, else 8)")
    parser.add_argument("--data", default=None, help="open-loop tables and goals: a dataset folder (e.g. "
                        "data/test) instead of rolling out --split/--seeds")
    parser.add_argument("--duration", type=float, default=20.0, help="open loop: seconds per rolled-out episode")
    parser.add_argument("--open-from", default=None, help="components: take the open-loop rows from this "
                        "`planners` JSON report (same samples) instead of rerunning them")
    parser.add_argument("--samples-per-episode", type=int, default=2, help="open loop: scored samples per episode")
    parser.add_argument("--closed-episodes", type=int, default=None, help="closed loop: episodes (default "
                        "--episodes, else 8)")
    parser.add_argument("--closed-duration", type=float, default=15.0, help="closed loop: seconds per episode")
    evaluate.add_controller_argument(parser)
    parser.add_argument("--two-stage-episodes", type=int, default=8)
    parser.add_argument("--two-stage-groups", type=int, default=1, help="two-stage groups per episode")
    parser.add_argument("--protocols", default="open,two-stage,closed", help="components: which protocols")
    parser.add_argument("--planner", default="mimir", help="extension/horizon: the guided planner")
    parser.add_argument("--planners", default=",".join(ALL_PLANNERS), help="planners/goals: comma list")
    parser.add_argument("--merge-from", default=None, help="planners: keep the rows of this earlier planners "
                        "report (same samples) for planners not given in --planners")
    parser.add_argument("--pairs", default=None, help="planners: extra paired differences, comma list of A~B "
                        "(PDMS, EPDMS, HC, EC per sample); closed: the pairs of per-episode differences (default "
                        "every row ~ diffusiondrive)")
    parser.add_argument("--horizons", default=",".join(str(n) for n in HORIZONS))
    parser.add_argument("--plan-source", choices=("planner", "log"), default="planner",
                        help="horizon: the latest plan the cache extrapolates from: the planner's plan of frame "
                        "t-1 (default) or the logged ego motion after t-1 (privileged diagnostic)")
    parser.add_argument("--max-samples", type=int, default=None, help="goals: at most N samples, spread")
    parser.add_argument("--lat-shift", type=float, default=None, help="goal-response: lateral goal shift in metres "
                        "(default 5)")
    parser.add_argument("--lon-shift", type=float, default=None, help="goal-response: longitudinal goal shift in "
                        "metres (default 10)")
    parser.add_argument("--plot-dir", default=None, help="goals/planners/horizon: write PNG plots here")
    parser.add_argument("--bev-examples", type=int, default=4)
    parser.add_argument("--checkpoint-dir", default=None)
    parser.add_argument("--cache-dir", default="runs/ablate-cache", help="closed-loop episode results cache "
                        "('' to disable)")
    parser.add_argument("--device", default="cpu", help="torch device of the learned planners (cpu, cuda)")
    add_worker_arguments(parser, 1)
    parser.add_argument("--json", required=True)
    parser.add_argument("--markdown", default=None)
    parser.add_argument("--no-progress", action="store_true")


def markdown(report: dict[str, Any]) -> str:
    """The markdown table of one report (by its table's module)."""
    return "\n".join(TABLES[report["table"]].markdown(report)) + "\n"


def plot_report(report: dict[str, Any], plot_dir: str | Path) -> list[str]:
    """PNG plots of a report whose table draws any (planners: sub-metric bars; horizon: PDMS vs n)."""
    module = TABLES[report["table"]]
    if not hasattr(module, "plot"):
        return []
    out = Path(plot_dir)
    out.mkdir(parents=True, exist_ok=True)
    return module.plot(report, out)


def run_summary(infos: list[Any], wall_s: float) -> dict[str, Any]:
    """How a table's runs went: the worker, the most workers / nodes any run had, the wall time of the table."""
    if not infos:
        return {"worker": None, "workers": 0, "nodes": 0, "wall_s": wall_s, "runs": 0}
    return {"worker": infos[0].worker, "workers": max(i.workers for i in infos), "nodes": max(i.nodes for i in infos),
            "wall_s": wall_s, "runs": len(infos), "resubmitted": sum(i.resubmitted for i in infos),
            "ray_address": infos[0].ray_address}


def run(args: argparse.Namespace) -> int:
    options_from_args(args)  # a bad --worker / --workers / --ray-address fails here, before any table work
    args.run_infos = []  # every run of the table's jobs (training/ablations/common.run) adds how it ran
    if args.samples_per_episode < 1:
        raise ValueError("--samples-per-episode must be >= 1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    report = TABLES[args.table].table(args)
    report["wall_s"] = time.perf_counter() - t0
    report["worker"] = run_summary(args.run_infos, report["wall_s"])
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(jsonable(report), indent=1))
    if args.plot_dir and hasattr(TABLES[args.table], "plot"):
        report["plots"] = plot_report(report, args.plot_dir)
        path.write_text(json.dumps(jsonable(report), indent=1))
    md = markdown(report)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(md)
    print(md)
    print(f"ablate {args.table}: {report['wall_s']:.1f} s -> {path}")
    return 0


__all__ = ["TABLES", "add_arguments", "run", "markdown", "plot_report"]
