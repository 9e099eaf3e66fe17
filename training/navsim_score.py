"""`mimir navsim score`: a planner's trajectories on converted NAVSIM scenes, scored by upstream NAVSIM's own
`pdm_score` where upstream NAVSIM is installed, by the unofficial proxy (training.navsim_proxy) where it is not;
and the submission pickle upstream's `run_pdm_score_from_submission.py` reads.

Upstream NAVSIM is not on the package index: the index's `navsim` is an unrelated 2021 "Navigation Simulator",
so `pip install navsim` installs the wrong package. Upstream is recognised by its modules (UPSTREAM_MODULES), and a
`navsim` without them is named as the wrong one. With upstream and its metric cache (`--metric-cache`, built by
its run_metric_caching.py from the nuPlan maps) every token is scored as upstream's run_pdm_score scores it:
`pdm_score(metric_cache, Trajectory(poses, 8 x 0.5 s), simulator.proposal_sampling, PDMSimulator, PDMScorer)` on
the 4 s / 0.1 s proposal sampling, one token at a time in timestamp order (log, then frame), as NAVSIM's metric
cache loader hands them out. What comes back (v1.1: a PDMResults per token; v2: a one-row DataFrame) is kept per
token and averaged; the mean `score` is v1.1's PDMS. EPDMS on navtest needs the previous frame's simulation for
EC: upstream's run_pdm_score_one_stage.py does that (docs/navsim.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import importlib.metadata
import importlib.util
import inspect
import json
import math
import os
import pickle
import time
from pathlib import Path
from typing import Any

import numpy as np

# the modules this runner uses; the index's `navsim` has none of them
UPSTREAM_MODULES = {
    "Trajectory": "navsim.common.dataclasses",
    "MetricCacheLoader": "navsim.common.dataloader",
    "pdm_score": "navsim.evaluate.pdm_score",
    "PDMSimulator": "navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator",
    "PDMScorer": "navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer",
    "PDMScorerConfig": "navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer",
    "TrajectorySampling": "nuplan.planning.simulation.trajectory.trajectory_sampling",
}
# NAVSIM v2's pdm_score also takes the traffic policy; the one-stage default is log replay (non-reactive)
LOG_REPLAY_POLICY = ("navsim.traffic_agents_policies.log_replay_traffic_agents", "LogReplayTrafficAgents")
PROPOSAL_SAMPLING = {"num_poses": 40, "interval_length": 0.1}  # upstream's proposal_sampling: 4 s at 0.1 s
SUBMISSION_KEYS = ("team_name", "authors", "email", "institution", "country / region")


def _has_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):  # a parent package that is not there, or not a package
        return False


def upstream_api() -> tuple[dict[str, Any] | None, str]:
    """(upstream NAVSIM's classes and functions, its description) or (None, why not: absent or the wrong one)."""
    if not _has_module("navsim"):
        return None, ("NAVSIM is not installed (install it from its repository: git clone "
                      "https://github.com/autonomousvision/navsim && pip install -e navsim)")
    lacking = sorted({m for m in UPSTREAM_MODULES.values() if not _has_module(m)})
    if lacking:
        spec = importlib.util.find_spec("navsim")
        where = (spec.origin or "?") if spec else "?"
        try:
            version = importlib.metadata.version("navsim")
        except importlib.metadata.PackageNotFoundError:
            version = "unknown version"
        return None, (f"the installed `navsim` ({version}, {where}) is not autonomousvision's NAVSIM: it lacks "
                      f"{lacking[0]}; the package index's `navsim` is an unrelated simulator, install NAVSIM from "
                      "its repository (pip install -e <navsim checkout>) with nuplan-devkit")
    api = {name: getattr(importlib.import_module(mod), name) for name, mod in UPSTREAM_MODULES.items()}
    try:
        version = importlib.metadata.version("navsim")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown version"
    api["version"] = version
    return api, f"upstream NAVSIM {version} ({inspect.getsourcefile(api['pdm_score']) or '?'})"


# -------------------------------------------------------------------------------------------- submission
def write_submission(path: str | Path, trajectories: dict[str, np.ndarray], api: dict[str, Any],
                     meta: dict[str, Any]) -> Path:
    """The pickle upstream's run_create_submission_pickle.py writes and run_pdm_score_from_submission.py reads:
    {team_name, authors, email, institution, "country / region", "predictions": [{token: Trajectory}]}, each
    Trajectory upstream's own class (the pickle names it) with 8 poses 0.5 s apart. Written atomically."""
    sampling = api["TrajectorySampling"](time_horizon=4, interval_length=0.5)
    predictions = {}
    for token, poses in trajectories.items():
        p = np.asarray(poses, dtype=np.float32)
        if p.shape != (8, 3) or not np.all(np.isfinite(p)):
            raise ValueError(f"token {token}: a trajectory is 8 finite (x, y, heading) poses, got {p.shape}")
        predictions[str(token)] = api["Trajectory"](p, sampling)
    submission = {k: meta.get(k, "") for k in SUBMISSION_KEYS}
    submission["predictions"] = [predictions]
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "wb") as f:
        pickle.dump(submission, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, out)
    return out


# ---------------------------------------------------------------------------------------------- scoring
def _row(result: Any) -> dict[str, float]:
    """One token's upstream result (v1.1 PDMResults dataclass, v2 one-row DataFrame, or a mapping) -> floats."""
    if hasattr(result, "iloc"):
        result = result.iloc[0].to_dict()
    elif dataclasses.is_dataclass(result):
        result = dataclasses.asdict(result)
    out = {}
    for k, v in dict(result).items():
        try:
            out[str(k)] = float(v)
        except (TypeError, ValueError):
            continue
    return out


class UpstreamScorer:
    """Upstream's pdm_score with the simulator and scorer its run_pdm_score builds (default configs)."""

    def __init__(self, api: dict[str, Any], metric_cache: str | Path) -> None:
        root = Path(metric_cache)
        if not root.is_dir():
            raise FileNotFoundError(f"metric cache {root} not found (build it with NAVSIM's run_metric_caching.py)")
        self.api = api
        self.loader = api["MetricCacheLoader"](root)
        self.tokens = set(self.loader.tokens)
        sampling = api["TrajectorySampling"](**PROPOSAL_SAMPLING)
        self.simulator = api["PDMSimulator"](sampling)
        self.scorer = api["PDMScorer"](sampling, api["PDMScorerConfig"]())
        self.extra: dict[str, Any] = {}
        if "traffic_agents_policy" in inspect.signature(api["pdm_score"]).parameters:  # NAVSIM v2
            try:
                policy = getattr(importlib.import_module(LOG_REPLAY_POLICY[0]), LOG_REPLAY_POLICY[1])
            except (ImportError, AttributeError):
                raise ValueError(f"this NAVSIM's pdm_score wants a traffic_agents_policy and "
                                 f"{'.'.join(LOG_REPLAY_POLICY)} is not there; score with its "
                                 "run_pdm_score_one_stage.py instead (docs/navsim.md)") from None
            self.extra["traffic_agents_policy"] = policy(self.simulator.proposal_sampling)
        self.sampling = api["TrajectorySampling"](time_horizon=4, interval_length=0.5)

    def score(self, token: str, poses: np.ndarray) -> dict[str, float]:
        trajectory = self.api["Trajectory"](np.asarray(poses, dtype=np.float32), self.sampling)
        result = self.api["pdm_score"](metric_cache=self.loader.get_from_token(token), model_trajectory=trajectory,
                                       future_sampling=self.simulator.proposal_sampling, simulator=self.simulator,
                                       scorer=self.scorer, **self.extra)
        return _row(result)


def score(args: argparse.Namespace) -> dict[str, Any]:
    """Plan every scene of --data (timestamp order), write the submission, score officially or by proxy."""
    from training.navsim_proxy import MISSING, load_planner, planned_samples, sample_scores
    from training.planners import canonical_name

    api, about = upstream_api()
    if api is None and (args.metric_cache or args.submission):
        what = "--metric-cache (upstream's pdm_score)" if args.metric_cache else "--submission (upstream's Trajectory)"
        raise ValueError(f"{what} needs upstream NAVSIM: {about}")
    planner_name = canonical_name(args.planner)
    reader, planner = load_planner(args.data, planner_name, args.checkpoint_dir, args.device)
    episodes = sorted(reader.episodes[: args.episodes] if args.episodes is not None else reader.episodes,
                      key=lambda e: e.get("log_name", ""))
    official = api is not None and args.metric_cache is not None
    scorer = UpstreamScorer(api, args.metric_cache) if official else None
    counters: dict[str, int] = {}
    records: list[dict[str, Any]] = []
    plans: dict[str, np.ndarray] = {}
    t0 = time.perf_counter()
    for token, log, step, plan, s in planned_samples(reader, planner, episodes, args.max_samples_per_episode,
                                                     counters):
        plans[token] = plan
        rec: dict[str, Any] = {"token": token, "log_name": log, "step": step}
        if scorer is None:
            rec.update(valid=True, **sample_scores(plan, s))
        elif token not in scorer.tokens:
            counters["not_in_metric_cache"] = counters.get("not_in_metric_cache", 0) + 1
            continue
        else:
            try:
                rec.update(valid=True, **scorer.score(token, plan))
            except Exception as exc:  # noqa: BLE001 - upstream marks such a row invalid; so do we, with the reason
                counters["invalid_rows"] = counters.get("invalid_rows", 0) + 1
                rec.update(valid=False, error=f"{type(exc).__name__}: {str(exc)[:200]}")
        records.append(rec)
    wall = time.perf_counter() - t0
    valid = [r for r in records if r["valid"]]
    keys = sorted({k for r in valid for k, v in r.items() if isinstance(v, float)})
    means = {k: float(np.mean([r[k] for r in valid if k in r])) for k in keys}
    report: dict[str, Any] = {
        "planner": planner_name, "data": args.data, "checkpoint_dir": args.checkpoint_dir, "n": len(records),
        "n_valid": len(valid), "order": "log name, then frame (timestamp)", "counters": counters, "wall_s": wall,
        "official": official, "scorer": "upstream pdm_score" if official else "proxy", "upstream": about,
        "metrics": means, "pdms": means.get("score") if official else None, "records": records}
    if not official:
        report["why_proxy"] = ("no --metric-cache given" if api is not None else about)
        report["missing_sub_scores"] = list(MISSING)
    if args.submission:
        meta = {"team_name": args.team_name, "authors": [a.strip() for a in args.authors.split(",") if a.strip()],
                "email": args.email, "institution": args.institution, "country / region": args.country}
        report["submission"] = str(write_submission(args.submission, plans, api, meta))
    return report


# --------------------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = ("Score a planner on converted NAVSIM scenes (mimir data navsim): upstream NAVSIM's own "
                          "pdm_score with --metric-cache where upstream is installed, else the UNOFFICIAL proxy; "
                          "--submission writes the pickle NAVSIM's run_pdm_score_from_submission.py reads.")
    parser.add_argument("--data", required=True, help="a dataset folder written by `mimir data navsim`")
    parser.add_argument("--planner", default="mimir", help="a learned planner (default mimir)")
    parser.add_argument("--checkpoint-dir", default=None, help="its checkpoints (default checkpoints/tiny/)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--metric-cache", default=None, help="NAVSIM's metric cache of the same split (official "
                        "scores; needs upstream NAVSIM importable)")
    parser.add_argument("--submission", default=None, help="also write the submission pickle here")
    parser.add_argument("--team-name", default="mimir")
    parser.add_argument("--authors", default="", help="comma list")
    parser.add_argument("--email", default="")
    parser.add_argument("--institution", default="")
    parser.add_argument("--country", default="", help="the submission's 'country / region'")
    parser.add_argument("--episodes", type=int, default=None, help="only the first N logs")
    parser.add_argument("--max-samples-per-episode", type=int, default=None, help="at most N scenes per log")
    parser.add_argument("--json", default=None, help="write the report here")


def run(args: argparse.Namespace) -> int:
    from training.jobs import jsonable

    rep = score(args)
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(jsonable(rep), indent=1))
    shown = " ".join(f"{k}={v:.3f}" for k, v in rep["metrics"].items() if math.isfinite(v))
    kind = (f"OFFICIAL ({rep['upstream']})" if rep["official"] else
            f"UNOFFICIAL proxy ({rep['why_proxy']})")
    print(f"{rep['planner']} on {rep['data']}: n={rep['n']} valid={rep['n_valid']} {kind}: {shown}")
    if rep["counters"]:
        print("counters: " + ", ".join(f"{k} {v}" for k, v in sorted(rep["counters"].items())))
    if rep.get("submission"):
        print(f"submission: {rep['submission']}")
    return 0 if rep["n_valid"] else 1
