"""The checkpoint file format, shared by the services (loading) and training (saving).

Lives here, not in training/, because services must not import training. A checkpoint is one torch.save'd
dict: format tag, kind ("guidance", "planner", "baseline:<name>"), preset name, model config, vocabulary id
and arrays, dataset manifest hash, weights, and (for resume) optimizer/epoch/RNG state.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

CHECKPOINT_FORMAT = "mimir-checkpoint/1"
# The checkpoints `mimir demo` and the services load when none is given: checkpoints/<preset>/<kind>.pt.
SHIPPED_DIR = Path(__file__).resolve().parents[1] / "checkpoints"


def shipped_checkpoint(kind: str, preset: str = "tiny") -> Path:
    """Path of the shipped checkpoint of `kind` ("guidance" or "planner") for `preset`."""
    return SHIPPED_DIR / preset / f"{kind}.pt"


def array_id(array: np.ndarray) -> str:
    """Short sha256 of the float32 bytes: the id that checkpoints and Guidance messages carry."""
    return hashlib.sha256(np.ascontiguousarray(array, dtype=np.float32).tobytes()).hexdigest()[:16]


def read_checkpoint(path: str | Path, kind: str, preset: str | None = None,
                    vocab_id: str | None = None) -> dict[str, Any]:
    """Load and validate a checkpoint dict; one-line FileNotFoundError / ValueError on any mismatch."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one user error
        raise ValueError(f"cannot read checkpoint {path}: {type(exc).__name__}: {exc}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a {CHECKPOINT_FORMAT} checkpoint")
    if ckpt.get("kind") != kind:
        raise ValueError(f"{path} holds a {ckpt.get('kind')!r} model, expected {kind!r}")
    if preset is not None and ckpt.get("preset") != preset:
        raise ValueError(f"{path} was trained for preset {ckpt.get('preset')!r}, not {preset!r}")
    if vocab_id is not None and ckpt.get("vocab_id") != vocab_id:
        raise ValueError(f"{path} uses vocabulary {ckpt.get('vocab_id')!r}, expected {vocab_id!r}")
    return ckpt


def load_weights(net: torch.nn.Module, ckpt: dict[str, Any], path: str | Path) -> None:
    """Load a checkpoint's weights into `net`; a shape/name mismatch is one ValueError line, not a traceback."""
    try:
        net.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        raise ValueError(f"{path}: weights do not match the stored config ({str(exc).splitlines()[0]})") from None


def checkpoint_payload(kind: str, preset: str, config: dict, model: torch.nn.Module, vocab_id: str,
                       vocabulary: np.ndarray | None, anchors: np.ndarray | None,
                       manifest_hash: str | None, **extra: Any) -> dict[str, Any]:
    """The dict that `read_checkpoint` accepts; training adds optimizer and RNG state through `extra`."""
    return {
        "format": CHECKPOINT_FORMAT,
        "kind": kind,
        "preset": preset,
        "config": config,
        "vocab_id": vocab_id,
        "vocabulary": None if vocabulary is None else np.asarray(vocabulary, dtype=np.float32),
        "anchors": None if anchors is None else np.asarray(anchors, dtype=np.float32),
        "manifest_hash": manifest_hash,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        **extra,
    }
