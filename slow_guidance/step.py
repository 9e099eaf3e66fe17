"""The guidance's per-frame step: sensor frame -> `Guidance`. One function, called by the live service, process
replay, closed-loop evaluation and the ablations; timings go to a `runtime.stats.Instrument` (a NodeStats or
any object with the same methods) and into the message's `latency_ms`.
"""

from __future__ import annotations

import time
from typing import Any, Protocol

import numpy as np

from runtime.stats import Instrument
from schemas.messages import Guidance, SensorFrame

SOURCE = "slow_guidance"


class GuidanceModel(Protocol):
    vocab_id: str

    def infer(self, sample: dict[str, np.ndarray]) -> dict[str, Any]:
        """-> raw_goal (2,), mu (2,), b (2,), dac_scores (K,), optional mu_next/b_next, timings {module: ms}."""
        ...


def compute_guidance(model: GuidanceModel, frame: SensorFrame, stats: Instrument) -> Guidance:
    """One guidance result for a frame; pure apart from `stats`."""
    t0 = time.perf_counter()
    out = model.infer(frame.to_sample())
    latency_ms = (time.perf_counter() - t0) * 1e3
    stats.record_many(out.get("timings", {}))
    stats.record("total", latency_ms)

    def vec(name: str) -> np.ndarray | None:
        v = out.get(name)
        return None if v is None else np.asarray(v, dtype=np.float32).reshape(2)

    return Guidance(
        stamp_ns=frame.stamp_ns,
        frame_id=frame.frame_id,
        valid=frame.valid,
        source=SOURCE,
        ego_pose=np.asarray(frame.ego_pose, dtype=np.float64),
        mu=vec("mu"),
        b=vec("b"),
        raw_goal=vec("raw_goal"),
        vocab_id=model.vocab_id,
        dac_scores=np.asarray(out["dac_scores"], dtype=np.float16),
        mu_next=vec("mu_next"),
        b_next=vec("b_next"),
        latency_ms=latency_ms,
    )
