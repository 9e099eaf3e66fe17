"""NAVSIM users (issue 17): OpenScene reader round trip, training and proxy eval on converted data, the NAVSIM agent
module against a live `navsim` profile stack, and the agent's Python 3.9 syntax and imports.

One fixture tree (datasources.openscene_fixture: three expert logs of 31 frames at 2 Hz, written from the embedded
world) is built per module; the world's logged truth is what the converted samples are checked against.
"""

from __future__ import annotations

import ast
import json
import os
import pickle
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from datasources import navsim_agent, openscene, openscene_fixture
from mimir import cli
from schemas.geometry import absolute_to_relative
from tests.procs import REPO, alive, free_base_port
from world.dataset import SampleReader

AGENT_FILE = REPO / "datasources" / "navsim_agent.py"
PY39_FILES = [AGENT_FILE, REPO / "datasources" / "pcd.py", REPO / "tests" / "navsim_standins.py",
              REPO / "tests" / "navsim_harness.py"]
NAVSIM_PYTHON_ENV = "MIMIR_NAVSIM_PYTHON"  # an interpreter with NAVSIM's pins (make navsim-env builds .venv39)


def navsim_python() -> str | None:
    """NAVSIM's interpreter (Python 3.9, numpy 1.23 + zenoh + msgpack + Pillow) if one is installed."""
    for cand in (os.environ.get(NAVSIM_PYTHON_ENV), str(REPO / ".venv39" / "bin" / "python")):
        if cand and Path(cand).is_file():
            return cand
    return None


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("openscene")
    written = openscene_fixture.write_fixture(root, n_logs=3, duration_s=15.0)
    names = sorted(written)
    all_tokens = {n: w["tokens"][3:-10] for n, w in written.items()}
    # the filter keeps every scene of the first two logs and every other scene of the third
    kept = all_tokens[names[0]] + all_tokens[names[1]] + all_tokens[names[2]][::2]
    openscene_fixture.write_filter(root / "navtest_like.yaml", kept, names)
    # one scene loses its current frame's front camera: dropped and counted
    lost_token = all_tokens[names[1]][4]
    log1 = written[names[1]]
    frame = log1["tokens"].index(lost_token)
    with open(root / "navsim_logs" / "mini" / f"{names[1]}.pkl", "rb") as f:
        frames = pickle.load(f)
    (root / "sensor_blobs" / "mini" / frames[frame]["cams"]["CAM_F0"]["data_path"]).unlink()
    out = tmp_path_factory.mktemp("converted") / "navsim-mini"
    with pytest.MonkeyPatch.context() as mp:  # the map-free path: whatever the caller's environment says
        mp.delenv("NUPLAN_MAPS_ROOT", raising=False)
        code = cli.main(["data", "navsim", "--root", str(root), "--split", "mini", "--filter",
                         str(root / "navtest_like.yaml"), "--out", str(out), "--no-progress"])
    assert code == 0
    return {"root": root, "written": written, "names": names, "kept": kept, "lost": lost_token, "out": out}


# ------------------------------------------------------------------------------------------------- reader
def test_reader_round_trip_matches_the_world_truth(tree: dict) -> None:
    reader = SampleReader(tree["out"])
    assert len(reader) == len(tree["kept"]) - 1
    assert reader.manifest["dropped"] == {"missing_camera": 1}
    assert reader.manifest["map_target"] is False
    seen = []
    for e, ep in enumerate(reader.episodes):
        w = tree["written"][ep["log_name"]]
        truth = openscene_fixture.rear_axle_truth(w["log"].ego[w["steps"]])
        for j, token in enumerate(ep["tokens"]):
            s = reader[ep["first_sample"] + j]
            f = w["tokens"].index(token)
            seen.append(token)
            assert s["episode"] == e and s["step"] == f
            want = absolute_to_relative(truth[f, :3], truth[f + 1 : f + 9, :3])
            np.testing.assert_allclose(s["trajectory"], want, atol=1e-4)
            np.testing.assert_allclose(s["ego_history"], absolute_to_relative(truth[f, :3], truth[f - 3 : f + 1, :3]),
                                       atol=1e-4)
            np.testing.assert_allclose(s["ego_status"][4:], truth[f, 3:7], rtol=1e-6, atol=1e-5)
            command = int(w["log"].commands[w["steps"][f]])
            assert s["ego_status"][:4].tolist() == [float(i == command) for i in range(4)]
            assert s["agents_mask"].sum() > 0 and s["lidar_bev"].sum() > 0 and s["camera"].std() > 5
            assert not s["bev_semantic"].any()
    assert sorted(seen) == sorted(t for t in tree["kept"] if t != tree["lost"])


def test_agents_are_the_logged_vehicles_in_the_ego_frame(tree: dict) -> None:

    reader = SampleReader(tree["out"])
    ep = reader.episodes[0]
    w = tree["written"][ep["log_name"]]
    s = reader[ep["first_sample"]]
    f = w["tokens"].index(ep["tokens"][0])
    rear = openscene_fixture.rear_axle_truth(w["log"].ego[w["steps"]])[f, :3]
    agents = w["log"].agents[w["steps"][f]]
    agents = agents[np.all(np.isfinite(agents), axis=1)]
    rel = absolute_to_relative(rear, agents[:, :3])
    got = s["agents"][s["agents_mask"]]
    for box in got:  # every converted box is a logged vehicle, nearest first
        d = np.hypot(*(rel[:, :2] - box[:2]).T)
        assert d.min() < 1e-3
    assert np.all(np.diff(np.hypot(got[:, 0], got[:, 1])) >= -1e-6)
    assert s["agents_future_mask"][s["agents_mask"]].any()


def test_reader_errors_are_one_line(tree: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    def run(root: Path, *extra: str) -> str:
        code = cli.main(["data", "navsim", "--root", str(root), "--split", "mini", "--out", str(tmp_path / "o"),
                         "--no-progress", "--overwrite", *extra])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1, err
        return err

    assert "not found" in run(tmp_path / "nowhere")
    (tmp_path / "bad" / "navsim_logs" / "mini").mkdir(parents=True)
    assert "sensor_blobs" in run(tmp_path / "bad")
    (tmp_path / "bad" / "sensor_blobs" / "mini").mkdir(parents=True)
    (tmp_path / "bad" / "navsim_logs" / "mini" / "x.pkl").write_bytes(pickle.dumps({"not": "a list"}))
    assert "list of frame dicts" in run(tmp_path / "bad")
    bad = tmp_path / "lacks"
    shutil.copytree(tree["root"], bad)
    name = tree["names"][0]
    path = bad / "navsim_logs" / "mini" / f"{name}.pkl"
    frames = pickle.loads(path.read_bytes())
    del frames[5]["ego_dynamic_state"]
    path.write_bytes(pickle.dumps(frames))
    msg = run(bad)
    assert "frame 5" in msg and "ego_dynamic_state" in msg
    assert "scene filter" in run(tree["root"], "--filter", str(tmp_path / "nope.yaml"))
    assert "not found" in run(tree["root"], "--strict", "--filter", str(tree["root"] / "navtest_like.yaml"))


def _light_copy(tree: dict, dst: Path) -> Path:
    """The fixture's logs copied (to be corrupted) and its sensor folders linked, plus an empty `corrupt/` folder."""
    shutil.copytree(tree["root"] / "navsim_logs", dst / "navsim_logs")
    blobs = dst / "sensor_blobs" / "mini"
    (blobs / "corrupt").mkdir(parents=True)
    for d in (tree["root"] / "sensor_blobs" / "mini").iterdir():
        (blobs / d.name).symlink_to(d)
    return dst


def _corrupt_jpeg(frame: dict, blobs: Path) -> None:
    data = (blobs / frame["cams"]["CAM_F0"]["data_path"]).read_bytes()
    (blobs / "corrupt" / "f0.jpg").write_bytes(data[: len(data) // 2])  # a download cut short
    frame["cams"]["CAM_F0"]["data_path"] = "corrupt/f0.jpg"


def _corrupt_pcd(frame: dict, blobs: Path) -> None:
    data = (blobs / frame["lidar_path"]).read_bytes()
    (blobs / "corrupt" / "pc.pcd").write_bytes(data[: len(data) - 100])
    frame["lidar_path"] = "corrupt/pc.pcd"


BAD_INPUTS = [  # (what, frame offset from the last scene's current frame, corrupt(frame, blobs), reason, words)
    ("nan_quaternion", 10, lambda f, b: f.update(ego2global_rotation=np.array([np.nan, 0.0, 0.0, 1.0])),
     "bad_frame", ("ego2global_rotation", "quaternion")),
    ("zero_quaternion", 10, lambda f, b: f.update(ego2global_rotation=np.zeros(4)), "bad_frame",
     ("ego2global_rotation", "non-zero norm")),
    ("roadblocks_none", 10, lambda f, b: f.update(roadblock_ids=None), "bad_frame", ("roadblock_ids", "list")),
    ("boxes_n9", 10, lambda f, b: f["anns"].update(gt_boxes=np.zeros((len(f["anns"]["gt_names"]), 9))),
     "bad_frame", ("gt_boxes", "(N, 7)")),
    ("nan_dynamics", 10, lambda f, b: f.update(ego_dynamic_state=[np.nan, 0.0, 0.0, 0.0]), "bad_frame",
     ("ego_dynamic_state", "finite")),
    ("truncated_jpeg", 0, _corrupt_jpeg, "corrupt_camera", ("CAM_F0", "complete JPEG")),
    ("truncated_pcd", 0, _corrupt_pcd, "corrupt_lidar", ("lidar_path", "binary PCD")),
]


@pytest.mark.parametrize("what,offset,corrupt,reason,words", BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_input_is_skipped_with_a_one_line_reason_or_is_the_strict_error(
        tree: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str], what: str, offset: int, corrupt: object,
        reason: str, words: tuple[str, ...]) -> None:
    """Six scenes of one log; one frame of the last scene is corrupted: non-strict converts five and says which
    scene was skipped and why (file, frame token, key, what was expected), strict fails with that line and leaves
    the previous dataset in --out untouched."""
    root = _light_copy(tree, tmp_path / "tree")
    name = tree["names"][0]
    tokens = tree["written"][name]["tokens"][3:9]
    openscene_fixture.write_filter(root / "six.yaml", tokens, [name])
    path = root / "navsim_logs" / "mini" / f"{name}.pkl"
    frames = pickle.loads(path.read_bytes())
    bad = frames[8 + offset]  # scene 6's current frame is 8; +10 is its last future frame (no other scene has it)
    corrupt(bad, root / "sensor_blobs" / "mini")
    path.write_bytes(pickle.dumps(frames))
    out = tmp_path / "out"
    args = ["data", "navsim", "--root", str(root), "--split", "mini", "--filter", str(root / "six.yaml"), "--out",
            str(out), "--no-progress", "--overwrite"]
    assert cli.main(args) == 0
    printed = capsys.readouterr().out
    man = json.loads((out / "manifest.json").read_text())
    assert man["n_samples"] == 5 and man["dropped"] == {reason: 1}
    lines = (out / "skipped.txt").read_text().splitlines()
    assert len(lines) == 1 and lines[0] in printed, printed  # the summary says what was skipped and why
    for word in (str(path) if reason == "bad_frame" else name, bad["token"], tokens[-1], *words):
        assert word in lines[0], (word, lines[0])
    before = (out / "manifest.json").read_bytes()
    assert cli.main([*args, "--strict"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and bad["token"] in err and all(w in err for w in words), err
    assert (out / "manifest.json").read_bytes() == before and SampleReader(out).manifest["n_samples"] == 5
    assert [p.name for p in tmp_path.iterdir() if "partial" in p.name] == []


def test_pcd_is_read_by_field_name() -> None:
    from datasources.pcd import FIELDS, PcdError, read_pcd, write_pcd

    rng = np.random.default_rng(5)
    pts = rng.normal(size=(6, 50)).astype(np.float32)
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"pcd-{os.getpid()}.pcd"
    write_pcd(str(tmp), pts)
    try:
        np.testing.assert_array_equal(read_pcd(tmp.read_bytes()), pts)
    finally:
        tmp.unlink()
    # another order, a float64 field, an extra field, padding fields named "_" (one with COUNT 3)
    order = ["ring", "_", "x", "lidar_info", "timestamp", "z", "y", "_", "intensity"]
    types = {"ring": ("U", 2, 1), "_": ("U", 1, 3), "x": ("F", 8, 1), "lidar_info": ("U", 1, 1),
             "timestamp": ("F", 8, 1), "z": ("F", 4, 1), "y": ("F", 4, 1), "intensity": ("F", 4, 1)}
    spec = [types[f] for f in order]
    rec = np.zeros(50, dtype=[(f"f{i}", f"<{'f' if t == 'F' else 'u'}{z}", (c,)) if c > 1 else
                              (f"f{i}", f"<{'f' if t == 'F' else 'u'}{z}") for i, (t, z, c) in enumerate(spec)])
    want = np.stack([pts[0], pts[1], pts[2], np.abs(pts[3]) * 100, np.round(np.abs(pts[4]) * 10),
                     np.round(np.abs(pts[5]) * 2)]).astype(np.float32)  # x float64 on disk, ring and lidar_info ints
    for i, f in enumerate(order):
        if f in FIELDS:
            rec[f"f{i}"] = want[FIELDS.index(f)]
    rec["f4"] = 1.7e9
    header = ("VERSION 0.7\nFIELDS " + " ".join(order) + "\nSIZE " + " ".join(str(z) for _, z, _ in spec)
              + "\nTYPE " + " ".join(t for t, _, _ in spec) + "\nCOUNT " + " ".join(str(c) for _, _, c in spec)
              + "\nWIDTH 50\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 50\nDATA binary\n")
    got = read_pcd(header.encode() + rec.tobytes())
    np.testing.assert_allclose(got, want, rtol=1e-6)
    with pytest.raises(PcdError, match="lack intensity"):
        read_pcd(header.replace("intensity", "reflectance").encode() + rec.tobytes())


def test_fixture_pickles_load_under_numpy_1(tree: dict, tmp_path: Path) -> None:
    path = next((tree["root"] / "navsim_logs" / "mini").glob("*.pkl"))
    assert b"numpy._core" not in path.read_bytes()
    py = navsim_python()
    if py is None:
        pytest.skip("no NAVSIM-pinned interpreter (make navsim-env)")
    copy = tmp_path / "np1"
    shutil.copytree(tree["root"], copy)
    again = copy / "navsim_logs" / "mini" / path.name
    # load under numpy 1.23 and write back with numpy 1.23's own pickler: a log as OpenScene ships it
    code = ("import pickle,sys,numpy; f=pickle.load(open(sys.argv[1],'rb')); "
            "assert f[0]['anns']['gt_boxes'].dtype==numpy.float64 and len(f[0]['cams'])==8; "
            "pickle.dump(f, open(sys.argv[2],'wb'), protocol=pickle.HIGHEST_PROTOCOL); print(numpy.__version__)")
    out = subprocess.run([py, "-c", code, str(path), str(again)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("1.23"), out.stderr
    assert b"numpy.core" in again.read_bytes()
    frames = openscene.load_log(again)  # numpy 2 reads numpy 1 pickles
    np.testing.assert_array_equal(frames[3]["ego2global_rotation"], openscene.load_log(path)[3]["ego2global_rotation"])


def test_stitch_and_lidar_follow_transfuser_and_our_grid() -> None:
    from schemas.presets import get_preset
    from world.sensors import bev_index_of

    imgs = [np.full((1080, 1920, 3), v, np.uint8) for v in (30, 120, 210)]
    strip = navsim_agent.stitch_cameras(*imgs, (256, 1024))
    assert strip.shape == (256, 1024, 3)
    assert strip[:, :270].max() == 30 and strip[:, 275:749].min() == 120 and strip[:, 754:].min() == 210
    spec = get_preset("tiny").sensors
    for name in ("tiny", "paper"):
        p = get_preset(name).sensors
        geo = navsim_agent.PRESETS[name]
        assert (tuple(geo["camera_hw"]), tuple(geo["bev_hw"])) == (p.camera_hw, p.bev_hw)
        assert (tuple(geo["bev_x_range"]), tuple(geo["bev_y_range"])) == (p.bev_x_range, p.bev_y_range)
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(-30, 130, 5000), rng.uniform(-80, 80, 5000), rng.uniform(-1, 3, 5000)])
    hist = navsim_agent.lidar_bev(pts, navsim_agent.PRESETS["tiny"])
    keep = (pts[2] > 0.2) & (pts[2] < 100)
    rc, inside = bev_index_of(pts[:2, keep].T, spec)
    want = np.zeros(spec.bev_hw, np.int64)
    np.add.at(want, (rc[inside, 0], rc[inside, 1]), 1)
    np.testing.assert_array_equal(hist[0], np.minimum(want, 255))


def test_agent_payload_is_a_valid_sensor_frame() -> None:
    from schemas.codec import decode
    from schemas.messages import SensorFrame

    imgs = [np.full((1080, 1920, 3), 90, np.uint8)] * 3
    feats = navsim_agent.frame_features(*imgs, np.zeros((6, 3), np.float32), [5.0, 0.1], [0.5, -0.2], [0, 0, 1, 0],
                                        "tiny")
    msg = decode(navsim_agent.sensor_frame_payload(feats, [1.0, 2.0, 0.3], 7, 3, 3_500_000_000), SensorFrame)
    assert (msg.frame_id, msg.episode, msg.command) == (7, 3, 2)
    st = msg.to_sample()["ego_status"]
    np.testing.assert_allclose(st, [0, 0, 1, 0, 5.0, 0.1, 0.5, -0.2], rtol=1e-6)


def _agent(**kw: object) -> object:
    """A MimirAgent on the stand-in classes (no stack: only its message building is used)."""
    from tests import navsim_standins as ns

    navsim_agent.use_navsim_api(ns.SensorConfig, ns.Trajectory, ns.TrajectorySampling)
    return navsim_agent.MimirAgent(trajectory_sampling=ns.TrajectorySampling(time_horizon=4, interval_length=0.5),
                                   **kw)


def _decoded(messages: list) -> list:
    from schemas.codec import decode
    from schemas.messages import SensorFrame

    return [decode(payload, SensorFrame) for payload, _, _ in messages]


def test_agent_serves_each_scene_from_its_own_input_in_any_order(tree: dict) -> None:
    """Scenes keyed by (log, 0.5 s step) from the log pickles: an odd step is served as the scene's previous history
    frame then its current one (the goal cache extends the first's guidance), an even step as the current frame;
    the frames sent for a token are the same whichever tokens came before it."""
    from tests import navsim_standins as ns

    name = tree["names"][0]
    written = tree["written"][name]
    tokens = written["tokens"][3:9]
    agent = _agent(navsim_log_path=str(tree["root"] / "navsim_logs" / "mini"))
    loader = ns.SceneLoader(str(tree["root"]), "mini", agent.get_sensor_config(), tokens=tokens)
    t0 = openscene_fixture.T0_US

    def serve(order: list[str]) -> dict[str, list]:
        out = {}
        for token in order:
            agent_input = loader.get_agent_input_from_token(token)
            key = agent.scene_key(agent_input)
            assert key == (name, navsim_agent.step_of(t0 + written["tokens"].index(token) * 500_000))
            msgs = _decoded(agent.scene_messages(agent_input, key))
            assert [m.frame_id for m in msgs] == list(range(len(msgs))) and len({m.episode for m in msgs}) == 1
            assert len(msgs) == (2 if key[1] % 2 else 1)
            if len(msgs) == 2:  # the previous history frame, in the current frame's coordinates
                np.testing.assert_allclose(msgs[0].ego_pose, agent_input.ego_statuses[2].ego_pose, atol=1e-12)
            np.testing.assert_allclose(msgs[-1].ego_pose, 0.0, atol=1e-9)
            out[token] = [(m.ego_pose, m.camera, m.lidar_bev, m.ego_velocity, m.command) for m in msgs]
        return out

    in_order = serve(tokens)
    shuffled = serve([tokens[i] for i in (4, 1, 5, 0, 3, 2)])
    for token in tokens:
        for a, b in zip(in_order[token], shuffled[token], strict=True):
            for x, y in zip(a, b, strict=True):
                np.testing.assert_array_equal(x, y)
    assert agent.fallbacks == {}
    # the Scene (requires_scene) gives the key too; without either source every scene is served alone, counted
    from types import SimpleNamespace

    scene = SimpleNamespace(scene_metadata=SimpleNamespace(log_name="L", num_history_frames=4),
                            frames=[SimpleNamespace(timestamp=t0 + k * 500_000) for k in range(14)])
    assert agent.scene_key(None, scene) == ("L", navsim_agent.step_of(t0 + 3 * 500_000))
    plain = _agent()
    agent_input = loader.get_agent_input_from_token(tokens[1])
    assert plain.scene_key(agent_input) is None and len(plain.scene_messages(agent_input, None)) == 1
    assert plain.fallbacks == {"no_timestamp": 1}


def test_agent_plans_without_lidar_and_rejects_other_samplings(tree: dict, tmp_path: Path) -> None:
    """Stage-2 / private-test scenes have lidar_path None: asking for LiDAR fails in NAVSIM's loader (the stand-in
    does the same), `lidar: false` leaves it out of the sensor config and the agent sends an empty cloud."""
    from tests import navsim_standins as ns

    root = _light_copy(tree, tmp_path / "nolidar")
    name = tree["names"][0]
    path = root / "navsim_logs" / "mini" / f"{name}.pkl"
    frames = pickle.loads(path.read_bytes())
    for f in frames:
        f["lidar_path"] = None
    path.write_bytes(pickle.dumps(frames))
    token = tree["written"][name]["tokens"][4]
    with_lidar = _agent()
    with pytest.raises(ns.LidarPathMissing):
        ns.SceneLoader(str(root), "mini", with_lidar.get_sensor_config(), tokens=[token]
                       ).get_agent_input_from_token(token)
    agent = _agent(lidar=False, navsim_log_path=str(root / "navsim_logs" / "mini"))
    assert agent.get_sensor_config().lidar_pc is False
    agent_input = ns.SceneLoader(str(root), "mini", agent.get_sensor_config(), tokens=[token]
                                 ).get_agent_input_from_token(token)
    msgs = _decoded(agent.scene_messages(agent_input, agent.scene_key(agent_input)))
    assert msgs and all(not m.lidar_bev.any() and m.camera.std() > 5 for m in msgs)
    for bad in (ns.TrajectorySampling(num_poses=10, interval_length=0.5),
                ns.TrajectorySampling(time_horizon=4, interval_length=0.25),
                ns.TrajectorySampling(num_poses=8, interval_length=0.1)):
        with pytest.raises(ValueError, match="plans 8 poses 0.5 s apart"):
            navsim_agent.MimirAgent(trajectory_sampling=bad)


def _tilted(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """A w, x, y, z quaternion with roll and pitch (pyquaternion's own composition), as real ego poses have."""
    from pyquaternion import Quaternion

    q = (Quaternion(axis=[0, 0, 1], angle=yaw) * Quaternion(axis=[0, 1, 0], angle=pitch)
         * Quaternion(axis=[1, 0, 0], angle=roll))
    return np.array(q.q)


def test_yaw_is_pyquaternions_on_non_level_unnormalised_quaternions() -> None:
    from pyquaternion import Quaternion

    rng = np.random.default_rng(7)
    worst_naive = 0.0
    for _ in range(500):
        q = _tilted(rng.uniform(-np.pi, np.pi), rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2))
        q *= rng.uniform(0.5, 2.0)  # not unit: NAVSIM's pyquaternion normalises first
        want = Quaternion(*q).yaw_pitch_roll[0]
        assert abs(openscene.quaternion_yaw(q) - want) < 1e-9
        w, x, y, z = q
        naive = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        worst_naive = max(worst_naive, abs(np.arctan2(np.sin(naive - want), np.cos(naive - want))))
    assert worst_naive > 1e-3  # the formula this replaced is measurably off on such poses
    for bad in ([np.nan, 0, 0, 1], [0, 0, 0, 0], [1, 0, 0]):
        with pytest.raises(ValueError, match="quaternion"):
            openscene.quaternion_yaw(bad)


def test_tilted_poses_give_navsims_trajectory(tree: dict) -> None:
    """Roll and pitch on every frame: the converted trajectory equals NAVSIM's (pyquaternion yaw, its SE(2) maths in
    the stand-in), not the level one."""
    from schemas.presets import get_preset
    from tests import navsim_standins as ns
    from world.dataset import dataset_fields

    name = tree["names"][0]
    frames = openscene.load_log(tree["root"] / "navsim_logs" / "mini" / f"{name}.pkl")
    rng = np.random.default_rng(3)
    for f in frames:
        yaw = openscene.quaternion_yaw(f["ego2global_rotation"])
        f["ego2global_rotation"] = _tilted(yaw, rng.uniform(-0.06, 0.06), rng.uniform(-0.04, 0.04))
    flt, preset = openscene.SceneFilter(), get_preset("tiny")
    window = frames[2 : 2 + flt.num_frames]
    blobs = tree["root"] / "sensor_blobs" / "mini"
    s = openscene.scene_sample(window, flt, blobs, preset, dataset_fields(preset))
    poses = [np.array([*np.asarray(f["ego2global_translation"], float)[:2], ns._yaw(f["ego2global_rotation"])])
             for f in window]
    want = np.stack([ns._local(poses[3], p) for p in poses[4:12]])
    np.testing.assert_allclose(s["trajectory"], want, atol=2e-5)


# --------------------------------------------------------------------------------------- train and eval
def test_one_training_step_on_converted_shards(tree: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                               ) -> None:
    from modelio.checkpoint import read_checkpoint

    code = cli.main(["train", "planner", "--data", str(tree["out"]), "--out", str(tmp_path / "run"), "--epochs",
                     "1", "--max-steps", "1", "--batch-size", "8", "--threads", "1", "--vocab-size", "32",
                     "--no-progress"])
    assert code == 0
    out = capsys.readouterr().out
    assert "map-head losses masked (w_bev = 0)" in out
    ck = read_checkpoint(tmp_path / "run" / "planner_last.safetensors", "planner")
    assert ck["config"]["w_bev"] == 0.0 and ck["epoch"] == 1


def test_map_losses_masked_only_without_map_target(tree: dict, tmp_path: Path) -> None:
    from schemas.presets import get_preset
    from slow_guidance.config import GuidanceConfig
    from training.data import write_fake_dataset

    cfg = GuidanceConfig.from_preset(get_preset("tiny"))
    assert openscene.mask_map_losses(cfg, str(tree["out"])) == ["w_bev", "w_dac"]
    assert (cfg.w_bev, cfg.w_dac) == (0.0, 0.0)
    fake = write_fake_dataset(tmp_path / "fake", 20, get_preset("tiny"))
    cfg2 = GuidanceConfig.from_preset(get_preset("tiny"))
    assert openscene.mask_map_losses(cfg2, str(fake)) == [] and cfg2.w_bev == 1.0


def test_open_eval_prints_an_unofficial_proxy(tree: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                              ) -> None:
    path = tmp_path / "eval.json"
    code = cli.main(["eval", "--planner", "mimir", "--protocol", "open", "--data", str(tree["out"]), "--json",
                     str(path), "--max-samples-per-episode", "2", "--no-progress"])
    assert code == 0
    out = capsys.readouterr().out
    assert "UNOFFICIAL proxy" in out and "missing sub-scores: no_at_fault_collisions" in out
    rep = json.loads(path.read_text())
    assert rep["official"] is False and rep["pdms"] is None and rep["n"] == 6
    assert {"l2_4s_m", "collision_free", "comfort"} <= set(rep["metrics"])
    assert "drivable_area_compliance" in rep["missing_sub_scores"]


def test_proxy_scores_of_the_logged_trajectory_are_perfect(tree: dict) -> None:
    from training.navsim_proxy import sample_scores

    reader = SampleReader(tree["out"])
    for i in range(0, len(reader), 7):
        s = reader[i]
        r = sample_scores(s["trajectory"].astype(np.float64), s)
        assert r["ade_m"] < 1e-9 and r["collision_free"] == 1.0 and r["comfort"] == 1.0
        shifted = s["trajectory"].astype(np.float64) + [[1.0, 0.0, 0.0]]
        assert abs(sample_scores(shifted, s)["l2_2s_m"] - 1.0) < 1e-6


# ------------------------------------------------------------------------------------------ agent module
def _imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_agent_module_is_python39_and_imports_only_navsims_environment() -> None:
    for path in PY39_FILES:
        ast.parse(path.read_text(), filename=str(path), feature_version=(3, 9))
    ours = {"schemas", "runtime", "perception", "slow_guidance", "fast_planner", "world", "scoring", "training",
            "deploy", "datasources", "tests"}
    roots = _imported_roots(AGENT_FILE)
    assert not roots & ours
    assert roots - set(sys.stdlib_module_names) <= {"numpy", "cv2", "msgpack", "zenoh", "navsim", "nuplan"}
    assert _imported_roots(REPO / "datasources" / "pcd.py") - set(sys.stdlib_module_names) == {"numpy"}


def _harness(py: str, tokens: list[str], root: Path, port: int, out: Path, timeout_s: float, **kw: float
             ) -> tuple[dict, float]:
    cmd = [py, str(REPO / "tests" / "navsim_harness.py"), "--agent", str(AGENT_FILE), "--root", str(root),
           "--tokens", ",".join(tokens), "--base-port", str(port), "--out", str(out)]
    for k, v in kw.items():
        cmd += [f"--{k.replace('_', '-')}", str(v)]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        log, _ = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert out.is_file(), log.decode(errors="replace")[-2000:]
    return json.loads(out.read_text()), time.monotonic() - t0


def test_agent_without_a_stack_fails_clearly_and_in_bounded_time(tree: dict, tmp_path: Path) -> None:
    py = navsim_python() or sys.executable
    rep, wall = _harness(py, tree["kept"][:1], tree["root"], free_base_port(), tmp_path / "r.json", 60,
                         connect_timeout=2.0)
    assert not rep["ok"] and "mimir launch --profile navsim" in rep["error"] and "RuntimeError" in rep["error"]
    assert rep["elapsed_s"] < 20 and wall < 60


def test_agent_against_a_live_navsim_stack(tree: dict, tmp_path: Path) -> None:
    """The harness calls the agent as run_pdm_score does; the stack is the `navsim` launch profile (guidance +
    planner with the shipped checkpoints, lockstep) on free loopback ports; every process is reaped by PID."""
    from runtime.profiles import resolve_profile, units_for_profile
    from runtime.supervisor import Supervisor
    from runtime.units import DEFAULT_UNITS_DIR

    py = navsim_python() or sys.executable
    port = free_base_port()
    names = tree["names"]
    first = tree["written"][names[0]]["tokens"][3:-10][:5]  # five consecutive scenes of one log
    other = tree["written"][names[2]]["tokens"][3:-10][:1]  # then a scene of another log: a new episode
    units = units_for_profile(resolve_profile("navsim"), DEFAULT_UNITS_DIR)
    assert [u.name for u in units] == ["mimir-slow-guidance.service", "mimir-fast-planner.service"]
    sup = Supervisor(units, tmp_path / "run", {"MIMIR_ZENOH_BASE_PORT": str(port)})
    try:
        assert sup.start(timeout=180), "\n".join(sup.status_lines())
        rep, _ = _harness(py, first + other, tree["root"], port, tmp_path / "h.json", 240, plan_timeout=60.0,
                          instances=2, shuffle_seed=3)
    finally:
        started = {e.pid for e in sup.events(kind="start") if e.pid}
        sup.close(timeout=30)
    assert [pid for pid in started if alive(pid)] == []
    assert rep["ok"], rep["error"]
    if navsim_python():
        assert rep["python"].startswith("3.9")
    poses = np.array(rep["poses"])
    assert poses.shape == (6, 8, 3) and np.isfinite(poses).all()
    assert poses[:, -1, 0].min() > 5.0  # the expert drives on; so does the planner
    # two agent instances in one process (as run_pdm_score makes per chunk) share one zenoh session. Each scene is
    # keyed by (log, 0.5 s step): odd steps are served through the goal cache (L-KE of the previous history frame's
    # fresh guidance), even steps fresh, whatever the order of the calls
    want = {}
    for token in first + other:
        log = next(n for n in names if token in tree["written"][n]["tokens"])
        step = navsim_agent.step_of(openscene_fixture.T0_US + tree["written"][log]["tokens"].index(token) * 500_000)
        want[f"{log}:{step}"] = "linear" if step % 2 else "fresh"
    assert rep["scene_modes"] == want and rep["fallbacks"] == {}
    assert rep["modes"] == {m: list(want.values()).count(m) for m in set(want.values())}
    # NAVSIM iterates over a set of tokens: the shuffled pass gives the same plans token by token
    assert list(rep["shuffled_poses"]) != rep["tokens"]
    for token, got in zip(rep["tokens"], rep["poses"], strict=True):
        np.testing.assert_allclose(rep["shuffled_poses"][token], got, atol=1e-5, err_msg=token)


def test_workers_give_the_same_shards_and_anns_are_optional(tree: dict, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "tree"
    shutil.copytree(tree["root"], root)
    name = tree["names"][2]
    path = root / "navsim_logs" / "mini" / f"{name}.pkl"
    frames = pickle.loads(path.read_bytes())
    for f in frames:  # test-style metadata: no annotations
        del f["anns"]
    path.write_bytes(pickle.dumps(frames))
    out = tmp_path / "w2"
    code = cli.main(["data", "navsim", "--root", str(root), "--split", "mini", "--filter",
                     str(root / "navtest_like.yaml"), "--out", str(out), "--workers", "2", "--no-progress"])
    assert code == 0
    assert "scenes had no `anns`" in capsys.readouterr().out
    a, b = SampleReader(tree["out"]), SampleReader(out)
    assert len(a) == len(b) and a.manifest["episodes"] == b.manifest["episodes"]
    for i in range(len(a)):
        sa, sb = a[i], b[i]
        third = a.episodes[2]["first_sample"] <= i
        for k in sa:
            if third and k.startswith("agents"):
                assert not sb[k].any()
            else:
                np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)


def test_map_target_from_nuplan_style_maps(tree: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """With a map set (the fixture's GPKG: lon/lat layers, UTM `meta.projectedCoordSystem`, as nuPlan's), the BEV
    target is drawn from the map around the rear axle and matches the world's own render of the same road."""
    from schemas.presets import get_preset
    from world.sensors import renderer_for

    out = tmp_path / "mapped"
    code = cli.main(["data", "navsim", "--root", str(tree["root"]), "--split", "mini", "--filter",
                     str(tree["root"] / "navtest_like.yaml"), "--out", str(out), "--maps",
                     str(tree["root"] / "maps"), "--no-progress"])
    assert code == 0 and "drawn from the nuPlan maps" in capsys.readouterr().out
    reader = SampleReader(out)
    assert reader.manifest["map_target"] is True and openscene.lacks_map_target(str(out)) == []
    spec = get_preset("tiny").sensors
    agree = []
    for ep in reader.episodes:
        w = tree["written"][ep["log_name"]]
        truth = openscene_fixture.rear_axle_truth(w["log"].ego[w["steps"]])
        render = renderer_for(w["log"].geometry, spec)
        for j in range(0, ep["n_samples"], 3):
            s = reader[ep["first_sample"] + j]
            f = int(s["step"])
            want = render.bev_semantic(truth[f, :3], w["log"].agents[w["steps"][f]])
            agree.append(float((s["bev_semantic"] == want).mean()))
            assert (s["bev_semantic"] > 0).mean() > 0.05
    assert np.mean(agree) > 0.97 and min(agree) > 0.93, agree
    bad = tmp_path / "nomaps"
    bad.mkdir()
    code = cli.main(["data", "navsim", "--root", str(tree["root"]), "--split", "mini", "--out", str(tmp_path / "x"),
                     "--maps", str(bad), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "nuplan-maps-v1.0.json" in err and len(err.splitlines()) == 1


# ------------------------------------------------------------------------------------- official scoring
def _fake_upstream(monkeypatch: pytest.MonkeyPatch, tokens: list[str], calls: list[dict]) -> dict:
    """Stand-ins for the upstream modules `mimir navsim score` uses, under upstream's module names (so pickles name
    navsim.common.dataclasses.Trajectory as a real submission does). pdm_score checks its arguments and records the
    call order; its score is a function of the trajectory it is given."""
    import importlib.machinery
    import types
    from dataclasses import dataclass

    from tests import navsim_standins as ns

    def module(name: str, package: bool = True, **attrs: object) -> types.ModuleType:
        m = types.ModuleType(name)
        m.__spec__ = importlib.machinery.ModuleSpec(name, None, is_package=package)
        if package:
            m.__path__ = []
        m.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, m)
        return m

    traj_cls = type("Trajectory", (ns.Trajectory,), {"__module__": "navsim.common.dataclasses"})
    sampling_cls = type("TrajectorySampling", (ns.TrajectorySampling,),
                        {"__module__": "nuplan.planning.simulation.trajectory.trajectory_sampling"})

    class MetricCacheLoader:
        def __init__(self, root: Path) -> None:
            self.root, self.tokens = Path(root), list(tokens)

        def get_from_token(self, token: str) -> dict:
            return {"token": token}

    class PDMSimulator:
        def __init__(self, proposal_sampling: object) -> None:
            self.proposal_sampling = proposal_sampling

    @dataclass
    class PDMScorerConfig:
        progress_weight: float = 5.0

    class PDMScorer:
        def __init__(self, proposal_sampling: object, config: object) -> None:
            assert isinstance(config, PDMScorerConfig)
            self.proposal_sampling = proposal_sampling

    @dataclass
    class PDMResults:
        no_at_fault_collisions: float
        ego_progress: float
        score: float

    def pdm_score(metric_cache: dict, model_trajectory: object, future_sampling: object, simulator: PDMSimulator,
                  scorer: PDMScorer) -> PDMResults:
        assert type(model_trajectory) is traj_cls and model_trajectory.poses.dtype == np.float32
        assert model_trajectory.poses.shape == (8, 3)
        s = model_trajectory.trajectory_sampling
        assert (s.num_poses, s.interval_length) == (8, 0.5)
        assert future_sampling is simulator.proposal_sampling is scorer.proposal_sampling
        assert (future_sampling.num_poses, future_sampling.interval_length) == (40, 0.1)
        calls.append({"token": metric_cache["token"], "poses": model_trajectory.poses.copy()})
        x = float(model_trajectory.poses[-1, 0])
        return PDMResults(1.0, min(1.0, max(0.0, x / 30.0)), 1.0 / (1.0 + abs(x - 20.0)))

    module("navsim")
    module("navsim.common")
    module("navsim.common.dataclasses", False, Trajectory=traj_cls)
    module("navsim.common.dataloader", False, MetricCacheLoader=MetricCacheLoader)
    module("navsim.evaluate")
    module("navsim.evaluate.pdm_score", False, pdm_score=pdm_score)
    for name in ("navsim.planning", "navsim.planning.simulation", "navsim.planning.simulation.planner",
                 "navsim.planning.simulation.planner.pdm_planner",
                 "navsim.planning.simulation.planner.pdm_planner.simulation",
                 "navsim.planning.simulation.planner.pdm_planner.scoring", "nuplan", "nuplan.planning",
                 "nuplan.planning.simulation", "nuplan.planning.simulation.trajectory"):
        module(name)
    module("navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator", False,
           PDMSimulator=PDMSimulator)
    module("navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer", False, PDMScorer=PDMScorer,
           PDMScorerConfig=PDMScorerConfig)
    module("nuplan.planning.simulation.trajectory.trajectory_sampling", False, TrajectorySampling=sampling_cls)
    return {"Trajectory": traj_cls, "TrajectorySampling": sampling_cls}


def test_navsim_score_calls_upstream_pdm_score_in_timestamp_order_and_writes_the_submission(
        tree: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    reader = SampleReader(tree["out"])
    order = []  # what upstream's loop sees: logs, then frames, in time order (2 scenes per log spread as --max)
    from training.jobs import spread

    for e in sorted(reader.episodes, key=lambda e: e["log_name"]):
        for i in spread(list(range(e["n_samples"])), 2):
            order.append((e["log_name"], int(reader[e["first_sample"] + i]["step"]), e["tokens"][i]))
    assert [o[:2] for o in order] == sorted(o[:2] for o in order)
    cached = [t for _, _, t in order][1:]  # the first scene has no metric-cache entry
    calls: list[dict] = []
    classes = _fake_upstream(monkeypatch, cached, calls)
    (tmp_path / "cache").mkdir()
    sub, rep_path = tmp_path / "submission.pkl", tmp_path / "score.json"
    code = cli.main(["navsim", "score", "--data", str(tree["out"]), "--metric-cache", str(tmp_path / "cache"),
                     "--max-samples-per-episode", "2", "--submission", str(sub), "--team-name", "t",
                     "--authors", "a, b", "--json", str(rep_path)])
    assert code == 0, capsys.readouterr().err
    assert "OFFICIAL (upstream NAVSIM" in capsys.readouterr().out
    assert [c["token"] for c in calls] == cached  # token by token, in timestamp order
    rep = json.loads(rep_path.read_text())
    assert rep["official"] is True and rep["scorer"] == "upstream pdm_score"
    assert rep["counters"] == {"not_in_metric_cache": 1} and rep["n_valid"] == len(cached)
    want = [1.0 / (1.0 + abs(float(c["poses"][-1, 0]) - 20.0)) for c in calls]
    assert rep["pdms"] == pytest.approx(np.mean(want), abs=1e-6)
    # the submission: upstream's layout, upstream's classes, every planned token (also the uncached one)
    assert b"navsim.common.dataclasses" in sub.read_bytes() and b"Trajectory" in sub.read_bytes()
    back = pickle.loads(sub.read_bytes())
    assert list(back) == ["team_name", "authors", "email", "institution", "country / region", "predictions"]
    assert back["team_name"] == "t" and back["authors"] == ["a", "b"]
    assert isinstance(back["predictions"], list) and len(back["predictions"]) == 1
    preds = back["predictions"][0]
    assert sorted(preds) == sorted(t for _, _, t in order)
    for c in calls:
        traj = preds[c["token"]]
        assert type(traj) is classes["Trajectory"] and traj.trajectory_sampling.num_poses == 8
        np.testing.assert_array_equal(traj.poses, c["poses"])


def test_navsim_score_without_upstream_is_the_proxy_and_names_a_wrong_navsim(
        tree: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    import importlib.machinery
    import types

    from training import navsim_score

    api, why = navsim_score.upstream_api()
    assert api is None and "not installed" in why  # this machine has no NAVSIM
    rep_path = tmp_path / "proxy.json"
    assert cli.main(["navsim", "score", "--data", str(tree["out"]), "--max-samples-per-episode", "1", "--json",
                     str(rep_path)]) == 0
    assert "UNOFFICIAL proxy" in capsys.readouterr().out
    rep = json.loads(rep_path.read_text())
    assert rep["official"] is False and rep["pdms"] is None and "l2_4s_m" in rep["metrics"]
    assert cli.main(["navsim", "score", "--data", str(tree["out"]), "--metric-cache", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "needs upstream NAVSIM" in err
    wrong = types.ModuleType("navsim")  # what `pip install navsim` gives: a module of that name, none of NAVSIM's
    wrong.__spec__ = importlib.machinery.ModuleSpec("navsim", None)
    wrong.__spec__.origin = "/site-packages/navsim/__init__.py"
    monkeypatch.setitem(sys.modules, "navsim", wrong)
    api, why = navsim_score.upstream_api()
    assert api is None and "is not autonomousvision's NAVSIM" in why and "navsim.common.dataclasses" in why


# ------------------------------------------------------------------------------------------ NAVSIM training
@pytest.mark.parametrize("network", ["planner", "guidance"])
def test_one_navsim_training_step_through_the_agents_builders(tree: dict, tmp_path: Path, network: str) -> None:
    """NAVSIM's run_training, as its Dataset and Lightning module call the agent: builders per token (AgentInput,
    Scene from the stand-in loader), a collated batch, forward, compute_loss, the agent's optimizer, one step. The
    features and targets equal what `mimir data navsim` wrote for the same tokens."""
    import torch

    from tests import navsim_standins as ns
    from training.navsim_training import MimirTrainingAgent
    from training.vocabulary import build_vocabulary

    navsim_agent.use_navsim_api(ns.SensorConfig, ns.Trajectory, ns.TrajectorySampling)
    reader = SampleReader(tree["out"])
    voc = tmp_path / "vocabulary.npz"
    build_vocabulary(np.stack([reader[i]["trajectory"] for i in range(len(reader))]), 32, 20).save(voc)
    agent = MimirTrainingAgent(str(voc), network=network)
    ep = reader.episodes[0]
    tokens = ep["tokens"][:4]
    loader = ns.SceneLoader(str(tree["root"]), "mini", agent.get_sensor_config(), tokens=tokens)
    (fb,), (tb,) = agent.get_feature_builders(), agent.get_target_builders()
    feats, targs = [], []
    for j, token in enumerate(tokens):
        f = fb.compute_features(loader.get_agent_input_from_token(token))
        t = tb.compute_targets(loader.get_scene_from_token(token))
        s = reader[ep["first_sample"] + j]
        np.testing.assert_array_equal(f["lidar_bev"].numpy(), s["lidar_bev"])
        np.testing.assert_allclose(f["ego_status"].numpy(), s["ego_status"], atol=1e-6)
        assert np.abs(f["camera"].numpy().astype(int) - s["camera"]).mean() < 2.0  # PIL vs OpenCV JPEG decoding
        for k in ("trajectory", "agents", "agents_future"):
            np.testing.assert_allclose(t[k].numpy(), s[k], atol=1e-4, err_msg=k)
        for k in ("agents_mask", "agents_future_mask"):
            np.testing.assert_array_equal(t[k].numpy(), s[k])
        feats.append(f)
        targs.append(t)
    features = {k: torch.stack([f[k] for f in feats]) for k in feats[0]}
    targets = {k: torch.stack([t[k] for t in targs]) for k in targs[0]}
    opt = agent.get_optimizers()
    before = [p.detach().clone() for p in agent.parameters()]
    agent.train()
    loss = agent.compute_loss(features, targets, agent.forward(features))
    assert loss.ndim == 0 and torch.isfinite(loss)
    opt.zero_grad()
    loss.backward()
    opt.step()
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.parameters(), strict=True))
    assert agent.cfg.w_bev == 0.0 and agent.last_parts
    with pytest.raises(RuntimeError, match="MimirAgent"):
        agent.compute_trajectory(None)


def test_nuplan_map_read_with_pyogrio_in_each_layers_crs(tmp_path: Path) -> None:
    """A GeoPackage written by GDAL (pyogrio / geopandas) with nuPlan's layer names, layers in different CRSs (one
    with an empty geometry), a `meta` layer naming the UTM zone: MapSet reprojects every layer to UTM."""
    import geopandas as gpd
    import pandas as pd
    import pyogrio
    import pyproj
    import shapely

    from datasources.nuplan_maps import MapError, MapSet

    utm = "EPSG:32611"  # Las Vegas
    x0, y0 = 664_000.0, 3_997_000.0
    lane = shapely.box(x0, y0, x0 + 60, y0 + 3.5)
    connector = shapely.box(x0 + 60, y0, x0 + 70, y0 + 3.5)
    centre = shapely.LineString([(x0, y0 + 1.75), (x0 + 70, y0 + 1.75)])
    root = tmp_path / "maps"
    folder = root / "us-nv-las-vegas-strip" / "9.15.1915"
    folder.mkdir(parents=True)
    (root / "nuplan-maps-v1.0.json").write_text(json.dumps({"us-nv-las-vegas-strip": {"version": "9.15.1915"}}))
    path = folder / "map.gpkg"

    def write(layer: str, geoms: list, crs: str) -> None:
        to = pyproj.Transformer.from_crs(utm, crs, always_xy=True)
        moved = [g if g.is_empty else shapely.transform(g, lambda xy: np.stack(to.transform(xy[:, 0], xy[:, 1]), 1))
                 for g in geoms]
        gpd.GeoDataFrame({"id": np.arange(len(moved))}, geometry=moved, crs=crs).to_file(
            path, layer=layer, driver="GPKG", engine="pyogrio")

    pyogrio.write_dataframe(pd.DataFrame({"key": ["projectedCoordSystem"], "value": [utm]}), path, layer="meta",
                            driver="GPKG")
    write("lanes_polygons", [lane, shapely.Polygon()], "EPSG:4326")
    write("gen_lane_connectors_scaled_width_polygons", [connector], "EPSG:3857")
    write("baseline_paths", [centre], utm)
    road = MapSet(root).road_geometry("las_vegas", (x0 - 10, y0 - 10, x0 + 80, y0 + 20), (x0, y0))
    assert abs(road.drivable.area - 70 * 3.5) < 0.5 and road.drivable.bounds == pytest.approx((0, 0, 70, 3.5),
                                                                                              abs=1e-3)
    assert len(road.lanes) == 1 and np.allclose(road.lanes[0].centerline, [[0, 1.75], [70, 1.75]], atol=1e-3)
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    (bad / "us-nv-las-vegas-strip" / "9.15.1915" / "map.gpkg").write_bytes(b"not a geopackage")
    with pytest.raises(MapError, match="not a readable GeoPackage") as err:
        MapSet(bad).road_geometry("us-nv-las-vegas-strip", (0, 0, 1, 1))
    assert "\n" not in str(err.value)
