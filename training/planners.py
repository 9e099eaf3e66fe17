"""One planner interface for evaluation, with an adapter for every row of the paper's tables.

`EvalPlanner.plan(sample, scene, goal) -> (8, 3)` ego-frame poses 0.5 s apart, where

- `sample` is the network input of the frame (camera, lidar_bev, ego_status: schemas.world_types.sample_fields),
  given to planners with `uses_sample`;
- `scene` is the scoring scene (scoring.scene.ScoringScene, privileged ground truth: map, agents, logged
  future), given only to planners with `uses_scene` (expert, pdm-closed, cv, stop);
- `goal` is `(mu, b)` in the frame's ego frame or None (goal-free, mode `none`), used by `guided` planners.

Guided planners (goalflow, mimir-gauss, mimir) also have the slow system: `guide(sample)` returns the
guidance of a frame (mu, b, raw goal, DAC scores, Gamma1/Gamma4 heads), so a closed loop can run it every
k-th frame and serve the frames between from a fast_planner.goal_cache.GoalCache over `vocabulary`.
`plan_frame(sample, scene)` is the single-rate shortcut (guidance on this very frame), used open-loop.

| name | paper row | checkpoints in the checkpoint dir (each `<name>.safetensors`) |
|---|---|---|
| cv | constant velocity | - |
| stop | stays where it is | - |
| expert | the logged (human/expert) future | - |
| pdm-closed | PDM-Closed-like rule-based reference | - |
| mlp | ego-status MLP | baseline_mlp |
| transfuser | TransFuser | baseline_transfuser |
| diffusiondrive | M0: planner without guidance | baseline_diffusiondrive |
| goalflow | M1: deterministic goal injection of the scorer's raw goal | baseline_goalflow + guidance |
| mimir-gauss | M2: Gaussian uncertainty guidance | baseline_mimir-gaussian + planner |
| mimir | M3: Laplace mu/b guidance | guidance + planner |
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fast_planner.config import NOISE_KINDS
from fast_planner.goal_cache import GoalCache
from fast_planner.step import guidance_sample, plan_frame
from modelio.checkpoint import SHIPPED_DIR, checkpoint_dirs
from runtime.stats import Instrument
from schemas.messages import SensorFrame
from schemas.presets import PRESETS
from slow_guidance.step import compute_guidance

Goal = tuple[np.ndarray, np.ndarray]
Sample = dict[str, np.ndarray]
HORIZON = 8

SCENE_PLANNERS = ("cv", "stop", "expert", "pdm-closed")
LEARNED_PLANNERS = ("mlp", "transfuser", "diffusiondrive", "goalflow", "mimir-gauss", "mimir")
PLANNER_NAMES = SCENE_PLANNERS + LEARNED_PLANNERS
ALIASES = {"mimir-gaussian": "mimir-gauss", "pdm_closed": "pdm-closed", "pdm": "pdm-closed", "constant-velocity": "cv"}
DEFAULT_PRESET = "tiny"

# planner -> the `mimir train ...` target that writes each checkpoint file it needs
_FILES: dict[str, list[tuple[str, str]]] = {
    "mlp": [("baseline_mlp.safetensors", "baseline mlp")],
    "transfuser": [("baseline_transfuser.safetensors", "baseline transfuser")],
    "diffusiondrive": [("baseline_diffusiondrive.safetensors", "baseline diffusiondrive")],
    "goalflow": [("baseline_goalflow.safetensors", "baseline goalflow"), ("guidance.safetensors", "guidance")],
    "mimir-gauss": [
        ("baseline_mimir-gaussian.safetensors", "baseline mimir-gaussian"),
        ("planner.safetensors", "planner"),
    ],
    "mimir": [("guidance.safetensors", "guidance"), ("planner.safetensors", "planner")],
}


def default_checkpoint_dir(preset: str = DEFAULT_PRESET) -> Path:
    """Where learned planners are looked up by default: the shipped <preset>/ (modelio.checkpoint's lookup order;
    the checkout's or installed checkpoints/<preset>/ when none has it, so the error names that)."""
    return next((d / preset for d in checkpoint_dirs() if (d / preset).is_dir()), SHIPPED_DIR / preset)


# Inference variants of a diffusion planner, for ablations: NAME@key=value@key=value, e.g.
# mimir@noise=none@trunc_t=0 or diffusiondrive@dir=runs/old. Keys: dir (checkpoint dir of this row), trunc_t,
# steps (DDIM steps), noise (iid, smooth, none), seed (an integer, or "frame": a new seed every call),
# goal_weight (W > 0: pick the candidate maximising log score + W * log Laplace(end | mu, b), a goal term in mode
# selection; GoalFlow picks the candidate nearest its goal), head (0: no score head), w_dac / w_nc / w_ep (the
# score head's selection weights, fast_planner/score_head.py), goal (0: the guidance runs and the goal cache
# is fed, but the planner is given no goal: what a guided row drives like without its goal), goal_strength (the
# has_goal factor of every goal term, in [0, 1]), free_modes (1: the goal-free candidates join the choice),
# free_margin (nats a goal-free candidate must win by), draws (noise draws decoded, each n_anchors
# candidates, all in the choice) and brake (decelerations in m/s^2, ':'-separated, e.g. brake=2:4: a braking
# copy of every candidate per deceleration joins the choice; brake=0: none).
HEAD_WEIGHT_KEYS = ("w_dac", "w_nc", "w_ep")
VARIANT_KEYS = ("dir", "trunc_t", "steps", "noise", "seed", "goal_weight", "goal_check", "map_select",
                "map_threshold", "head", "oracle_dac", "goal", "goal_strength", "free_modes",
                "free_margin", "draws", "brake", *HEAD_WEIGHT_KEYS)


def _switch(opts: dict[str, str], key: str) -> bool | None:
    """A 0/1 variant option: None when absent; ValueError (one line) for any other value."""
    if key not in opts:
        return None
    if opts[key] not in ("0", "1"):
        raise ValueError(f"{key} must be 0 or 1, got {opts[key]!r}")
    return opts[key] == "1"


def split_variant(name: str) -> tuple[str, dict[str, str]]:
    """'mimir@noise=iid' -> ('mimir', {'noise': 'iid'}); ValueError (one line) for a malformed option."""
    base, *opts = name.split("@")
    out = {}
    for opt in opts:
        key, sep, value = opt.partition("=")
        if not sep or key not in VARIANT_KEYS or not value:
            raise ValueError(f"bad planner option {opt!r} in {name!r}; use key=value with key in "
                             f"{', '.join(VARIANT_KEYS)}")
        out[key] = value
    return base, out


def canonical_name(name: str) -> str:
    """The planner's canonical name (with its @options); ValueError (one line) for an unknown one."""
    base, opts = split_variant(name.strip())
    key = ALIASES.get(base.lower(), base.lower())
    if key not in PLANNER_NAMES:
        raise ValueError(f"unknown planner {name!r}; choose one of {', '.join(PLANNER_NAMES)}")
    if opts and key not in ("diffusiondrive", "goalflow", "mimir-gauss", "mimir"):
        raise ValueError(f"planner options ({name!r}) apply to the diffusion planners only")
    return "@".join([key, *(f"{k}={v}" for k, v in opts.items())])


def check_poses(poses: Any) -> np.ndarray:
    """(8, 3) float64 poses, or ValueError naming what is wrong."""
    arr = np.asarray(poses, dtype=np.float64)
    if arr.shape != (HORIZON, 3):
        raise ValueError(f"a plan must be ({HORIZON}, 3) poses, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("plan contains non-finite poses")
    return arr


def safe_plan(counters: dict[str, int], fn: Callable[..., Any], *args: Any) -> np.ndarray:
    """fn(*args)'s plan (or the poses of a (poses, mode) pair), or the stop plan (counted `invalid_plans`)
    when the planner returns garbage: one bad plan is scored as standing still, never a crash."""
    try:
        out = fn(*args)
        return check_poses(out[0] if isinstance(out, tuple) else out)
    except ValueError:
        counters["invalid_plans"] = counters.get("invalid_plans", 0) + 1
        return np.zeros((HORIZON, 3))


def _preset_of(perception_cfg: Any) -> str:
    """Name of the preset whose sensor sizes match a network's perception config."""
    for name, p in PRESETS.items():
        if (tuple(p.sensors.camera_hw) == tuple(perception_cfg.camera_hw)
                and tuple(p.sensors.bev_hw) == tuple(perception_cfg.bev_hw)):
            return name
    raise ValueError(f"no preset has camera {perception_cfg.camera_hw} and BEV {perception_cfg.bev_hw}")


class EvalPlanner:
    """Base class: what an evaluation protocol may ask of a planner (see the module docstring)."""

    name: str = ""
    uses_scene: bool = False  # plans from the privileged scoring scene
    uses_sample: bool = False  # plans from sensor inputs
    guided: bool = False  # has a slow guidance system: guide() and a goal in plan()
    preset: str | None = None  # sensor preset of the inputs it expects (learned planners)
    vocabulary: np.ndarray | None = None  # (K, 2) goal vocabulary of the guidance (guided planners)
    vocab_id: str = ""

    def guide(self, sample: Sample) -> dict[str, Any] | None:
        """The slow system on one frame: {mu, b, raw_goal, dac_scores, mu_next, b_next, vocab_id}; None if
        the planner has no guidance."""
        return None

    def plan(self, sample: Sample | None, scene: Any | None, goal: Goal | None = None) -> np.ndarray:
        raise NotImplementedError

    def plan_frame(self, sample: Sample | None, scene: Any | None) -> tuple[np.ndarray, str]:
        """Single-rate planning (guidance on this very frame) -> (poses, guidance mode)."""
        g = self.guide(sample) if self.guided and sample is not None else None
        goal = None if g is None else (g["mu"], g["b"])
        return check_poses(self.plan(sample, scene, goal)), ("fresh" if goal is not None else "none")

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}>"


class ScenePlanner(EvalPlanner):
    """A rule-based planner on the scoring scene (cv, stop, expert, pdm-closed)."""

    uses_scene = True

    def __init__(self, name: str, fn: Callable[[Any], np.ndarray]) -> None:
        self.name = name
        self.fn = fn

    def plan(self, sample: Sample | None, scene: Any | None, goal: Goal | None = None) -> np.ndarray:
        if scene is None:
            raise ValueError(f"planner {self.name!r} needs the scoring scene")
        return check_poses(self.fn(scene))


class BaselineNetPlanner(EvalPlanner):
    """mlp / transfuser: a single network from sensors (and ego status) to poses."""

    uses_sample = True

    def __init__(self, name: str, model: Any) -> None:
        self.name = name
        self.model = model
        self.preset = model.preset

    def plan(self, sample: Sample | None, scene: Any | None, goal: Goal | None = None) -> np.ndarray:
        if sample is None:
            raise ValueError(f"planner {self.name!r} needs the sensor sample")
        return check_poses(self.model.infer(sample)["poses"])


class DiffusionPlanner(EvalPlanner):
    """The truncated-diffusion planner (fast_planner.PlannerNet), optionally with a guidance net.

    goal_source: "none" (diffusiondrive, M0), "raw" (goalflow, M1: the scorer's raw goal, injected as
    certain), "mu" (mimir-gauss M2 / mimir M3: the uncertainty module's mu and b).
    """

    uses_sample = True

    def __init__(self, name: str, planner: Any, guidance: Any | None = None, goal_source: str = "none",
                 seed: int = 0) -> None:
        if goal_source not in ("none", "raw", "mu"):
            raise ValueError(f"goal_source must be none, raw or mu, got {goal_source!r}")
        if goal_source != "none" and guidance is None:
            raise ValueError(f"planner {name!r} needs a guidance network")
        if guidance is not None and planner.vocab_id and guidance.vocab_id != planner.vocab_id:
            raise ValueError(f"planner {name!r}: guidance vocabulary {guidance.vocab_id} differs from the "
                             f"planner's {planner.vocab_id}; use checkpoints of one training run")
        self.name = name
        self.planner = planner
        self.guidance = guidance if goal_source != "none" else None
        self.goal_source = goal_source
        self.guided = self.guidance is not None
        self.seed: int | None = seed  # None: a new noise seed every call (ablation only; the runtime uses 0)
        self.last_mode: int | None = None
        self._calls = 0
        # oracle_dac=1 (closed-loop ablation only): the guidance's DAC verdicts come from the world's true map;
        # the episode runner sets `dac_verdicts` (K,) bool for the current frame before each guidance call
        self.oracle_dac = False
        self.dac_verdicts: np.ndarray | None = None
        self.goal_free = False  # goal=0: plan without the goal the cache hands over
        self.preset = _preset_of(planner.cfg.perception)
        if self.guidance is not None:
            gp = _preset_of(self.guidance.cfg.perception)
            if gp != self.preset:
                raise ValueError(f"planner {name!r}: guidance preset {gp!r} differs from the planner's {self.preset!r}")
            self.vocabulary = np.asarray(self.guidance.vocabulary, dtype=np.float64)[:, :2]
            self.vocab_id = str(self.guidance.vocab_id)

    def guide(self, sample: Sample) -> dict[str, Any] | None:
        if self.guidance is None:
            return None
        if self.oracle_dac:
            if self.dac_verdicts is None:  # not a ValueError: guide_step would count it as invalid guidance
                raise RuntimeError(f"planner {self.name!r}: oracle_dac=1 needs the world's map (closed loop only)")
            out = self.guidance.infer(sample, dac_override=self.dac_verdicts)
            self.dac_verdicts = None  # one frame's verdicts serve that frame only
        else:
            out = self.guidance.infer(sample)
        if self.goal_source == "raw":  # GoalFlow-like: the raw goal, taken as certain (b is not used)
            return {"mu": np.asarray(out["raw_goal"], np.float64), "b": np.ones(2), "raw_goal": out["raw_goal"],
                    "dac_scores": out["dac_scores"], "mu_next": None, "b_next": None, "vocab_id": out["vocab_id"],
                    "timings": out.get("timings", {})}
        return {"mu": np.asarray(out["mu"], np.float64), "b": np.asarray(out["b"], np.float64),
                "raw_goal": out["raw_goal"], "dac_scores": out["dac_scores"], "mu_next": out.get("mu_next"),
                "b_next": out.get("b_next"), "vocab_id": out["vocab_id"], "timings": out.get("timings", {})}

    def plan(self, sample: Sample | None, scene: Any | None, goal: Goal | None = None) -> np.ndarray:
        if sample is None:
            raise ValueError(f"planner {self.name!r} needs the sensor sample")
        mu = b = None
        if goal is not None and self.guidance is not None and not self.goal_free:
            mu = np.asarray(goal[0], np.float32).reshape(2)
            b = None if self.goal_source == "raw" else np.asarray(goal[1], np.float32).reshape(2)
        self._calls += 1
        seed = self.seed if self.seed is not None else 1_000_003 * self._calls
        self.last_mode = None  # which anchor's candidate was driven (the open-loop table's mode switches)
        self.last_goal_check, self.last_goal = "off", None  # the map guard's verdict and the goal it injected
        out = self.planner.infer(sample, mu, b, seed=seed)
        self.last_mode = int(out["best_index"])
        self.last_goal_check, self.last_goal = str(out.get("goal_check", "off")), out.get("goal")
        return check_poses(out["poses"])

    def apply_options(self, opts: dict[str, str]) -> None:
        """Inference options of a planner variant (see VARIANT_KEYS); the weights stay as trained."""
        cfg = self.planner.cfg
        try:
            if "trunc_t" in opts:
                cfg.trunc_t = int(opts["trunc_t"])
            if "steps" in opts:
                cfg.infer_steps = int(opts["steps"])
            if "seed" in opts:
                self.seed = None if opts["seed"] == "frame" else int(opts["seed"])
            if "goal_weight" in opts:
                cfg.goal_select_weight = float(opts["goal_weight"])
            if "draws" in opts:
                cfg.noise_draws = int(opts["draws"])
            if "goal_strength" in opts:
                cfg.goal_strength = float(opts["goal_strength"])
            if "free_margin" in opts:
                cfg.goal_free_margin = float(opts["free_margin"])
            if "brake" in opts:
                cfg.brake_decels = () if opts["brake"] == "0" else tuple(float(a) for a in opts["brake"].split(":"))
            for key in ("goal", "oracle_dac"):  # switches of the guidance's part
                if _switch(opts, key) is not None and self.guidance is None:
                    raise ValueError(f"{key} needs a guidance network")
            if (goal := _switch(opts, "goal")) is not None:
                self.goal_free = not goal
            if (oracle := _switch(opts, "oracle_dac")) is not None:
                self.oracle_dac = oracle
            for key, field_name in (("goal_check", "map_goal_check"), ("map_select", "map_select"),
                                    ("free_modes", "goal_free_modes")):
                if (on := _switch(opts, key)) is not None:
                    setattr(cfg, field_name, on)
            head_on = _switch(opts, "head")  # head=0: the classifier alone picks (the planner before its head)
            if head_on is False:
                self.planner.attach_score_head(None)
            elif head_on and self.planner.score_head is None:
                raise ValueError("head=1 but the planner has no score head file beside it")
            for key in HEAD_WEIGHT_KEYS:
                if key in opts:
                    head = self.planner.score_head
                    if head is None:
                        raise ValueError(f"{key} needs a score head, and this planner has none (or head=0)")
                    weight = float(opts[key])
                    if not weight >= 0:
                        raise ValueError(f"{key} must be >= 0, got {opts[key]!r}")
                    setattr(head.cfg, key, weight)
            if "map_threshold" in opts:
                cfg.map_threshold = float(opts["map_threshold"])
            cfg.check_inference_options()
        except ValueError as e:
            raise ValueError(f"planner {self.name!r}: {e}") from None
        if "noise" in opts:
            if opts["noise"] not in NOISE_KINDS:
                raise ValueError(f"planner {self.name!r}: noise must be one of {', '.join(NOISE_KINDS)}")
            cfg.noise = opts["noise"]


def _scene_planner(name: str) -> ScenePlanner:
    from scoring.reference import constant_velocity_plan, expert_plan, reference_plan, stop_plan

    fns = {"cv": constant_velocity_plan, "stop": stop_plan, "expert": expert_plan, "pdm-closed": reference_plan}
    return ScenePlanner(name, fns[name])


def checkpoint_paths(name: str, checkpoint_dir: str | Path | None = None) -> list[Path]:
    """The checkpoint files a planner needs (empty for rule-based ones); FileNotFoundError (one line) if
    one is missing."""
    name, opts = split_variant(canonical_name(name))
    checkpoint_dir = opts.get("dir", checkpoint_dir)
    root = Path(checkpoint_dir) if checkpoint_dir is not None else default_checkpoint_dir()
    paths = []
    for fname, target in _FILES.get(name, []):
        path = root / fname
        if not path.is_file():
            raise FileNotFoundError(f"planner {name!r} needs checkpoint {path}; train it with "
                                    f"`mimir train {target} --data DATA --out {root}`")
        paths.append(path)
    return paths


_LOADED: dict[tuple, EvalPlanner] = {}  # per-process cache: workers load a planner once


def get_planner(name: str, checkpoint_dir: str | Path | None, device: str = "cpu") -> EvalPlanner:
    """`load_planner_by_name`, loaded once per process (evaluation and ablation workers reuse it)."""
    key = (name, None if checkpoint_dir is None else str(checkpoint_dir), device)
    if key not in _LOADED:
        _LOADED[key] = load_planner_by_name(name, checkpoint_dir, device)
    return _LOADED[key]


def load_planner_by_name(name: str, checkpoint_dir: str | Path | None = None, device: str = "cpu",
                         score_head: bool = True) -> EvalPlanner:
    """Build the evaluation planner `name` (PLANNER_NAMES); learned ones load their checkpoints from
    `checkpoint_dir` (default checkpoints/tiny/). One-line ValueError / FileNotFoundError on any problem.
    A diffusion row's score head file is not read with `@head=0` or score_head=False, so a stale head does not
    stop the row that does without it (or the command that retrains it)."""
    full = canonical_name(name)
    name, opts = split_variant(full)
    if opts:
        with_head = score_head and opts.get("head") != "0"
        pl = load_planner_by_name(name, opts.get("dir", checkpoint_dir), device, with_head)
        pl.name = full
        pl.apply_options(opts)  # type: ignore[attr-defined]
        return pl
    if name in SCENE_PLANNERS:
        return _scene_planner(name)
    paths = checkpoint_paths(name, checkpoint_dir)
    if name in ("mlp", "transfuser"):
        from training.baselines import load_baseline

        return BaselineNetPlanner(name, load_baseline(paths[0], name, device=device))
    from fast_planner.model import load_planner
    from slow_guidance.model import load_guidance

    if name == "diffusiondrive":
        net = load_planner(paths[0], device=device, score_head=score_head)
        if net.cfg.guidance != "none":
            raise ValueError(f"{paths[0]} is a {net.cfg.guidance!r}-guidance planner, diffusiondrive needs 'none'")
        return DiffusionPlanner(name, net)
    if name == "goalflow":
        net = load_planner(paths[0], device=device, score_head=score_head)
        if net.cfg.guidance != "deterministic":
            raise ValueError(f"{paths[0]} is a {net.cfg.guidance!r}-guidance planner, goalflow needs 'deterministic'")
        return DiffusionPlanner(name, net, load_guidance(paths[1], device=device), goal_source="raw")
    if name == "mimir-gauss":
        guid, net = load_guidance(paths[0], device=device), load_planner(paths[1], device=device, score_head=score_head)
        if guid.cfg.distribution != "gaussian":
            raise ValueError(f"{paths[0]} is a {guid.cfg.distribution!r} guidance net, mimir-gauss needs 'gaussian'")
        return DiffusionPlanner(name, net, guid, goal_source="mu")
    guid, net = load_guidance(paths[0], device=device), load_planner(paths[1], device=device, score_head=score_head)
    if net.cfg.guidance != "uncertainty":
        raise ValueError(f"{paths[1]} is a {net.cfg.guidance!r}-guidance planner, mimir needs 'uncertainty'")
    return DiffusionPlanner(name, net, guid, goal_source="mu")


class StepPlanner:
    """An EvalPlanner as the planner step's model (fast_planner.step.PlannerModel), so evaluation and the
    ablations run the very step the live planner runs. Rule-based planners read `scene` (set per frame);
    `override` (set per frame, then cleared) replaces the plan, e.g. the expert's fallback."""

    def __init__(self, planner: EvalPlanner, counters: dict[str, int]) -> None:
        self.planner = planner
        self.counters = counters
        self.vocab_id = planner.vocab_id
        self.vocabulary = planner.vocabulary if planner.vocabulary is not None else np.zeros((0, 2))
        self.scene: Any | None = None
        self.override: np.ndarray | None = None

    def infer(self, sample: Sample, mu: np.ndarray | None, b: np.ndarray | None) -> dict[str, Any]:
        if self.override is not None:
            poses, self.override = check_poses(self.override), None
        else:
            goal = None if mu is None else (mu, b)
            pl = self.planner
            poses = safe_plan(self.counters, pl.plan, sample if pl.uses_sample else None, self.scene, goal)
            check = getattr(pl, "last_goal_check", "off")  # only diffusion planners have a map guard
            if mu is not None and check != "off":
                self.counters[f"goal_{check}"] = self.counters.get(f"goal_{check}", 0) + 1
                return {"poses": poses, "candidate_scores": np.zeros(1, np.float32), "goal_check": check,
                        "goal": getattr(pl, "last_goal", None)}
        return {"poses": poses, "candidate_scores": np.zeros(1, np.float32)}


class StepGuidance:
    """A guided EvalPlanner's slow system as the guidance step's model (slow_guidance.step.GuidanceModel)."""

    def __init__(self, planner: EvalPlanner) -> None:
        if not planner.guided:
            raise ValueError(f"planner {planner.name!r} has no guidance system")
        self.planner = planner
        self.vocab_id = planner.vocab_id

    def infer(self, sample: Sample) -> dict[str, Any]:
        out = self.planner.guide(sample)
        if out is None:
            raise ValueError(f"planner {self.planner.name!r} returned no guidance")
        return out


def plan_single_rate(planner: EvalPlanner, frame: SensorFrame | None, scene: Any | None, counters: dict[str, int],
                     hook: Instrument) -> np.ndarray:
    """Single-rate planning of one frame through the services' steps: the guidance step on this very frame,
    its goal through a fresh goal cache (mode `fresh`), the planner step. Rule-based planners (no sensors) plan
    from the scene. The open-loop protocols and tables call this instead of the networks directly."""
    if not planner.uses_sample or frame is None:
        return safe_plan(counters, planner.plan, None, scene, None)
    model = StepPlanner(planner, counters)
    model.scene = scene
    cache = None
    if planner.guided and planner.vocabulary is not None:
        cache = GoalCache(planner.vocabulary, planner.vocab_id)
        guide_step(cache, planner, frame, counters, hook)
    return np.asarray(plan_frame(model, cache, frame, hook, source="eval").poses, np.float64)


def guide_step(cache: GoalCache, planner: EvalPlanner, frame: SensorFrame, counters: dict[str, int],
               hook: Instrument) -> None:
    """The guidance step on `frame` into the cache; guidance that fails validation (as a live planner would
    reject it) is counted `invalid_guidance` and the frame is served by the cache as it is."""
    try:
        cache.update_guidance(guidance_sample(compute_guidance(StepGuidance(planner), frame, hook)))
    except ValueError:
        counters["invalid_guidance"] = counters.get("invalid_guidance", 0) + 1


def drive_closed_episode(ep: Any, planner: EvalPlanner, model: Any, hook: Instrument, counters: dict[str, int],
                         every_k: int, extension: str, source: str,
                         after_plan: Callable[[int], None] | None = None,
                         perturb: Callable[[Any], Any] | None = None) -> None:
    """Drive a world.episode.ClosedLoopEpisode to its end with the live steps: the guidance step every k-th frame
    into a goal cache, the planner step (`model`) every frame. `after_plan(log_step)` runs once the frame's plan is
    taken and before the world moves, so it sees the state the plan was made at (training data from the planner's
    own states: training.score_head, training.dagger). `perturb(plan) -> plan` changes the plan before the car
    drives it (training.dagger's drift: states off the planner's own line)."""
    cache = None
    if planner.guided and planner.vocabulary is not None:
        cache = GoalCache(planner.vocabulary, planner.vocab_id, extension=extension)
    while not ep.done:
        frame, _truth = ep.frame_messages()
        if cache is not None and frame.frame_id % every_k == 0:
            guide_step(cache, planner, frame, counters, hook)
        plan = plan_frame(model, cache, frame, hook, source=source)
        if perturb is not None and plan is not None:
            plan = perturb(plan)
        ep.take_plan(plan)
        if after_plan is not None:
            after_plan(ep.log_step)
        ep.advance()
