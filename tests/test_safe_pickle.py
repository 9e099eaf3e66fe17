"""Data pickles cannot run code (issue 26): OpenScene logs go through datasources.safe_pickle."""

from __future__ import annotations

import io
import os
import pickle
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest

from datasources import openscene
from datasources.safe_pickle import RefusedGlobal, restricted_load


class _RunsCode:
    """Unpickling this calls os.system: what a hostile log file would do."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_numpy_and_builtins_round_trip(protocol: int) -> None:
    data = [{"a": np.zeros((2, 3), np.float32), "b": np.array(["x", "yz"], dtype=object), "c": np.float64(1.5),
             "d": np.int64(-3), "e": np.array([True]), "f": {1, 2}, "g": b"\x00\xff", "h": np.arange(6)[::2],
             "i": None, "j": ["s", 1, 2.0, (3, 4)]}]
    back = restricted_load(io.BytesIO(pickle.dumps(data, protocol=protocol)))
    assert back[0].keys() == data[0].keys()
    for k, v in data[0].items():
        assert type(back[0][k]) is type(v)
        if isinstance(v, np.ndarray):
            assert v.dtype == back[0][k].dtype and np.array_equal(v, back[0][k])
        else:
            assert back[0][k] == v


def test_a_log_that_would_run_code_is_refused_and_nothing_runs(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    log = tmp_path / "evil.pkl"
    log.write_bytes(pickle.dumps([{"token": "t", "x": _RunsCode(marker)}]))
    with pytest.raises(openscene.LayoutError) as err:
        openscene.load_log(log)
    line = str(err.value)
    assert "\n" not in line and str(log) in line and f"{os.system.__module__}.system" in line
    assert "--trust-pickle" in line
    assert not marker.exists()
    with pytest.raises(RefusedGlobal, match="builtins.exec"):  # any callable outside the list, not just os's
        restricted_load(io.BytesIO(b"cbuiltins\nexec\n(Vopen('" + str(marker).encode() + b"','w')\ntR."))
    assert not marker.exists()


def test_trust_pickle_loads_what_the_allow_list_refuses(tmp_path: Path) -> None:
    log = tmp_path / "ordered.pkl"
    log.write_bytes(pickle.dumps([OrderedDict(token="t")]))
    with pytest.raises(openscene.LayoutError, match="refused to unpickle global collections.OrderedDict"):
        openscene.load_log(log)
    # trusted, the full unpickler reads it; the frame then fails the key check, which is a later, separate line
    with pytest.raises(openscene.LayoutError, match="lacks key"):
        openscene.load_log(log, trust_pickle=True)


def test_cli_has_trust_pickle() -> None:
    import argparse

    parser = argparse.ArgumentParser()
    openscene.add_arguments(parser)
    args = parser.parse_args(["--root", "r", "--split", "mini", "--out", "o", "--trust-pickle"])
    assert args.trust_pickle is True
    assert parser.parse_args(["--root", "r", "--split", "mini", "--out", "o"]).trust_pickle is False
