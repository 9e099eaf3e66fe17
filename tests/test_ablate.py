"""`mimir ablate`: every table on fake checkpoints and very short episodes; JSON shape, markdown, the
closed-loop cache, Gamma3/Gamma4 b_next switch and the extension latency."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from mimir.cli import main as cli_main
from training import ablate
from training.ablations.common import ExtensionTimer


@pytest.fixture(scope="module")
def ck(fake_checkpoints: Path) -> Path:
    return fake_checkpoints


def _ablate(tmp_path: Path, *args: str, name: str = "out.json", progress: bool = False) -> tuple[dict, str]:
    path, md = tmp_path / name, tmp_path / (name + ".md")
    quiet = [] if progress else ["--no-progress"]
    rc = cli_main(["ablate", *args, *quiet, "--json", str(path), "--markdown", str(md)])
    assert rc == 0
    return json.loads(path.read_text()), md.read_text()


def test_horizon_short(tmp_path: Path, ck: Path) -> None:
    r, md = _ablate(tmp_path, "horizon", "--checkpoint-dir", str(ck), "--seeds", "200000:200001", "--scenarios",
                    "highway", "--duration", "9", "--samples-per-episode", "1", "--horizons", "0,1,2", "--plot-dir",
                    str(tmp_path / "plots"), progress=True)
    assert r["horizons"] == [0, 1, 2]
    assert set(r["rows"]) == {"linear@0", "linear@1", "linear@2", "dac@0", "dac@1", "dac@2", "none", "oracle"}
    assert all(row["n"] == 1 for row in r["rows"].values())
    assert r["modes"]["fresh"] == 2 and r["modes"].get("linear", 0) == 2  # n = 0 is fresh for both extensions
    # n = 0 is the same fresh goal for both extensions: same plan, same score
    assert r["rows"]["linear@0"]["pdms"] == r["rows"]["dac@0"]["pdms"]
    assert r["rows"]["linear@0"]["goal_err_m"] == r["rows"]["dac@0"]["goal_err_m"]
    assert all(Path(x).is_file() for x in r["plots"])
    assert "L-KE PDMS" in md and "DAC-KE PDMS" in md and "n=2" in md
    r2, _ = _ablate(tmp_path, "horizon", "--checkpoint-dir", str(ck), "--seeds", "200000:200001", "--scenarios",
                    "highway", "--duration", "9", "--samples-per-episode", "1", "--horizons", "0,2", "--plan-source",
                    "log", name="log.json")
    assert r2["plan_source"] == "log" and r2["rows"]["dac@0"]["pdms"] == r["rows"]["dac@0"]["pdms"]


def test_planners_share_samples(tmp_path: Path, ck: Path) -> None:
    r, md = _ablate(tmp_path, "planners", "--checkpoint-dir", str(ck), "--planners", "cv,mimir,expert,mimir@noise=none",
                    "--seeds", "200000:200001", "--scenarios", "highway", "--duration", "7", "--samples-per-episode",
                    "1", "--pairs", "mimir@noise=none~mimir", progress=True)
    assert list(r["rows"]) == ["cv", "mimir", "expert", "mimir@noise=none"]
    assert r["paired"]["mimir@noise=none-mimir"]["ec"]["n"] == 1 and "HC" in md
    assert r["paired"]["mimir@noise=none-mimir"]["episode_pdms"]["n"] == 1 and "over episode means" in md
    assert all(row["n"] == 1 and 0 <= row["epdms"] <= 1 for row in r["rows"].values())
    assert r["rows"]["expert"]["pdms"] >= r["rows"]["cv"]["pdms"] - 0.5
    assert "| cv | 1 |" in md
    sw = r["rows"]["mimir"]["mode_switch"]  # the diffusion rows report whether their driven mode changed
    assert sw["n"] == 1 and sw["rate"] in (0.0, 1.0) and r["rows"]["cv"]["mode_switch"] is None
    assert "mode switches" in md
    written = ablate.plot_report(r, tmp_path / "plots")
    assert len(written) == 1 and Path(written[0]).stat().st_size > 1000


def test_extension_and_components_closed(tmp_path: Path, ck: Path) -> None:
    cache = tmp_path / "cache"
    common = ("--checkpoint-dir", str(ck), "--seeds", "200000:200001", "--scenarios", "highway",
              "--closed-duration", "2", "--cache-dir", str(cache))
    r, md = _ablate(tmp_path, "extension", *common)
    assert list(r["rows"]) == ["Gamma0", "Gamma1", "Gamma2", "Gamma3", "Gamma4"]
    assert r["rows"]["Gamma0"]["guidance_modes"] == {"fresh": 4}
    assert r["rows"]["Gamma2"]["guidance_modes"] == {"fresh": 2, "linear": 2}
    assert r["rows"]["Gamma1"]["guidance_modes"] == {"fresh": 2, "mlp": 2}
    for g in ("Gamma1", "Gamma2", "Gamma3", "Gamma4"):
        lat = r["rows"][g]["extension_latency_us"]
        assert lat["count"] == 2 and 0 < lat["p50"] < 1e5
    assert "extension_latency_us" not in r["rows"]["Gamma0"]  # no stale frame
    assert "Gamma4" in md and "b_next" in md
    n_cached = len(list(cache.glob("*.json")))
    assert n_cached == 5
    # components closed: M3 (k = 1, dac, no b_next) is Gamma0's cached episode
    r2, md2 = _ablate(tmp_path, "components", *common, "--protocols", "closed", name="comp.json")
    assert set(r2["rows"]) == {"M0", "M1", "M2", "M3"}
    assert r2["rows"]["M0"]["closed"]["guidance_modes"] == {"none": 4}
    assert r2["rows"]["M3"]["closed"]["guidance_modes"] == r["rows"]["Gamma0"]["guidance_modes"]
    assert len(list(cache.glob("*.json"))) == n_cached + 3
    assert "M3" in md2


@pytest.mark.slow
def test_components_two_stage_one_group(tmp_path: Path, ck: Path) -> None:
    r, md = _ablate(tmp_path, "components", "--checkpoint-dir", str(ck), "--seeds", "200000:200001", "--scenarios",
                    "highway", "--duration", "11", "--protocols", "two-stage", "--two-stage-episodes", "1",
                    "--cache-dir", str(tmp_path / "c"))
    for m in ("M0", "M1", "M2", "M3"):
        ts = r["rows"][m]["two_stage"]
        assert ts["n"] == 1 and 0 <= ts["epdms"] <= 1
    assert len(list((tmp_path / "c").glob("ts_*.json"))) == 4
    assert "two-stage" in md


def test_extension_timer_sees_stale_frames_through_the_step(ck: Path) -> None:
    """The planner step with the ablation's hook: b_next switched by the cache flag, one timing per stale frame."""
    from fast_planner.goal_cache import GoalCache, GuidanceSample
    from fast_planner.step import plan_frame
    from mimir.standins import synthetic_frame

    class Model:
        vocab_id = "v"
        vocabulary = np.array([[10.0, 0.0], [20.0, 0.0]])

        def infer(self, sample: dict, mu: np.ndarray | None, b: np.ndarray | None) -> dict:
            return {"poses": np.zeros((8, 3)), "candidate_scores": np.zeros(1)}

    for flag, want in ((False, 1.0), (True, 3.0)):
        cache = GoalCache(Model.vocabulary, "v", extension="dac", use_b_next=flag)
        cache.update_guidance(GuidanceSample(frame_id=0, stamp_s=0.0, ego_pose=np.zeros(3), mu=np.array([10.0, 0]),
                                             b=np.ones(2), vocab_id="v", dac_scores=np.ones(2, np.float32),
                                             mu_next=None, b_next=np.full(2, 3.0)))
        timer = ExtensionTimer()
        plan = plan_frame(Model(), cache, synthetic_frame(1, 0.5), timer)
        assert plan.guidance_mode == "dac" and plan.b[0] == want and len(timer.query_us) == 1


def test_goals_on_a_tiny_dataset(tmp_path: Path, ck: Path) -> None:
    from world.dataset import write_dataset

    data = tmp_path / "ds"
    write_dataset(data, "test", [("highway", 200000)], duration_s=8.0, workers=1, progress=False)
    r, md = _ablate(tmp_path, "goals", "--data", str(data), "--checkpoint-dir", str(ck), "--planners",
                    "mimir-gauss,mimir", "--plot-dir", str(tmp_path / "plots"), "--bev-examples", "1")
    row = r["rows"]["mimir"]
    assert row["n"] > 3 and row["raw_goal_l2_m"] >= 0 and -1 <= row["spearman_b_vs_err"] <= 1
    # the DAC head against the exact map, over the distance head's top candidates
    assert row["dac_top_k"] == 64 and 0 <= row["dac_candidates_off_road"] <= 1
    assert 0 <= row["goal_footprint_off_road"] <= 1
    assert row["dac_false_on_road"] is None or 0 <= row["dac_false_on_road"] <= 1
    assert row["dac_auc"] is None or 0 <= row["dac_auc"] <= 1
    assert Path(r["plot"]).is_file() and r["bev"] and all(Path(b["path"]).is_file() for b in r["bev"])
    assert "mimir-gauss" in md


def test_goal_response_on_a_tiny_dataset(tmp_path: Path, ck: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from training.ablations.goal_response import RESPONSE_B
    from world.dataset import write_dataset

    data = tmp_path / "ds"
    write_dataset(data, "test", [("highway", 200000)], duration_s=8.0, workers=1, progress=False)
    r, md = _ablate(tmp_path, "goal-response", "--data", str(data), "--checkpoint-dir", str(ck), "--planners",
                    "diffusiondrive,mimir", "--max-samples", "3")
    m, d = r["rows"]["mimir"], r["rows"]["diffusiondrive"]
    assert m["n"] == d["n"] == 3 and len(m["per_sample"]) == 3
    assert "ade_oracle_m" in m and "ade_oracle_m" not in d  # M0 has no goal to follow
    ratio, lo, hi = m["ade_oracle_over_none"]
    assert lo <= ratio <= hi and ratio > 0
    for b in RESPONSE_B:
        assert np.isfinite(m[f"resp_lat_b{b:g}"][0]) and np.isfinite(m[f"resp_lon_b{b:g}"][0])
    assert "oracle / goal-free" in md and "lat b=0.5" in md and "FDE" in md and "fde_oracle_m" in m
    assert 0.0 <= m["lat_goals_on_road_share"] <= 1.0 and "drivable area only" in md
    for rec in m["per_sample"]:
        if rec["lat_goals_on_road"] == 2:  # both shifted goals on the road: the filtered response is the whole one
            assert rec["resp_lat_onroad_b0.5"] == pytest.approx(rec["resp_lat_b0.5"])
    rc = cli_main(["ablate", "goal-response", "--data", str(data), "--checkpoint-dir", str(ck), "--planners", "cv",
                   "--json", str(tmp_path / "cv.json")])
    assert rc == 2 and "privileged scene" in capsys.readouterr().err
    rc = cli_main(["ablate", "goal-response", "--data", str(data), "--checkpoint-dir", str(ck), "--lat-shift", "0",
                   "--json", str(tmp_path / "bad.json")])
    assert rc == 2 and "--lat-shift" in capsys.readouterr().err


def test_goal_response_on_road_filter_keeps_only_goals_on_the_road() -> None:
    """A planner that follows a goal only to its left, with only the left goals on the road: the whole lateral
    response is 0.5, the on-road one 1 (the right goal, off the road and ignored, is left out)."""
    from training.ablations.goal_response import LAT_SHIFT_M, sample_response

    truth = np.stack([np.linspace(2, 16, 8), np.zeros(8), np.zeros(8)], axis=1)

    class LeftFollower:
        guided = True

        def guide(self, sample: dict) -> dict:
            return {"mu": truth[-1, :2], "b": np.ones(2)}

        def plan(self, sample: dict, scene: object, goal: tuple | None) -> np.ndarray:
            out = truth.copy()
            if goal is not None and goal[0][1] > 0:
                out[-1, 1] = goal[0][1]
            return out

    rec = sample_response(LeftFollower(), {}, truth, on_road=lambda g: bool(g[1] > 0))
    assert rec["lat_goals_on_road"] == 1
    assert rec["resp_lat_b0.5"] == pytest.approx(0.5) and rec["resp_lat_onroad_b0.5"] == pytest.approx(1.0)
    assert LAT_SHIFT_M > 0
    none = sample_response(LeftFollower(), {}, truth, on_road=lambda g: False)
    assert none["lat_goals_on_road"] == 0 and np.isnan(none["resp_lat_onroad_b1"])


def test_markdown_handles_missing_values() -> None:
    rep = {"table": "planners", "rows": {"cv": {"n": 0, "pdms": None, "epdms": None, "epdms_ci95": None,
                                                "metrics": {}}}}
    assert "| cv | 0 | - | - ± - |" in ablate.markdown(rep)


def test_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli_main(["ablate", "goals", "--json", str(tmp_path / "x.json")])
    assert rc == 2 and "needs --data" in capsys.readouterr().err
    with pytest.raises(ValueError):
        ablate.run(argparse.Namespace(**{**vars(_parse(["horizon", "--json", "x"])), "samples_per_episode": 0}))


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    ablate.add_arguments(p)
    return p.parse_args(argv)


def test_closed_table_every_row_with_pairs(tmp_path: Path, ck: Path) -> None:
    """Driving score first, the same episodes for every row, paired per-episode differences against M0."""
    r, md = _ablate(tmp_path, "closed", "--checkpoint-dir", str(ck), "--seeds", "200000:200002", "--scenarios",
                    "highway,merge", "--closed-episodes", "2", "--closed-duration", "3", "--planners",
                    "diffusiondrive,mimir,cv", "--cache-dir", "")
    assert list(r["rows"]) == ["diffusiondrive", "mimir", "cv"]
    for row in r["rows"].values():
        assert row["episodes"] == 2 and 0.0 <= row["driving_score"] <= 1.0
        assert [(e["scenario"], e["seed"]) for e in row["episode_results"]] == [("highway", 200000), ("merge", 200001)]
    assert set(r["paired"]) == {"mimir~diffusiondrive", "cv~diffusiondrive"}
    assert r["paired"]["mimir~diffusiondrive"]["driving_score"]["n"] == 2
    assert md.index("driving score") < md.index("EPDMS")
    assert "mimir - diffusiondrive paired per episode (n=2)" in md


def test_closed_table_pools_seed_ranges_as_their_own_tables_would(tmp_path: Path, ck: Path) -> None:
    """`--seeds A:B,C:D` drives each range as its own table would (same scenario per seed, same cached episodes)
    and pools them; overlapping ranges and a contradicting --closed-episodes are refused in one line."""
    common = ["closed", "--checkpoint-dir", str(ck), "--scenarios", "highway,merge", "--closed-duration", "3",
              "--planners", "cv,diffusiondrive", "--cache-dir", str(tmp_path / "cache")]
    one, _ = _ablate(tmp_path, *common, "--seeds", "200010:200012", name="one.json")
    pooled, md = _ablate(tmp_path, *common, "--seeds", "200000:200001,200010:200012", name="pooled.json")
    eps = [(e["scenario"], e["seed"]) for e in pooled["rows"]["cv"]["episode_results"]]
    assert eps == [("highway", 200000), ("highway", 200010), ("merge", 200011)]
    assert pooled["rows"]["cv"]["episode_results"][1:] == one["rows"]["cv"]["episode_results"]
    assert pooled["paired"]["cv~diffusiondrive"]["driving_score"]["n"] == 3 and "(n=3)" in md
    with pytest.raises(ValueError, match="overlap"):
        ablate.run(_parse([*common, "--seeds", "200000:200005,200004:200006", "--json", str(tmp_path / "x.json")]))
    with pytest.raises(ValueError, match="not --closed-episodes 2"):
        ablate.run(_parse([*common, "--seeds", "200000:200001,200010:200012", "--closed-episodes", "2",
                           "--json", str(tmp_path / "y.json")]))
