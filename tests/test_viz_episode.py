"""Episodes as files (coplanner_viz.episode): a benchmark episode replays to its own score, the first failure
is found and named in the decision log, and broken episode files are one-line errors."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np
import pytest

from coplanner_viz import entities as E
from coplanner_viz.app import add_parser, resolve_run, run_headless
from coplanner_viz.benchmark import Job, run_job
from coplanner_viz.episode import FORMAT, first_failure, load_spec, source_of, spec_from_split, spec_of
from coplanner_viz.errors import UserError
from core.metrics import MetricsResult, compute_metrics
from core.planners import make_planner
from core.scenario import load_scene
from core.simulator import SimConfig, simulate
from tests.test_viz_logging import REPO, checkpoint, read_rrd  # noqa: F401

CUT_IN = "scenarios/cut_in.json"


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_parser(p.add_subparsers())
    return p.parse_args(["run", *argv])


def _replay(path, tmp_path, denoise: bool = False):
    """Replay an episode file through `run`'s own path (resolve_run + run_headless); returns (score, observer, rrd)."""
    scene, knobs, make, spec = resolve_run(_args(str(path)))
    out = {}
    rrd = tmp_path / "replay.rrd"
    run_headless(scene, knobs, rrd, denoise=denoise, make_planner=make, on_done=lambda s: out.update(obs=s.observer))
    return out["obs"].result.score, out["obs"], rrd, spec


def test_benchmark_episode_replays_to_its_score(tmp_path):
    res = run_job(Job(str(REPO / CUT_IN), "pdm-closed", "nr", (), "pdm-closed"))
    assert "error" not in res, res
    ep = res["episode"]
    assert ep["format"] == FORMAT and ep["source"]["file"] == CUT_IN and len(ep["source"]["sha1"]) == 16
    assert ep["planner"] == "pdm-closed" and ep["mode"] == "nr" and ep["score"] == res["score"]
    path = tmp_path / "pdm-closed__nr__cut_in.json"
    path.write_text(json.dumps(res))
    score, _, _, spec = _replay(path, tmp_path)
    assert spec.score == res["score"]
    assert abs(score - res["score"]) < 1e-9


def test_coplanner_episode_replays_with_every_knob(tmp_path, checkpoint):  # noqa: F811
    """Non-default knobs (and the seed) come back from the file: the replay's CLS equals the recorded one."""
    knobs = dict(K=2, N=2, steps=3, tb=3.0, seed=7, strategy="direct", aggregator="min", checkpoint=checkpoint)
    planner = make_planner("coplanner", **knobs)
    scene = load_scene(REPO / CUT_IN)
    score = compute_metrics(simulate(scene, planner, SimConfig(mode="nr", ticks=12))).score
    spec = spec_of(CUT_IN, "coplanner", "nr", planner, None, float(score), ticks=12)
    d = spec.to_dict()
    assert d["knobs"]["seed"] == 7 and d["knobs"]["strategy"] == "direct" and d["knobs"]["K"] == 2
    assert "record_denoising" not in d["knobs"] and isinstance(d["knobs"]["refine_centerline_offsets"], list)
    path = tmp_path / "ep.json"
    path.write_text(json.dumps({"episode": d}))
    replayed, obs, rrd, _ = _replay(path, tmp_path, denoise=True)  # denoising recorded: same plan
    assert abs(replayed - score) < 1e-9
    assert read_rrd(rrd).at(E.SERIES_SPEED, "Scalars:scalars").keys() == set(range(12))


def test_source_names_the_split_from_the_seed():
    assert source_of("signalised_intersection:1000007") == {
        "split": "val",
        "family": "signalised_intersection",
        "seed": 1000007,
    }
    assert source_of("merge:3")["split"] == "train"
    assert source_of("merge:2000004")["split"] == "test-hard"
    spec = spec_from_split("val", "signalised_intersection:1000007", "idm", "nr", {})
    assert spec.item == "signalised_intersection:1000007"
    with pytest.raises(UserError, match="belongs to split train"):
        spec_from_split("val", "merge:3", "idm", "nr", {})
    with pytest.raises(UserError, match="FAMILY:SEED"):
        spec_from_split("val", "nosuch:1000000", "idm", "nr", {})
    assert spec_from_split("curated", "cut_in", "idm", "nr", {}).source["file"] == CUT_IN
    # the hard split's own families (benchmark --split hard episodes replay too)
    hard = spec_from_split("hard", "hesitant_crossing:3000004", "idm", "nr", {})
    want = {"split": "hard", "family": "hesitant_crossing", "seed": 3000004}
    assert hard.source == source_of("hesitant_crossing:3000004") == want
    assert hard.load_scene().num_ticks == 80
    with pytest.raises(UserError, match="families: hesitant_crossing"):
        spec_from_split("hard", "merge:3000000", "idm", "nr", {})


def test_first_failure_is_the_earliest_and_named():
    details = {
        "no_ego_at_fault_collisions": {
            "first_collision_frame": 116,
            "first_collision_agent": "cross_E0",
            "first_collision_type": "front",
        },
        "time_to_collision_within_bound": {"first_violation_frame": 98, "ttc_s": np.full(150, 0.5)},
        "drivable_area_compliance": {"first_violation_frame": -1},
    }
    f = first_failure(MetricsResult({}, 0.0, details))
    assert (f.tick, f.metric) == (98, "time_to_collision_within_bound") and "0.5 s" in f.text
    details["time_to_collision_within_bound"]["first_violation_frame"] = -1
    f = first_failure(MetricsResult({}, 0.0, details))
    assert f.tick == 116 and f.text == "at-fault collision with cross_E0 (front)"
    details["no_ego_at_fault_collisions"]["first_collision_frame"] = -1
    details["drivable_area_compliance"]["first_violation_frame"] = 40
    assert first_failure(MetricsResult({}, 0.0, details)).text == "off the drivable area"
    details["drivable_area_compliance"]["first_violation_frame"] = -1
    assert first_failure(MetricsResult({}, 1.0, details)) is None


def test_failure_is_logged_at_its_tick(tmp_path, monkeypatch):
    """A run whose metrics fail names the failure in the decision log at the failing tick (ERROR level)."""
    import coplanner_viz.logging as logging
    from coplanner_viz.episode import Failure

    monkeypatch.setattr(logging, "first_failure", lambda result: Failure(7, "drivable_area_compliance", "off road"))
    path = tmp_path / "ep.json"
    res = run_job(Job(str(REPO / CUT_IN), "idm", "nr", (), "idm"))
    path.write_text(json.dumps(res))
    _, obs, rrd, _ = _replay(path, tmp_path)
    assert obs.failure.tick == 7
    rows = read_rrd(rrd).rows["/" + E.DECISIONS]
    failures = [
        (row[E.TL_TICK], str(row["TextLog:text"])) for row in rows if "FIRST FAILURE" in str(row["TextLog:text"])
    ]
    assert len(failures) == 1 and failures[0][0] == 7 and "FIRST FAILURE: off road" in failures[0][1]


def test_bad_episode_files_are_one_line_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"episode": {"format": FORMAT, "planner": "idm"}}))
    with pytest.raises(UserError, match="bad.json: field 'source' missing"):
        load_spec(bad)
    bad.write_text(json.dumps({"format": FORMAT, "source": {"file": CUT_IN}, "planner": "nosuch"}))
    with pytest.raises(UserError, match="field 'planner'"):
        load_spec(bad)
    failed = tmp_path / "failed.json"
    failed.write_text(json.dumps({"item": "merge:1000000", "planner": "idm", "mode": "nr", "error": "boom"}))
    with pytest.raises(UserError, match="failed when it was recorded"):
        load_spec(failed)
    assert load_spec(REPO / CUT_IN) is None  # a scenario is no episode
    res = subprocess.run(
        [sys.executable, "-m", "coplanner_viz", "run", "--split", "val", "--scene", "merge:3", "--headless"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and res.stderr.strip().splitlines() == [
        "error: --scene merge:3: seed 3 belongs to split train, not val"
    ]


def test_viewer_url_at_a_tick():
    from coplanner_viz.viewer import Viewer, url_at

    grpc = "rerun+http://127.0.0.1:9876/proxy"
    web = Viewer(None, grpc, "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy", web=True)
    assert url_at(web, "tick", 108) == (  # the web viewer ignores #when= (tests/test_viz_browser.py): the tick to set
        "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy "
        "(it opens at the end: set tick 108 in the time panel's box, bottom right)"
    )
    assert url_at(Viewer(None, grpc, grpc, web=False), "tick", 5) == grpc + "#when=tick@5"


def test_benchmark_ticks_cut_every_episode_and_replay_the_same_length(tmp_path):
    """`benchmark --ticks N` runs N ticks, records N in the episode's spec (so `run EPISODE` replays N ticks to
    the same CLS), and a resume reuses an episode only for the same --ticks."""
    out = tmp_path / "bench"
    common = ("benchmark", "--split", "curated", "--limit", "1", "--planners", "idm", "--modes", "nr")
    common += ("--workers", "1", "--out", str(out))

    def bench(*extra):
        return subprocess.run(
            [sys.executable, "-m", "coplanner_viz", *common, *extra], cwd=REPO, capture_output=True, text=True
        )

    first = bench("--ticks", "15")
    assert first.returncode == 0, first.stderr
    (path,) = (out / "episodes").glob("*.json")
    res = json.loads(path.read_text())
    assert res["ticks"] == 15 and res["episode"]["ticks"] == 15
    score, obs, rrd, spec = _replay(path, tmp_path)
    assert spec.ticks == 15 and abs(score - res["score"]) < 1e-9
    assert read_rrd(rrd).at(E.SERIES_SPEED, "Scalars:scalars").keys() == set(range(15))
    same = bench("--ticks", "15", "--resume")
    assert "resume: 1 episodes reused" in same.stdout, same.stdout + same.stderr
    whole = bench("--resume")  # the whole log is another episode
    assert whole.returncode == 0 and "resume: 0 episodes reused" in whole.stdout
    assert json.loads(path.read_text())["ticks"] > 15
    bad = bench("--ticks", "0")
    assert bad.returncode == 2 and bad.stderr.strip() == "error: --ticks: must be >= 1, got 0"
