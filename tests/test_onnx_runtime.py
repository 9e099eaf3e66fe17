"""`--runtime onnx` (issue 14): bad input is a one-line error, graphs from other weights are refused, and (slow)
the exported networks give eager's plans and guidance on the same frames."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fast_planner.onnx_model import OnnxPlanner, planner_fingerprint
from mimir.bench import multirate as mr
from modelio.onnx_runtime import OnnxGraph, default_onnx_dir, graph_paths
from modelio.runtime_options import ONNX_DIR_ENV, check_runtime
from slow_guidance.onnx_model import OnnxGuidance

REPO = Path(__file__).resolve().parents[1]


def _tiny_graph(path: Path, fp: str) -> None:
    """A one-node ONNX graph (y = x) carrying fingerprint `fp`, written without torch's exporter."""
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [2])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [2])
    model = helper.make_model(
        helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y]),
        opset_imports=[helper.make_opsetid("", 18)],
    )
    model.ir_version = 9
    entry = model.metadata_props.add()
    entry.key, entry.value = "mimir_fingerprint", fp
    onnx.save_model(model, str(path))


def test_unknown_runtime_is_rejected() -> None:
    assert check_runtime("onnx") == "onnx"
    with pytest.raises(ValueError, match="unknown runtime 'torchscript'; choose one of eager, onnx"):
        check_runtime("torchscript")


@pytest.mark.parametrize("service", ["fast_planner", "slow_guidance"])
def test_service_with_a_bad_runtime_exits_with_one_line(service: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "mimir", "service", service, "--runtime", "bogus"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert lines == ["mimir service: error: unknown runtime 'bogus'; choose one of eager, onnx"]


def test_graph_loads_runs_and_refuses_other_weights(tmp_path: Path) -> None:
    path = tmp_path / "g.onnx"
    _tiny_graph(path, "aaaa")
    graph = OnnxGraph(path, "aaaa")
    out = graph.run({"x": np.array([1.0, 2.0], np.float32), "unused": np.zeros(1)})
    np.testing.assert_array_equal(out["y"], [1.0, 2.0])
    with pytest.raises(ValueError, match="exported from other weights"):
        OnnxGraph(path, "bbbb")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        OnnxGraph(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a graph")
    with pytest.raises(ValueError, match="cannot load ONNX graph"):
        OnnxGraph(tmp_path / "junk.onnx")


def test_explicit_onnx_dir_without_the_export_names_the_command(tmp_path: Path) -> None:
    net = mr.planner_net("tiny")
    with pytest.raises(FileNotFoundError, match=r"is missing: no ONNX export of this planner .*mimir onnx export"):
        OnnxPlanner(net, onnx_dir=tmp_path)
    with pytest.raises(ValueError, match="needs a GuidanceNet"):
        OnnxGuidance(net, onnx_dir=tmp_path)


def test_fingerprint_follows_the_weights() -> None:
    net = mr.planner_net("tiny")
    before = planner_fingerprint(net)
    assert planner_fingerprint(net) == before
    with torch.no_grad():
        next(net.parameters()).add_(1e-3)
    assert planner_fingerprint(net) != before
    paths = graph_paths(Path("/x"), "planner", before, ("perception", "decoder"))
    assert paths["decoder"] == Path(f"/x/planner-{before}.decoder.onnx")


def test_fingerprint_ignores_the_mode_selection_weight_only() -> None:
    net = mr.planner_net("tiny")
    before = planner_fingerprint(net)
    net.cfg.goal_select_weight = 1.0  # applied after the graphs: the same export serves it
    assert planner_fingerprint(net) == before
    net.cfg.infer_steps += 1  # traced into the decoder graph: a new export
    assert planner_fingerprint(net) != before


def test_default_dir_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv(ONNX_DIR_ENV, str(tmp_path))
    assert default_onnx_dir() == tmp_path


@pytest.mark.slow
def test_onnx_networks_match_eager(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, one_thread: None) -> None:
    """Export into the (temporary) cache on first use, reuse it after; outputs equal eager within float rounding."""
    monkeypatch.setenv(ONNX_DIR_ENV, str(tmp_path))
    guidance, planner = mr.guidance_net("tiny"), mr.planner_net("tiny")
    og, op = OnnxGuidance(guidance), OnnxPlanner(planner)
    mtimes = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.onnx")}
    assert len(mtimes) == 5  # guidance: perception, scorer, uncertainty; planner: perception, decoder
    OnnxPlanner(planner)  # second start: loaded from the cache, not exported again
    assert {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.onnx")} == mtimes
    frames = [mr.FrameSource("tiny", seed=3).frame(i).to_sample() for i in range(3)]
    for frame in frames:
        want, got = guidance.infer(frame), og.infer(frame)
        assert set(got) == set(want) and set(got["timings"]) == set(want["timings"])
        np.testing.assert_array_equal(got["raw_goal"], want["raw_goal"])
        for key in ("mu", "b", "mu_next", "b_next", "dac_scores", "goal_scores"):
            np.testing.assert_allclose(got[key], want[key], atol=1e-4, rtol=1e-4, err_msg=key)
        for mu, b in ((want["mu"], want["b"]), (None, None)):  # guided and goal-free
            pw, pg = planner.infer(frame, mu, b), op.infer(frame, mu, b)
            assert pg["best_index"] == pw["best_index"]
            np.testing.assert_allclose(pg["candidates"], pw["candidates"], atol=1e-3)
            np.testing.assert_allclose(pg["candidate_scores"], pw["candidate_scores"], atol=1e-5)
    fp = planner_fingerprint(planner)
    planner.cfg.goal_strength, planner.cfg.goal_free_modes = 0.5, True  # fed around the graphs: the same export
    planner.cfg.noise_draws, planner.cfg.brake_decels = 2, (3.0,)
    assert planner_fingerprint(planner) == fp
    for frame in frames:
        mu, b = guidance.infer(frame)["mu"], guidance.infer(frame)["b"]
        pw, pg = planner.infer(frame, mu, b), op.infer(frame, mu, b)
        assert pg["best_index"] == pw["best_index"] and len(pg["candidates"]) == 8 * planner.cfg.n_anchors
        np.testing.assert_allclose(pg["candidates"], pw["candidates"], atol=1e-3)
    with pytest.raises(ValueError, match="mu must be finite"):
        op.infer(frames[0], np.array([np.nan, 0.0]), np.ones(2))
