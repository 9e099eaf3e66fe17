"""Unpickling data files without running their code: only the globals a data format needs are looked up.

`pickle.load` calls whatever a file names (`os.system`, `builtins.exec`, any class's constructor), so a log file
from elsewhere could run code on the machine that reads it. `restricted_load` resolves only the names in an
allow-list and refuses every other one with `RefusedGlobal` (which names it) before anything is called.
OpenScene's log pickles hold dicts, lists, strings and numbers (no globals at all) and numpy arrays and
scalars, which numpy 1.x and 2.x pickle through the names in NUMPY_GLOBALS; protocol-2 pickles also name
`_codecs.encode` for bytes and `__builtin__.set`.
"""

from __future__ import annotations

import pickle
from typing import IO, Any

_NUMPY_CORE = ("numpy.core", "numpy._core")  # numpy 1.x pickles name numpy.core, numpy 2 numpy._core
NUMPY_GLOBALS = frozenset(
    [("numpy", "ndarray"), ("numpy", "dtype")]
    + [(f"{core}.multiarray", name) for core in _NUMPY_CORE for name in ("_reconstruct", "scalar")]
    + [(f"{core}.numeric", "_frombuffer") for core in _NUMPY_CORE]
)
BUILTIN_GLOBALS = frozenset(("builtins", name) for name in ("set", "frozenset", "bytearray", "complex"))
DATA_GLOBALS = NUMPY_GLOBALS | BUILTIN_GLOBALS | {("_codecs", "encode")}


class RefusedGlobal(pickle.UnpicklingError):
    """A pickle named a global outside the allow-list; `name` is "module.attribute"."""

    def __init__(self, name: str) -> None:
        super().__init__(f"refused global {name}")
        self.name = name


class _Restricted(pickle.Unpickler):
    def __init__(self, fh: IO[bytes], allowed: frozenset[tuple[str, str]]) -> None:
        super().__init__(fh)
        self._allowed = allowed

    def find_class(self, module: str, name: str) -> Any:
        canonical = "builtins" if module == "__builtin__" else module  # protocol < 3 names Python 2's module
        if (canonical, name) not in self._allowed:
            raise RefusedGlobal(f"{module}.{name}")
        return super().find_class(module, name)


def restricted_load(fh: IO[bytes], allowed: frozenset[tuple[str, str]] = DATA_GLOBALS) -> Any:
    """pickle.load that resolves only the (module, name) pairs in `allowed`; RefusedGlobal on any other."""
    return _Restricted(fh, allowed).load()
