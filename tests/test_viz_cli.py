"""The debugger CLI end to end: ``python -m coplanner_viz SCENARIO --headless`` with CoPlanner, read back.

Runs scenarios/merge.json (a generated straight road while that file has not landed) for a few ticks
with small knobs and checks the logged entities against the TickRecord contract.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from coplanner_viz import entities as E
from coplanner_viz.arrow import stride_index as _stride_index
from coplanner_viz.logging import DEFAULT_BRANCH_STRIDE
from core.datatypes import DT
from core.scenario import save_scene
from tests.test_viz_logging import REPO, checkpoint, read_rrd, small_scene, strips  # noqa: F401

K, N, STEPS, TICKS, TB = 2, 2, 3, 4, 3.0


@pytest.fixture(scope="module")
def scenario(tmp_path_factory) -> Path:
    merge = REPO / "scenarios" / "merge.json"
    if merge.is_file():
        return merge
    path = tmp_path_factory.mktemp("scen") / "straight.json"
    save_scene(small_scene(), path)
    return path


def _env(tmp: Path) -> dict:
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp / "xdg"), XDG_DATA_HOME=str(tmp / "xdg"), PYTHONPATH=str(REPO))
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    return env


def _cli(*args, tmp: Path, **kw) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "coplanner_viz", *map(str, args)]
    return subprocess.run(cmd, cwd=REPO, env=_env(tmp), capture_output=True, text=True, timeout=120, **kw)


@pytest.fixture(scope="module")
def recording(scenario, checkpoint, tmp_path_factory):  # noqa: F811
    tmp = tmp_path_factory.mktemp("cli")
    out = tmp / "run.rrd"
    res = _cli(
        scenario,
        "--headless",
        "--ticks",
        TICKS,
        "-K",
        K,
        "-N",
        N,
        "--steps",
        STEPS,
        "--tb",
        TB,
        "--checkpoint",
        checkpoint,
        "--save",
        out,
        tmp=tmp,
    )
    assert res.returncode == 0, res.stderr
    assert str(out) in res.stdout
    return read_rrd(out), out


def _braked(r) -> set[int]:
    """Ticks where the planner emergency-braked (no branches, candidates or full-stage denoising then)."""
    return {t for t, v in r.at(E.PLAN, "emergency_brake").items() if v[0]}


def _real_agents(r) -> int:
    """Generated agents actually drawn per anchor (the model pads with empty ids)."""
    vals = r.at(E.ANCHORS, "anchor")[0]
    return sum(1 for v in vals if v == 0)


def test_paths_exist_on_their_timelines(recording):
    r, _ = recording
    static = {E.MAP_LANES, E.MAP_BOUNDARIES, E.MAP_ROUTE, E.INFO}
    per_tick = {
        E.AGENTS,
        E.EGO_BOX,
        E.EGO_DRIVEN,
        E.PLAN,
        E.ANCHORS,
        E.SCORES_TABLE,
        E.SCORES_PREFILTER,
        E.DECISIONS,
    }
    planned = {E.CANDIDATES} | {E.plan_series_path(n) for n in E.PLAN_SUB_SCORES}  # not on emergency-brake ticks
    braked = _braked(r)
    assert len(braked) < TICKS, "every tick emergency-braked: nothing to check"
    for p in static:
        assert "/" + p in r.static, p
    meta = {"rerun.controls.RowId", "log_time", E.TL_TICK, E.TL_SIM_TIME}
    for p in per_tick | planned:
        assert {E.TL_TICK, E.TL_SIM_TIME} <= r.timelines.get("/" + p, set()), p
        col = next(c for row in r.rows["/" + p] for c in row if c not in meta and not c.startswith("Clear:"))
        first = 1 if p == E.EGO_DRIVEN else 0  # a driven path needs two frames
        expect = [t for t in range(first, TICKS) if p in per_tick or t not in braked]
        assert sorted(r.at(p, col)) == expect, p
    for stage in ("shared", "full"):
        for which in ("x_t", "x0"):
            tl = r.timelines["/" + E.denoise_path(stage, which)]
            assert {E.TL_TICK, E.TL_DENOISE_STEP, E.TL_DENOISE_GLOBAL} <= tl


def test_each_tick_has_K_anchors_and_K_x_N_branches_that_agree_up_to_tb(recording):
    r, _ = recording
    A = _real_agents(r)
    assert A >= 1
    tb_frames = int(round(TB / DT))
    anchors = r.at(E.ANCHORS, "LineStrips2D:strips")
    anchor_ids, kept = r.at(E.ANCHORS, "anchor"), r.at(E.ANCHORS, "kept")
    braked = _braked(r)
    for t in range(TICKS):
        a_strips = strips(anchors[t])
        assert len(a_strips) == K * A
        assert sorted(set(anchor_ids[t])) == list(range(K))
        assert all(s.shape == (tb_frames + 1, 2) for s in a_strips)
        if t in braked:
            assert not any(kept[t])
            continue
        for k in range(K):
            logged = r.at(E.branch_path(k), "LineStrips2D:strips")
            if not kept[t][k * A]:  # a dropped anchor has no branches
                assert t not in logged
                continue
            b_strips = strips(logged[t])
            assert len(b_strips) == N * A
            thin = _stride_index(81, DEFAULT_BRANCH_STRIDE)  # agents' futures every 0.4 s, the ego's every frame
            assert all(s.shape == ((81 if i % A == 0 else len(thin)), 2) for i, s in enumerate(b_strips))
            for n in range(N):
                for a in range(A):
                    # pivot strategy: every branch equals its anchor on [0, t_b]
                    idx = np.arange(81) if a == 0 else thin
                    upto = idx <= tb_frames
                    np.testing.assert_allclose(b_strips[n * A + a][upto], a_strips[k * A + a][idx[upto]], atol=1e-3)


def test_sub_scores_lie_in_0_1(recording):
    r, _ = recording
    for name in E.PLAN_SUB_SCORES:
        vals = [v[0] for v in r.at(E.plan_series_path(name), "Scalars:scalars").values()]
        if vals:
            assert all(0.0 <= v <= 1.0 for v in vals), name
    for col in ("total", "no_collision", "progress", "ttc", "comfort"):
        for v in r.at(E.SCORES_PREFILTER, col).values():
            assert all(0.0 <= x <= 1.0 for x in v), col
    for v in r.at(E.CANDIDATES, "mean_total").values():
        finite = [x for x in v if x == x]
        assert finite and all(0.0 <= x <= 1.0 for x in finite)
    assert "candidates x futures" in r.at(E.SCORES_TABLE, "TextDocument:text")[0][0]


def test_chosen_plan_equals_a_logged_candidate(recording):
    r, _ = recording
    plans = r.at(E.PLAN, "LineStrips2D:strips")
    braked = _braked(r)
    for t in range(TICKS):
        k, n = r.at(E.PLAN, "anchor")[t][0], r.at(E.PLAN, "branch")[t][0]
        if t in braked:
            assert k == -1
            continue
        cands = strips(r.at(E.CANDIDATES, "LineStrips2D:strips")[t])
        ak, an = r.at(E.CANDIDATES, "anchor")[t], r.at(E.CANDIDATES, "branch")[t]
        i = next(i for i in range(len(ak)) if (ak[i], an[i]) == (k, n))
        np.testing.assert_allclose(strips(plans[t])[0], cands[i], atol=1e-3)


def test_denoising_steps_per_tick_equal_the_solver_steps(recording):
    r, _ = recording
    for stage in ("shared", "full"):
        rows = r.rows["/" + E.denoise_path(stage, "x0")]
        per_tick: dict[int, list[int]] = {}
        for row in rows:
            per_tick.setdefault(row[E.TL_TICK], []).append(row[E.TL_DENOISE_STEP])
        # the full stage does not run on emergency-brake ticks (no anchor passed the pre-filter)
        expect = [t for t in range(TICKS) if stage == "shared" or t not in _braked(r)]
        assert sorted(per_tick) == expect, stage
        assert all(sorted(v) == list(range(STEPS)) for v in per_tick.values()), stage
    glob = [row[E.TL_DENOISE_GLOBAL] for s in ("shared", "full") for row in r.rows["/" + E.denoise_path(s, "x0")]]
    assert len(set(glob)) == len(glob)  # each step of each tick has its own global index
    assert sorted(glob) == list(range(len(glob)))


def test_decision_log_and_recording_name(recording):
    r, path = recording
    texts = r.at(E.DECISIONS, "TextLog:text")
    assert all(texts[t][0].startswith(f"tick {t}: kept anchors") for t in range(TICKS))
    (entry,) = rr.chunk.RrdReader(str(path)).recordings()
    assert entry.application_id == E.APP_ID
    props = str(r.static.get("/__properties", []))
    assert f"pivot K{K} N{N} seed0 tb{TB:g} S{STEPS}" in props


def test_sigint_leaves_a_readable_partial_recording(scenario, checkpoint, tmp_path):  # noqa: F811
    out = tmp_path / "sigint.rrd"
    # K = N = 2 with 4 steps: long enough that the interrupt lands mid-run (a K = N = 1, 2-step run can
    # finish before the first flush), short enough to start quickly on a loaded machine
    cmd = [sys.executable, "-m", "coplanner_viz", str(scenario), "--headless", "-K", "2", "-N", "2", "--steps", "4"]
    cmd += ["--checkpoint", checkpoint, "--save", str(out)]
    # A suite started in the background by a non-interactive shell (`cmd &`) inherits SIGINT ignored, and
    # Python then keeps it ignored; the child must get the default disposition, as from a terminal.
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        env=_env(tmp_path),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    t_end = time.monotonic() + 60
    # interrupt once the recording has a few ticks in it (~1 MB of the ~14 MB run): by size, because
    # re-parsing the growing file for ticks on every poll can lag behind a fast run
    while time.monotonic() < t_end and proc.poll() is None and (not out.exists() or out.stat().st_size < 1_000_000):
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "partial recording" in err and len(err.strip().splitlines()) == 1
    rr.chunk.RrdReader(str(out)).store()  # complete footer
    ticks = read_rrd(out).at(E.EGO_BOX, "LineStrips2D:strips")
    assert 1 <= len(ticks) < 150


def test_threads_option_defaults_to_one_and_rejects_zero():
    import argparse

    from coplanner_viz.app import add_parser

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="cmd"))
    assert parser.parse_args(["run", "scenarios/merge.json"]).threads == 1
    assert parser.parse_args(["run", "scenarios/merge.json", "--threads", "2"]).threads == 2
    with pytest.raises(SystemExit):
        parser.parse_args(["run", "scenarios/merge.json", "--threads", "0"])


def test_continuity_flag_reaches_the_knobs():
    import argparse

    from coplanner_viz.app import add_parser, run_knobs

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="cmd"))
    assert run_knobs(parser.parse_args(["run", "scenarios/merge.json"])).continuity is False
    assert run_knobs(parser.parse_args(["run", "scenarios/merge.json", "--continuity"])).continuity is True


def test_import_shows_its_stages_on_a_terminal_only(tmp_path, capsys, monkeypatch):
    """`import` (up to ~3.5 s for a nuScenes log on a busy machine) draws a stage bar on a terminal, nothing in a
    pipe; the scenario and the report are the same either way."""
    import coplanner_viz.progress as progress
    from coplanner_viz.__main__ import main
    from tests.test_importers import _write_sensor_log

    folder = _write_sensor_log(tmp_path / "log")
    assert main(["import", "av2", str(folder), "-o", str(tmp_path / "a.json")]) == 0
    piped = capsys.readouterr()
    assert piped.err == "" and "imported " in piped.out
    monkeypatch.setattr(progress, "interactive", lambda: True)
    assert main(["import", "av2", str(folder), "-o", str(tmp_path / "b.json")]) == 0
    term = capsys.readouterr()
    assert "import av2:" in term.err and "read the log" in term.err and "write the scenario" in term.err
    assert "1/2" in term.err and term.out.split("->")[0] == piped.out.split("->")[0]
    assert (tmp_path / "a.json").read_text() == (tmp_path / "b.json").read_text()
