"""`mimir eval`: open / closed / two-stage JSON reports on short episodes, workers, holdout, one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mimir.cli import main as cli_main
from training.evaluate import summarize

REQUIRED = {"planner", "protocol", "n", "pdms", "epdms", "metrics", "per_scenario", "timings", "episodes"}


def _eval(tmp_path: Path, *args: str, name: str = "out.json") -> dict:
    path = tmp_path / name
    rc = cli_main(["eval", *args, "--no-progress", "--json", str(path)])
    assert rc == 0
    report = json.loads(path.read_text())
    assert set(report) >= REQUIRED
    return report


def test_open_cv_one_sample(tmp_path: Path) -> None:
    r = _eval(tmp_path, "--planner", "cv", "--protocol", "open", "--seeds", "200000:200001", "--scenarios",
              "highway", "--duration", "7", "--max-samples-per-episode", "1", "--workers", "1")
    assert r["n"] == 1 and r["episodes"] == 1 and r["planner"] == "cv" and r["protocol"] == "open"
    assert 0.0 <= r["pdms"] <= 1.0 and 0.0 <= r["epdms"] <= 1.0
    assert {"nc", "dac", "ep", "ttc", "c", "lk", "hc", "ddc", "tlc"} <= set(r["metrics"])
    assert r["per_scenario"]["highway"]["n"] == 1
    assert r["timings"]["score_s_per_sample"] > 0


def test_closed_mimir_goal_cache_modes(tmp_path: Path, fake_checkpoints: Path) -> None:
    """Guidance every 2nd frame, DAC-KE between: half the frames fresh, half dac. Too short to score against a
    5 s future: the only plans kept are those during which the (untrained) planner left the road, at 0."""
    ck = fake_checkpoints
    r = _eval(tmp_path, "--planner", "mimir", "--protocol", "closed", "--checkpoint-dir", str(ck), "--seeds",
              "200000:200001", "--scenarios", "highway", "--duration", "3", "--workers", "1")
    assert r["guidance_modes"] == {"fresh": 3, "dac": 3}
    assert r["episodes"] == 1
    assert r["n"] == 0 or (r["off_road_rate"] == 1.0 and r["epdms"] == 0.0 and r["metrics"]["dac"] == 0.0)
    assert {"driving_score", "route_completion", "collisions_per_km", "off_road_rate", "off_road_time_s",
            "max_off_road_m", "episode_pdms"} <= set(r)
    assert 0.0 <= r["driving_score"] <= r["route_completion"]
    r = _eval(tmp_path, "--planner", "diffusiondrive", "--protocol", "closed", "--checkpoint-dir", str(ck),
              "--seeds", "900000:900001", "--split", "holdout", "--scenarios", "highway", "--duration", "1.5",
              "--workers", "1", name="dd.json")
    assert r["guidance_modes"] == {"none": 3} and r["split"] == "holdout"


@pytest.mark.slow
def test_closed_cv_and_expert_scored(tmp_path: Path) -> None:
    for planner in ("cv", "expert"):
        r = _eval(tmp_path, "--planner", planner, "--protocol", "closed", "--seeds", "900000:900002", "--split",
                  "holdout", "--scenarios", "highway", "--duration", "5.5", "--workers", "2", name=f"{planner}.json")
        assert r["episodes"] == 2 and r["n"] == 4 and 0 <= r["epdms"] <= 1
        assert r["guidance_modes"] == {"none": 22} and r["collisions_per_km"] >= 0
        assert r["timings"]["s_per_episode"] > 0


def test_closed_controller_is_used_and_reported(tmp_path: Path) -> None:
    """--controller reaches the episodes (a different car path, so different scores) and the report names it."""
    common = ("--planner", "expert", "--protocol", "closed", "--seeds", "900000:900001", "--split", "holdout",
              "--scenarios", "roundabout", "--duration", "6", "--workers", "1")
    lqr = _eval(tmp_path, *common, name="lqr.json")
    tight = _eval(tmp_path, *common, "--controller", "lqr-tight", name="tight.json")
    assert lqr["controller"] == "lqr" and tight["controller"] == "lqr-tight"
    assert lqr["episode_results"][0]["distance_m"] != tight["episode_results"][0]["distance_m"]


@pytest.mark.slow
def test_open_expert_two_workers(tmp_path: Path) -> None:
    r = _eval(tmp_path, "--planner", "expert", "--protocol", "open", "--seeds", "200000:200002", "--scenarios",
              "highway,merge", "--duration", "7", "--workers", "2")
    assert r["episodes"] + sum(r["dropped"].values()) == 2 and r["epdms"] > 0.5
    assert set(r["per_scenario"]) <= {"highway", "merge"}


@pytest.mark.slow
def test_two_stage_stop(tmp_path: Path) -> None:
    r = _eval(tmp_path, "--planner", "stop", "--protocol", "two-stage", "--seeds", "200000:200001", "--scenarios",
              "highway", "--duration", "10.5", "--workers", "1")
    assert r["n"] == 1 and "epdms_stage1" in r["metrics"] and "metrics_stage2" in r


@pytest.mark.parametrize(("args", "message"), [
    (["--planner", "nope", "--protocol", "open"], "unknown planner 'nope'"),
    (["--planner", "cv", "--protocol", "open", "--seeds", "5:3"], "B must be greater than A"),
    (["--planner", "cv", "--protocol", "open", "--seeds", "0:10"], "not all in split 'test'"),
    (["--planner", "cv", "--protocol", "open", "--scenarios", "moon"], "unknown scenario"),
    (["--planner", "mimir", "--protocol", "closed", "--checkpoint-dir", "/nonexistent/ck"], "needs checkpoint"),
    (["--planner", "cv", "--protocol", "closed", "--data", "/tmp"], "--data is for the open and two-stage"),
])
def test_errors_are_one_line(tmp_path: Path, capsys, args: list[str], message: str) -> None:
    rc = cli_main(["eval", *args, "--no-progress", "--json", str(tmp_path / "x.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x.json").exists()


def test_summarize_pools_records() -> None:
    rec = {"pdms": 1.0, "epdms": 0.5, "nc": 1.0, "ec": float("nan"), "step": 15}
    res = [{"index": 0, "scenario": "a", "seed": 1, "records": [rec, {**rec, "epdms": 1.0}], "counters": {}},
           {"index": 1, "scenario": "b", "seed": 2, "records": [], "counters": {}, "dropped": "crashed"}]
    r = summarize("open", "cv", res)
    assert r["n"] == 2 and r["epdms"] == 0.75 and r["episodes"] == 1 and r["dropped"] == {"crashed": 1}
    assert "ec" not in r["metrics"] and r["per_scenario"] == {"a": {"episodes": 1, "n": 2, "pdms": 1.0,
                                                                     "epdms": 0.75}}
