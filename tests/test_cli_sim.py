"""`simulate` and `benchmark` commands end to end (small runs)."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "coplanner_viz", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


def test_simulate_json_schema():
    proc = _run("simulate", "scenarios/lead_brake.json", "--planner", "idm", "--mode", "r", "--ticks", "20", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert set(out) == {"scenario", "planner", "mode", "score", "metrics", "ticks", "wall_s", "planner_ms_median"}
    assert out["planner"] == "idm" and out["mode"] == "r" and out["ticks"] == 20
    assert out["wall_s"] > 0 and 0 < out["planner_ms_median"] < 1e3 * out["wall_s"]
    assert proc.stderr == ""  # --json: no progress bar
    assert 0.0 <= out["score"] <= 1.0
    assert set(out["metrics"]) >= {"no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_comfortable"}


@pytest.mark.parametrize(
    "args,text",
    [
        (["simulate", "scenarios/merge.json", "--planner", "nope"], "planner: unknown name 'nope'"),
        (["simulate", "scenarios/merge.json", "--mode", "x"], "--mode: unknown value 'x'"),
        (
            ["simulate", "scenarios/merge.json", "--planner", "coplanner", "--K", "0"],
            "K: 0 is outside its valid range 1..16",
        ),
        (
            ["simulate", "scenarios/merge.json", "--planner", "coplanner", "--tb", "9"],
            "tb: 9.0 is outside its valid range",
        ),
        (["simulate", "scenarios/merge.json", "--planner", "coplanner", "--strategy", "zig"], "strategy: 'zig'"),
        (["simulate", "missing.json"], "missing.json: file not found"),
        (["benchmark", "--split", "nowhere"], "--split: 'nowhere' is neither"),
        (["benchmark", "--split", "train"], "--split train: give --limit or --per-family"),
        (
            ["simulate", "scenarios/merge.json", "--planner", "coplanner-refine", "--refine-observed-weight", "2"],
            "refine_observed_weight: 2.0 is outside its valid range 0..1",
        ),
        (
            ["simulate", "scenarios/merge.json", "--planner", "coplanner", "--guidance", "20"],
            "guidance: 20.0 is outside its valid range 0..10",
        ),
        (["evaluate-model", "--guidance", "-1", "--scenes", "2"], "--guidance: -1 is outside its valid range 0..10"),
        (["evaluate-model", "--families", "merge,roundabout"], "--families: 'roundabout' is not a family (allowed: "),
        (["evaluate-model", "--families", ","], "--families: empty is not a family"),
        (["evaluate-model", "--scenes", "0"], "--scenes: 0 (at least 1)"),
        (["train", "--target", "mixture", "--scenes", "2"], "--target: 'mixture' needs --outcomes both"),
        (["train", "--decision-weight", "-1", "--scenes", "2"], "--decision-weight: -1.0 is negative"),
        (["train", "--decision-weight", "2", "--scenes", "2"], "--decision-weight: needs --target mixture"),
        (["train", "--ego-perturb", "1.5", "--scenes", "2"], "--ego-perturb: 1.5 is not a share in [0, 1]"),
        (["train", "--family-weights", "roundabout=2", "--scenes", "2"], "--family-weights: 'roundabout' is not a"),
        (["train", "--family-weights", "cut_in=0", "--scenes", "2"], "--family-weights: 'cut_in=0' needs a positive"),
        (["train", "--family-weights", "cut_in", "--scenes", "2"], "--family-weights: 'cut_in' needs a positive"),
        (["train", "--family-weights", "merge=2,merge=3", "--scenes", "2"], "--family-weights: 'merge' is named twice"),
        (["train", "--visible-weights", "narrow=4", "--scenes", "2"], "--visible-weights: 'narrow' is not a family"),
        (
            ["train", "--visible-weights", "narrow_passing=4", "--scenes", "2"],
            "--visible-weights: needs --outcomes both",
        ),
        (["train", "--extra-scenes", "narrow=40", "--scenes", "2"], "--extra-scenes: 'narrow' is not a family"),
        (["train", "--extra-scenes", "merge=0", "--scenes", "2"], "--extra-scenes: 'merge=0' needs a positive whole"),
        (["train", "--extra-scenes", "merge=2.5", "--scenes", "2"], "--extra-scenes: 'merge=2.5' needs a positive"),
        (["train", "--extra-scenes", "merge=2,merge=3", "--scenes", "2"], "--extra-scenes: 'merge' is named twice"),
        (["train", "--extra-scenes", "merge=2", "--scenes", "2"], "--extra-pairs visible: needs --outcomes both"),
        (
            ["evaluate-model", "--checkpoint", "nowhere", "--scenes", "2"],
            "G_shared.safetensors: checkpoint file not found",
        ),
    ],
)
def test_user_errors_are_one_line(args, text):
    proc = _run(*args)
    assert proc.returncode == 2
    assert text in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


def test_benchmark_writes_tables(tmp_path):
    out = tmp_path / "bench"
    proc = _run(
        "benchmark",
        "--split",
        "curated",
        "--limit",
        "2",
        "--planners",
        "expert,constant-velocity",
        "--modes",
        "nr",
        "--workers",
        "1",
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr + proc.stdout
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 4
    assert {r["planner"] for r in rows} == {"expert", "constant-velocity"}
    table = (out / "table.md").read_text()
    assert "| expert | NR |" in table and "| constant-velocity | NR |" in table
    assert "| NR | expert - constant-velocity |" in table and "/ 2 |" in table  # the paired difference
    assert "Command: `python -m coplanner_viz benchmark --split curated" in table
    assert {"cls_lo", "cls_hi", "weights"} <= set(rows[0])
    assert json.loads((out / "summary.json").read_text())["command"].startswith("python -m coplanner_viz")
    assert len(list((out / "episodes").glob("*.json"))) == 4
    expert = [float(r["score"]) for r in rows if r["planner"] == "expert"]
    assert min(expert) >= 0.9
    assert (out / "plot.png").stat().st_size > 1000


def test_benchmark_resume_reuses_matching_episodes_only(tmp_path):
    out = tmp_path / "bench"
    common = ("benchmark", "--split", "curated", "--limit", "2", "--modes", "nr", "--workers", "1", "--out", str(out))
    first = _run(*common, "--planners", "expert")
    assert first.returncode == 0, first.stderr
    before = {p.name: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.json")}
    assert len(before) == 2
    # add a planner; a variant with other knobs under an existing label must not be reused either
    second = _run(*common, "--planners", "expert,constant-velocity", "--resume")
    assert second.returncode == 0, second.stderr
    assert "resume: 2 episodes reused" in second.stdout and "2 to run" in second.stdout
    after = {p.name: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.json")}
    assert all(after[n] == t for n, t in before.items())  # the expert's episodes were not rerun
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 4 and {r["planner"] for r in rows} == {"expert", "constant-velocity"}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes_reused"] == 2 and summary["episodes_run"] == 2
    third = _run(*common, "--planners", "", "--variant", "expert=idm", "--resume")
    assert third.returncode == 0, third.stderr
    assert "resume: 0 episodes reused" in third.stdout  # same label, different planner: rerun
    # another folder's episodes under another label are reused when planner and knobs match
    other = tmp_path / "other"
    fourth = _run(*common[:-1], str(other), "--planners", "", "--variant", "cv=constant-velocity", "--reuse", str(out))
    assert fourth.returncode == 0, fourth.stderr
    assert "resume: 2 episodes reused" in fourth.stdout and "0 to run" in fourth.stdout
    assert {r["planner"] for r in csv.DictReader(open(other / "results.csv"))} == {"cv"}


def test_benchmark_resume_reruns_episodes_of_a_changed_scene(tmp_path):
    """The resume key holds the scene's version (a file's digest, the families' version): an edited
    scenario file is run again instead of reusing its stale episode."""
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    src = (ROOT / "scenarios" / "merge.json").read_text()
    (scenes / "merge.json").write_text(src)
    out = tmp_path / "bench"
    common = ("benchmark", "--split", str(scenes), "--planners", "expert", "--modes", "nr", "--workers", "1")
    first = _run(*common, "--out", str(out))
    assert first.returncode == 0, first.stderr
    episode = json.loads(next((out / "episodes").glob("*.json")).read_text())
    assert episode["scene_version"].startswith("sha1:")
    same = _run(*common, "--out", str(out), "--resume")
    assert "resume: 1 episodes reused" in same.stdout and "0 to run" in same.stdout
    (scenes / "merge.json").write_text(src.replace('"description":"On-ramp', '"description":"Edited on-ramp', 1))
    changed = _run(*common, "--out", str(out), "--resume")
    assert changed.returncode == 0, changed.stderr
    assert "resume: 0 episodes reused" in changed.stdout and "1 to run" in changed.stdout


def test_benchmark_ray_backend_matches_pool(tmp_path):
    """`--backend ray` on a local Ray instance gives the same episodes as the process pool."""
    pytest.importorskip("ray", reason='ray is optional (pip install -e ".[ray]")')
    common = ("benchmark", "--split", "curated", "--limit", "2", "--planners", "idm", "--modes", "nr")
    pool = _run(*common, "--workers", "1", "--out", str(tmp_path / "pool"))
    ray = _run(*common, "--backend", "ray", "--out", str(tmp_path / "ray"))
    assert pool.returncode == 0, pool.stderr
    assert ray.returncode == 0, ray.stderr
    assert "episodes (ray)" in ray.stderr

    def scores(folder):
        return {
            (r["scenario"], r["mode"]): float(r["score"])
            for r in csv.DictReader(open(tmp_path / folder / "results.csv"))
        }

    assert len(scores("pool")) == 2
    assert scores("ray") == scores("pool")


def test_benchmark_runs_the_longest_episodes_first():
    from coplanner_viz.benchmark import Job, order_jobs

    jobs = [
        Job(f"s{i}", planner, mode, knobs, label)
        for planner, knobs, label in (
            ("expert", (), "expert"),
            ("coplanner", (("refine", True),), "direct"),
            ("idm", (), "idm"),
            ("coplanner-refine", (), "coplanner-refine"),
            ("coplanner", (), "coplanner"),
        )
        for mode in ("nr", "r")
        for i in range(2)
    ]
    ordered = order_jobs(jobs)
    assert sorted(ordered, key=repr) == sorted(jobs, key=repr)  # same jobs
    labels = [j.label for j in ordered]
    # coplanner with the refine knob costs what coplanner-refine costs: the two lead, in input order
    assert labels == ["direct"] * 4 + ["coplanner-refine"] * 4 + ["coplanner"] * 4 + ["idm"] * 4 + ["expert"] * 4
    assert [j.item + j.mode for j in ordered[:4]] == ["s0nr", "s1nr", "s0r", "s1r"]  # stable within a planner


def test_benchmark_reuse_names_weights_by_digest_not_by_folder(tmp_path):
    """Episodes of a model planner are reused for the same weights read from another folder (a candidate
    copied to core/checkpoints) and rerun for other weights, whatever the folder is called."""
    from coplanner_viz.benchmark import Job, _weights, load_done, scene_version

    def checkpoint(name, payload):
        folder = tmp_path / name
        folder.mkdir()
        for model in ("G_shared", "G_full"):
            (folder / f"{model}.safetensors").write_bytes(payload + model.encode())
        return str(folder)

    first, copy, other = checkpoint("a", b"w1"), checkpoint("b", b"w1"), checkpoint("c", b"w2")
    item = "merge:1000000"
    recorded = Job(item, "coplanner", "r", (("checkpoint", first),), "coplanner")
    episodes = tmp_path / "run" / "episodes"
    episodes.mkdir(parents=True)
    episode = {
        "mode": "r",
        "item": item,
        "planner": "coplanner",
        "base_planner": "coplanner",
        "knobs": {"checkpoint": first},
        "weights": _weights(recorded),
        "scene_version": scene_version(item),
        "score": 0.5,
    }
    (episodes / "coplanner__r__merge-1000000.json").write_text(json.dumps(episode))
    jobs = [
        Job(item, "coplanner", "r", (("checkpoint", copy),), "same-weights"),
        Job(item, "coplanner", "r", (("checkpoint", other),), "other-weights"),
        Job(item, "coplanner", "r", (("checkpoint", copy), ("strategy", "regular")), "other-knobs"),
    ]
    reused, todo = load_done([tmp_path / "run"], jobs)
    assert [r["planner"] for r in reused] == ["same-weights"] and reused[0]["score"] == 0.5
    assert [j.label for j in todo] == ["other-weights", "other-knobs"]
