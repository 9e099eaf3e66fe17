"""Vectorised point-to-polyline projection (shapely's `line_locate_point` / `distance`, without the per-point cost).

A `Polyline` precomputes its segment arrays, cumulative arc length and segment bounding boxes once. A query
batch of points is split into grid cells; each block is tested only against the segments whose
bounding box lies within `margin` of the block's bounding box, and the margin grows until every point's best
candidate is within it, so the result is exactly the nearest segment of the whole line (first index on ties,
as GEOS), only much cheaper on long lanes (a highway lane has ~10^4 vertices).
"""

from __future__ import annotations

import numpy as np

FULL_SCAN_SEGMENTS = 64  # below this, test every segment
CHUNK_SEGMENTS = 16  # segments per bounding box of the coarse prefilter
BLOCK_POINTS = 256
CELL_M = 24.0  # points are grouped by grid cell, each cell queried on its own
FIRST_MARGIN_M = 8.0


class Polyline:
    """A 2-D polyline with nearest-segment queries: arc length, distance, segment heading."""

    def __init__(self, xy: np.ndarray) -> None:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if xy.shape[0] == 0:
            raise ValueError("a polyline needs at least one point")
        if xy.shape[0] == 1:
            xy = np.concatenate([xy, xy])
        self.xy = xy
        self.a = xy[:-1]
        self.ab = np.diff(xy, axis=0)
        self.len2 = np.einsum("ij,ij->i", self.ab, self.ab)
        self.seg_len = np.sqrt(self.len2)
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.length = float(self.s[-1])
        self.lo = np.minimum(xy[:-1], xy[1:])
        self.hi = np.maximum(xy[:-1], xy[1:])
        n_chunks = -(-self.n_segments // CHUNK_SEGMENTS)
        pad = n_chunks * CHUNK_SEGMENTS - self.n_segments
        lo_p = np.concatenate([self.lo, np.repeat(self.lo[-1:], pad, axis=0)]).reshape(n_chunks, CHUNK_SEGMENTS, 2)
        hi_p = np.concatenate([self.hi, np.repeat(self.hi[-1:], pad, axis=0)]).reshape(n_chunks, CHUNK_SEGMENTS, 2)
        self.chunk_lo, self.chunk_hi = lo_p.min(axis=1), hi_p.max(axis=1)
        self.seg_heading = np.arctan2(self.ab[:, 1], self.ab[:, 0])
        self.derived: dict[object, object] = {}  # things built from this line once (offset paths)
        self._inv_len2 = 1.0 / np.maximum(self.len2, 1e-300)
        self._inv_len2[self.len2 == 0.0] = 0.0

    @property
    def n_segments(self) -> int:
        return int(self.a.shape[0])

    def _scan(self, pts: np.ndarray, idx: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest of the segments `idx` (all when None) for each point: (segment, fraction, squared distance)."""
        a, ab, inv = (self.a, self.ab, self._inv_len2) if idx is None else (self.a[idx], self.ab[idx],
                                                                              self._inv_len2[idx])
        rx = pts[:, 0, None] - a[None, :, 0]
        ry = pts[:, 1, None] - a[None, :, 1]
        t = np.clip((rx * ab[None, :, 0] + ry * ab[None, :, 1]) * inv[None], 0.0, 1.0)
        dx = rx - t * ab[None, :, 0]
        dy = ry - t * ab[None, :, 1]
        d2 = dx * dx + dy * dy
        k = np.argmin(d2, axis=1)
        rows = np.arange(pts.shape[0])
        seg = k if idx is None else idx[k]
        return seg, t[rows, k], d2[rows, k]

    def _block(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        qlo, qhi = pts.min(axis=0), pts.max(axis=0)
        margin = FIRST_MARGIN_M
        while True:
            chunks = np.flatnonzero(((self.chunk_hi >= qlo - margin) & (self.chunk_lo <= qhi + margin)).all(axis=1))
            if chunks.size == self.chunk_lo.shape[0]:
                return self._scan(pts, None)
            sel = (chunks[:, None] * CHUNK_SEGMENTS + np.arange(CHUNK_SEGMENTS)[None]).ravel()
            sel = sel[sel < self.n_segments]
            if sel.size:
                seg, t, d2 = self._scan(pts, sel)
                # a chunk left out is > margin from every point of the block: exact when all are within it
                if float(d2.max()) <= margin * margin:
                    return seg, t, d2
            margin *= 4.0

    def nearest(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(P, 2) points -> nearest segment index (P,), fraction along it (P,), distance (P,)."""
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        n = pts.shape[0]
        if n == 0:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        if self.n_segments <= FULL_SCAN_SEGMENTS:
            seg, t, d2 = self._scan(pts, None)
            return seg, t, np.sqrt(d2)
        if n <= BLOCK_POINTS:
            seg, t, d2 = self._block(pts)
            return seg, t, np.sqrt(d2)
        cell = np.floor(pts / CELL_M).astype(np.int64)
        order = np.lexsort((cell[:, 1], cell[:, 0]))
        cs = cell[order]
        cuts = np.flatnonzero((cs[1:] != cs[:-1]).any(axis=1)) + 1
        seg = np.empty(n, np.int64)
        t = np.empty(n)
        d2 = np.empty(n)
        for part in np.split(order, cuts):
            for lo in range(0, part.size, BLOCK_POINTS):
                sub = part[lo : lo + BLOCK_POINTS]
                seg[sub], t[sub], d2[sub] = self._block(pts[sub])
        return seg, t, np.sqrt(d2)

    def project(self, pts: np.ndarray) -> np.ndarray:
        """Arc length of each point's projection (shapely `line_locate_point`)."""
        seg, t, _ = self.nearest(pts)
        return self.s[seg] + t * self.seg_len[seg]

    def distance(self, pts: np.ndarray) -> np.ndarray:
        """Euclidean distance of each point to the polyline (shapely `distance`)."""
        return self.nearest(pts)[2]

    def tangent(self, pts: np.ndarray) -> np.ndarray:
        """Heading of each point's nearest segment."""
        return self.seg_heading[self.nearest(pts)[0]]
