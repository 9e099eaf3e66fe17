"""Box overlap for the scorer: separating-axis test of rectangles with a bounding-circle prefilter.

Its own module because both the scene (removing agents that overlap the ego at t = 0) and the sub-metrics
(collisions, TTC) need it, and the sub-metrics import the scene.
"""

from __future__ import annotations

import numpy as np


def _sat(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis overlap of same-shape (K, 4, 2) rectangles (touching counts)."""
    axes = np.concatenate([a[:, 1:3] - a[:, 0:2], b[:, 1:3] - b[:, 0:2]], axis=1)  # (K, 4, 2)
    pa = np.einsum("kad,kcd->kac", axes, a)
    pb = np.einsum("kad,kcd->kac", axes, b)
    sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~sep.any(-1)


def bounding_circles(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 2) rectangles -> centres (..., 2) and radii (...) of circles containing them."""
    c = boxes.mean(axis=-2)
    return c, np.sqrt(((boxes - c[..., None, :]) ** 2).sum(-1)).max(-1)


def boxes_overlap(a: np.ndarray, b: np.ndarray, circles_a: tuple[np.ndarray, np.ndarray] | None = None,
                  circles_b: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Separating-axis test on broadcastable (..., 4, 2) rectangles: touching counts, NaN boxes never hit.

    Bounding circles (`bounding_circles`, or precomputed ones of the same leading shape) prefilter the pairs:
    disjoint circles cannot overlap, so only near pairs run the SAT.
    """
    shape = np.broadcast_shapes(a.shape, b.shape)
    ca, ra = bounding_circles(a) if circles_a is None else circles_a
    cb, rb = bounding_circles(b) if circles_b is None else circles_b
    d2 = ((ca - cb) ** 2).sum(-1)
    reach = (ra + rb) * (1.0 + 1e-9) + 1e-9
    with np.errstate(invalid="ignore"):
        near = np.broadcast_to(d2 <= reach * reach, shape[:-2])  # NaN boxes compare False
    out = np.zeros(shape[:-2], dtype=bool)
    if near.ndim == 0:  # one pair
        return _sat(a.reshape(1, 4, 2), b.reshape(1, 4, 2)).reshape(()) if near else out
    idx = np.nonzero(near)
    if idx[0].size:
        out[idx] = _sat(np.broadcast_to(a, shape)[idx], np.broadcast_to(b, shape)[idx])
    return out
