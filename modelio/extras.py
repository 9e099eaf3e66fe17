"""The optional parts of the install (`pip install 'mimir-runtime[EXTRA]'`): a command that needs one that is
missing stops with one line naming the extra, not an ImportError from deep inside.

Extras (pyproject.toml): `onnx` (onnxruntime, onnx, onnxscript: `--runtime onnx`, `mimir onnx export`), `navsim`
(pyyaml, pyproj: the OpenScene/NAVSIM reader), `train` (scikit-learn: the goal vocabulary's k-means), `ray` (ray:
`--worker ray`; checked by runtime/workers.py itself, which sits below this package).
"""

from __future__ import annotations

import importlib
from types import ModuleType

DISTRIBUTION = "mimir-runtime"


class MissingExtra(ValueError):
    """A feature's optional package is not installed (a ValueError, so the CLI prints it as one line)."""


def require(module: str, extra: str, feature: str) -> ModuleType:
    """`module` imported, or MissingExtra naming the extra that brings it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtra(
            f"{feature} needs the [{extra}] extra ({module} is not installed): pip install '{DISTRIBUTION}[{extra}]'"
        ) from None
