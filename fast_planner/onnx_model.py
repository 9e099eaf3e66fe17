"""The planner on ONNX Runtime (`--runtime onnx`): the same `infer` as `PlannerNet.infer`, other kernels.

Two graphs: `perception` (camera, LiDAR, ego status -> BEV, ego and agent queries) and `decoder` (guidance
injection and the truncated diffusion, -> candidate scores and trajectories). The diffusion noise is an input
(drawn here from the same seeded generator as eager), and goal-free planning runs the same graph with
has_goal = 0: every goal term is multiplied by has_goal, which is what guidance dropout trains. The per-module
timings are `perception` and `diffusion` (the injection terms run inside the decoder graph).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from fast_planner.model import PlannerNet, candidate_sets, diffusion_noise, with_braking
from modelio.onnx_runtime import (
    PERCEPTION_INPUTS,
    OnnxGraph,
    PerceptionGraph,
    export_graph,
    export_mode,
    fingerprint,
    perception_example,
    resolve_export,
    to_numpy,
)
from perception.encoder import PerceptionOutput, check_input_shapes, prepare_inputs

KIND = "planner"
PARTS = ("perception", "decoder")
PERCEPTION_OUTPUTS = ("bev", "ego_query", "agent_queries")
DECODER_INPUTS = ("bev", "ego_query", "agent_queries", "noise", "mu", "b", "has_goal")
DECODER_OUTPUTS = ("scores", "trajectories")


class _Decoder(nn.Module):
    """Injection + truncated diffusion, the arithmetic of `PlannerNet._sample_fast` with the noise as input."""

    def __init__(self, net: PlannerNet) -> None:
        super().__init__()
        self.net = net

    def forward(
        self,
        bev: torch.Tensor,
        ego_query: torch.Tensor,
        agent_queries: torch.Tensor,
        noise: torch.Tensor,
        mu: torch.Tensor,
        b: torch.Tensor,
        has_goal: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        per = PerceptionOutput(bev=bev, tokens=bev.new_zeros(0), ego_query=ego_query, agent_queries=agent_queries)
        guidance = self.net.guidance_terms(per, mu, b, has_goal)
        logits, traj = self.net._sample_fast(per, guidance, None, noise)
        return torch.sigmoid(logits[0]), traj[0]


# config fields applied after the graphs (numpy, in `infer`): changing them needs no new export
POST_GRAPH_FIELDS = ("goal_select_weight", "goal_strength", "goal_free_modes", "goal_free_margin", "noise_draws",
                     "brake_decels", "map_goal_check", "map_select", "map_threshold")


def planner_fingerprint(net: PlannerNet) -> str:
    config = {k: v for k, v in net.cfg.to_dict().items() if k not in POST_GRAPH_FIELDS}
    return fingerprint(net, config, {"kind": KIND})


def _example(net: PlannerNet) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Example inputs of both graphs at the preset's shapes (batch 1), for tracing."""
    dev = net.anchors.device
    per_in = perception_example(net.cfg.perception, dev)
    with torch.no_grad():
        bev, ego, agents = PerceptionGraph(net, PERCEPTION_OUTPUTS)(**per_in)
    dec_in = {
        "bev": bev,
        "ego_query": ego,
        "agent_queries": agents,
        "noise": torch.zeros(1, net.cfg.n_anchors, net.cfg.horizon, 2, device=dev),
        "mu": torch.tensor([[30.0, 0.0]], device=dev),
        "b": torch.ones(1, 2, device=dev),
        "has_goal": torch.ones(1, device=dev),
    }
    return per_in, dec_in


def export_planner(net: PlannerNet, paths: dict[str, Path]) -> None:
    """Write the two graphs of `net` to `paths` (`perception`, `decoder`)."""
    net.eval()
    fp = planner_fingerprint(net)
    net._steps()  # memoise the timesteps: the exporter traces the list, not the linspace
    with export_mode():
        per_in, dec_in = _example(net)
        export_graph(
            PerceptionGraph(net, PERCEPTION_OUTPUTS),
            tuple(per_in.values()),
            PERCEPTION_INPUTS,
            PERCEPTION_OUTPUTS,
            paths["perception"],
            fp,
        )
        export_graph(_Decoder(net), tuple(dec_in.values()), DECODER_INPUTS, DECODER_OUTPUTS, paths["decoder"], fp)


class OnnxPlanner:
    """A `PlannerModel` that runs a `PlannerNet`'s exported graphs; `infer` returns what the eager one does."""

    runtime = "onnx"

    def __init__(self, net: PlannerNet, onnx_dir: str | Path | None = None, threads: int = 1) -> None:
        if not isinstance(net, PlannerNet):
            raise ValueError(f"runtime 'onnx' needs a PlannerNet, got {type(net).__name__}")
        self.net = net.eval()
        self.cfg = net.cfg
        self.vocab_id = net.vocab_id
        self.vocabulary = getattr(net, "vocabulary", None)
        fp = planner_fingerprint(net)
        self.paths = resolve_export(KIND, fp, PARTS, onnx_dir, lambda paths: export_planner(net, paths))
        self.perception = OnnxGraph(self.paths["perception"], fp, threads)
        self.decoder = OnnxGraph(self.paths["decoder"], fp, threads)
        self._noise: dict[int, np.ndarray] = {}

    def noise(self, seed: int) -> np.ndarray:
        """The diffusion noise eager draws for `seed` (same generator, same call), memoised per seed."""
        if seed not in self._noise:
            shape = (1, self.cfg.n_anchors, self.cfg.horizon, 2)
            gen = torch.Generator().manual_seed(seed)
            self._noise[seed] = to_numpy(diffusion_noise(shape, self.cfg.noise, gen))
        return self._noise[seed]

    def infer(
        self, sample: dict[str, np.ndarray], mu: np.ndarray | None = None, b: np.ndarray | None = None, seed: int = 0
    ) -> dict[str, Any]:
        """As `PlannerNet.infer`: mu None plans goal-free; the same checks, outputs and timing keys."""
        inputs = prepare_inputs(sample)
        check_input_shapes(inputs, self.cfg.perception)
        feed = {k: to_numpy(inputs[k]) for k in PERCEPTION_INPUTS}
        has_goal = mu is not None
        mu_a = np.zeros((1, 2), np.float32)
        b_a = np.zeros((1, 2), np.float32)
        if has_goal:
            mu_a = np.asarray(mu, dtype=np.float32).reshape(1, 2)
            if not np.isfinite(mu_a).all():
                raise ValueError("mu must be finite")
            if b is not None:
                b_a = np.asarray(b, dtype=np.float32).reshape(1, 2)
                if not (np.isfinite(b_a).all() and (b_a > 0).all()):
                    raise ValueError("b must be finite and > 0")
        t0 = time.perf_counter()
        per = self.perception.run(feed)
        t1 = time.perf_counter()
        prob = self.net.drivable_map(per["bev"])  # the map guard runs the semantic head eagerly on the BEV
        mu, goal_check = self.net.guard_goal(mu, prob)
        if goal_check == "dropped":
            has_goal = False
            mu_a = np.zeros((1, 2), np.float32)
        elif goal_check == "snapped":
            mu_a = np.asarray(mu, dtype=np.float32).reshape(1, 2)
        strength = np.array([self.cfg.goal_strength], np.float32)
        outs = [self.decoder.run({**per, "noise": self.noise(draw_seed), "mu": mu_a, "b": b_a,
                                  "has_goal": strength if goal else np.zeros(1, np.float32)})
                for goal, draw_seed in candidate_sets(True if has_goal else None, seed, self.cfg)]
        scores, cands = with_braking(np.concatenate([o["scores"] for o in outs]),
                                     np.concatenate([o["trajectories"] for o in outs]), feed["ego_status"][0], self.cfg)
        t2 = time.perf_counter()
        best = self.net.choose(scores, cands, mu, None if mu is None else b, prob, per["bev"], feed["ego_status"][0])
        return {
            "poses": cands[best].copy(),
            "candidate_scores": scores,
            "candidates": cands,
            "best_index": best,
            "goal": mu,
            "goal_check": goal_check,
            "timings": {"perception": (t1 - t0) * 1e3, "diffusion": (t2 - t1) * 1e3},
        }
