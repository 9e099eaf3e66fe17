"""Binary PCD files as nuPlan / OpenScene store merged point clouds (numpy only; Python 3.9 compatible).

nuPlan's parser wants a text header with VERSION, FIELDS, SIZE, TYPE, COUNT, WIDTH, HEIGHT, VIEWPOINT (integers),
POINTS, DATA and `DATA binary`; it builds one record type from FIELDS / TYPE / SIZE / COUNT and picks the columns
by name, returning a (6, N) float32 array x, y, z, intensity, ring, lidar_info, points in the ego (rear-axle) frame.
We read the same way: fields in any order, extra fields (of any COUNT) skipped; the six must be there with COUNT 1.
We write exactly those six as float32.
"""

from __future__ import annotations

from typing import Dict, List, Tuple

import numpy as np

FIELDS = ("x", "y", "z", "intensity", "ring", "lidar_info")
_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4", ("U", 1): "<u1",
          ("U", 2): "<u2", ("U", 4): "<u4"}
_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


class PcdError(ValueError):
    """A PCD file is not the binary layout nuPlan reads."""


def write_pcd(path: str, points: np.ndarray) -> None:
    """(6, N) float points (x, y, z, intensity, ring, lidar_info) -> binary PCD with float32 fields."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[0] != len(FIELDS):
        raise PcdError(f"points must be ({len(FIELDS)}, N), got {pts.shape}")
    n = pts.shape[1]
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(FIELDS)}\nSIZE {' '.join(['4'] * 6)}\nTYPE {' '.join(['F'] * 6)}\n"
        f"COUNT {' '.join(['1'] * 6)}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(np.ascontiguousarray(pts.T).tobytes())


def _header(data: bytes) -> Tuple[Dict[str, List[str]], int]:
    fields: Dict[str, List[str]] = {}
    pos = 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise PcdError("header ends before DATA")
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        fields[key.upper()] = values
        if key.upper() == "DATA":
            return fields, pos


def read_pcd(data: bytes) -> np.ndarray:
    """Binary PCD bytes -> (6, N) float32 (x, y, z, intensity, ring, lidar_info), as nuPlan's reader returns."""
    head, offset = _header(data)
    missing = [k for k in _HEADER_KEYS if k not in head]
    if missing:
        raise PcdError(f"PCD header lacks {', '.join(missing)}")
    if head["DATA"] != ["binary"]:
        raise PcdError(f"PCD DATA must be binary, got {' '.join(head['DATA'])}")
    names = head["FIELDS"]
    lacking = [f for f in FIELDS if f not in names]
    if lacking:
        raise PcdError(f"PCD FIELDS lack {' '.join(lacking)} (got {' '.join(names)}; need {' '.join(FIELDS)})")
    if not (len(names) == len(head["TYPE"]) == len(head["SIZE"]) == len(head["COUNT"])):
        raise PcdError("PCD FIELDS, TYPE, SIZE and COUNT differ in length")
    try:
        counts = [int(c) for c in head["COUNT"]]
        dtypes = [_TYPES[(t, int(z))] for t, z in zip(head["TYPE"], head["SIZE"])]
        n = int(head["POINTS"][0])
        [int(v) for v in head["VIEWPOINT"]]
    except (KeyError, ValueError, IndexError):
        raise PcdError("PCD TYPE/SIZE/COUNT/POINTS/VIEWPOINT not understood") from None
    if any(counts[names.index(f)] != 1 for f in FIELDS) or min(counts) < 1:
        raise PcdError(f"PCD COUNT must be 1 for {' '.join(FIELDS)} (and >= 1 for every field)")
    if any(names.count(f) > 1 for f in FIELDS):
        raise PcdError(f"PCD FIELDS name one of {' '.join(FIELDS)} twice")
    if len(set(names)) != len(names):  # padding fields are often all called "_": keep them apart
        names = [nm if nm in FIELDS else f"_extra{i}" for i, nm in enumerate(names)]
    record = np.dtype([(name, dt) if c == 1 else (name, dt, (c,)) for name, dt, c in zip(names, dtypes, counts)])
    if len(data) - offset < n * record.itemsize:
        raise PcdError(f"PCD holds {len(data) - offset} data bytes, {n} points need {n * record.itemsize}")
    rec = np.frombuffer(data, dtype=record, count=n, offset=offset)
    return np.stack([rec[name].astype(np.float32) for name in FIELDS])
