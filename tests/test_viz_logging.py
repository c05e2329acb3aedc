"""Visual debugger logging: entities on the right timelines, TickRecord logging, interrupts, bad input.

Recordings are read back with ``rr.chunk.RrdReader`` (no viewer). Helpers here (``read_rrd``,
``checkpoint`` fixture) are shared by the other tests/test_viz_*.py files.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from coplanner_viz import entities as E
from coplanner_viz.logging import RerunObserver, log_tick_record, make_recording, set_tick
from coplanner_viz.report import decision_line, scores_markdown
from core.records import TickRecord
from core.scenario import save_scene
from core.simulator import SimConfig, SimObserver, Simulation
from tests.scene_builders import straight_road_scene

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "core" / "checkpoints"


# ------------------------------------------------------------------ shared helpers
class Recording:
    """Rows of a .rrd by entity: each row a dict of timeline values and decoded columns."""

    def __init__(self, path: Path):
        self.rows: dict[str, list[dict]] = {}
        self.static: dict[str, list[dict]] = {}
        self.timelines: dict[str, set[str]] = {}
        for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
            rb = chunk.to_record_batch()
            cols = [c.cast(pa.int64()) if pa.types.is_temporal(c.type) else c for c in rb.columns]  # log_time, sim_time
            table = pa.RecordBatch.from_arrays(cols, names=rb.schema.names).to_pylist()
            target = self.static if chunk.is_static else self.rows
            target.setdefault(chunk.entity_path, []).extend(table)
            if not chunk.is_static:
                self.timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)

    @property
    def entities(self) -> set[str]:
        return set(self.rows) | set(self.static)

    def at(self, entity: str, column: str, timeline: str = E.TL_TICK) -> dict[int, list]:
        """timeline value -> column value of the last row with that column (latest at each time)."""
        out = {}
        for r in sorted(self.rows.get("/" + entity, []), key=lambda r: r.get(timeline) or 0):
            if r.get(column) is not None and r.get(timeline) is not None:
                out[r[timeline]] = r[column]
        return out


def read_rrd(path: Path) -> Recording:
    return Recording(Path(path))


def strips(value) -> list[np.ndarray]:
    return [np.array([[p["x"], p["y"]] if isinstance(p, dict) else p for p in s], float) for s in value]


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory) -> str:
    """The shipped generator checkpoint, or an untrained one (same architecture) while it has not landed."""
    if (SHIPPED / "G_shared.safetensors").is_file() and (SHIPPED / "G_full.safetensors").is_file():
        return str(SHIPPED)
    import torch

    from core.model import build_model
    from core.train import export_checkpoint

    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("ckpt")
    export_checkpoint(out, {n: build_model(n) for n in ("G_shared", "G_full")}, {"note": "untrained test checkpoint"})
    return str(out)


@pytest.fixture(autouse=True)
def _rerun_config(tmp_path_factory, monkeypatch):
    cfg = tmp_path_factory.getbasetemp() / "xdg"
    monkeypatch.setenv("XDG_CONFIG_HOME", str(cfg))
    monkeypatch.setenv("XDG_DATA_HOME", str(cfg))


def small_scene(name: str = "straight"):
    return straight_road_scene(agents=(("a1", 30.0, 0.0, 6.0), ("a2", 10.0, 3.6, 12.0)), name=name)


def saved_recording(path: Path, name: str = "test") -> rr.RecordingStream:
    rec = make_recording(name)
    rec.save(str(path))
    return rec


# ------------------------------------------------------------------ tests
def test_every_path_constant_is_in_the_documented_table():
    doc = E.__doc__
    paths = [v for k, v in vars(E).items() if k.isupper() and isinstance(v, str) and "/" in v]
    assert len(paths) > 20
    for p in paths:
        assert p in doc or p.rsplit("/", 1)[0] in doc, p
    assert len(set(paths)) == len(paths)


def test_idm_run_logs_map_static_and_world_per_tick(tmp_path):
    path = tmp_path / "idm.rrd"
    rec = saved_recording(path)
    from core.planners import make_planner

    sim = Simulation(
        small_scene(), make_planner("idm"), SimConfig(ticks=5), observers=[RerunObserver(rec, metrics=False)]
    )
    sim.run()
    rec.disconnect()
    r = read_rrd(path)
    for p in (E.MAP_LANES, E.MAP_BOUNDARIES, E.MAP_ROUTE, E.INFO):
        assert "/" + p in r.static, p
        assert "/" + p not in r.rows, f"{p} must be static only"
    for p in (E.AGENTS, E.EGO_BOX, E.EGO_DRIVEN, E.PLAN, E.DECISIONS):
        assert {E.TL_TICK, E.TL_SIM_TIME} <= r.timelines["/" + p], p
    agents = r.at(E.AGENTS, "LineStrips2D:strips")
    assert sorted(agents) == [0, 1, 2, 3, 4]
    assert all(len(v) == 2 for v in agents.values())  # two agents, one closed box each
    labels = r.at(E.AGENT_LABELS, "Points2D:labels")  # light labels apart from the boxes; hover: the full id
    assert set(labels[0]) == {"a1", "a2"} and set(r.at(E.AGENTS, "id")[0]) == {"a1", "a2"}
    box = strips(agents[0])[0]
    assert len(box) == 7 and np.allclose(box[0], box[5])  # closed outline through the front-centre
    driven = {t: len(strips(v)[0]) for t, v in r.at(E.EGO_DRIVEN, "LineStrips2D:strips").items()}
    assert driven[4] == 5  # frames 0..4
    plans = r.at(E.PLAN, "LineStrips2D:strips")
    assert len(strips(plans[0])[0]) == 81


def _fake_record(K: int, N: int, A: int = 3, emergency: bool = False) -> TickRecord:
    rng = np.random.default_rng(0)
    anchors = rng.normal(size=(K, A, 41, 3)).cumsum(2)
    branches = np.concatenate([np.repeat(anchors[:, None], N, 1), rng.normal(size=(K, N, A, 40, 3))], 3)
    agg = rng.uniform(size=(K, N))
    return TickRecord(
        config={"K": K, "N": N, "tb": 4.0, "steps": 2, "strategy": "pivot", "aggregator": "mean"},
        agent_ids=("ego", "a", ""),
        anchors=anchors,
        prefilter=None,
        kept=np.ones(K, bool),
        branches=branches,
        candidates=np.zeros((K, N, 81, 11)) + branches[:, :, 0, :, :1],
        scores=(),
        aggregate=agg,
        chosen=None if emergency else (0, 0),
        plan=branches[0, 0, 0],
        emergency_brake=emergency,
        reason="no anchor passed the pre-filter" if emergency else "",
    )


def test_fewer_anchors_clear_stale_branch_entities_and_padding_is_dropped(tmp_path):
    path = tmp_path / "fake.rrd"
    rec = saved_recording(path)
    set_tick(rec, 0)
    log_tick_record(rec, 0, _fake_record(3, 2), denoise=False)
    set_tick(rec, 1)
    log_tick_record(rec, 1, _fake_record(1, 2, emergency=True), denoise=False, clear_up_to=3)
    rec.disconnect()
    r = read_rrd(path)
    assert len(r.at(E.ANCHORS, "LineStrips2D:strips")[0]) == 3 * 2  # the empty-id padding slot is not drawn
    assert len(r.at(E.branch_path(0), "LineStrips2D:strips")[1]) == 2 * 2
    for k in (1, 2):
        ticks = [row.get(E.TL_TICK) for row in r.rows["/" + E.branch_path(k)]]
        assert ticks.count(1) == 1 and ticks.count(0) == 1  # logged at tick 0, cleared at tick 1
        assert r.at(E.branch_path(k), "LineStrips2D:strips").keys() == {0}
    texts = r.at(E.DECISIONS, "TextLog:text")
    assert texts[0][0].startswith("tick 0: kept anchors 0,1,2; chose group 0 candidate 0")
    assert "EMERGENCY BRAKE: no anchor passed the pre-filter" in texts[1][0]
    assert r.at(E.DECISIONS, "TextLog:level")[1] == ["WARN"]


def _fake_refine(chosen: int = 2, observed: bool = True):
    """A RefineResult of 3 candidates (plan, a slower variant, a centreline proposal) against E = 2 futures."""
    from dataclasses import fields as dc_fields

    from core.refine import RefineResult
    from core.scorer import ScoreResult

    def scores(total: np.ndarray) -> ScoreResult:
        arrays = {
            f.name: np.zeros(total.shape) for f in dc_fields(ScoreResult) if f.name not in ("comfort_checks", "window")
        }
        return ScoreResult(**{**arrays, "total": total})

    t = np.arange(41) * 0.1
    xy = np.stack([np.stack([8.0 * t, np.full_like(t, dy)], -1) for dy in (0.0, 0.5, 1.0)])  # (3, 41, 2)
    poses = np.concatenate([xy, np.zeros((3, 41, 1))], -1)
    states = np.concatenate([poses, np.zeros((3, 41, 8))], -1)  # (C, T + 1, STATE_DIM)
    futures = np.array([[0.8, 0.88], [0.5, 0.7], [0.9, 0.92]])  # (C, E)
    return RefineResult(
        plan=poses[chosen],
        candidates=poses,
        states=states,
        scores=scores(futures),
        aggregate=np.array([0.84, 0.6, 0.91]),
        chosen=chosen,
        labels=("plan", "offset +0.0 m, 0.4 x limit", "centerline offset +1 m, 0.6 x limit"),
        observed_scores=scores(np.array([0.7, 0.4, 0.95])) if observed else None,
    )


def test_refine_candidates_are_one_entity_with_the_winner_highlighted_and_cleared_later(tmp_path):
    from dataclasses import replace

    path = tmp_path / "refine.rrd"
    rec = saved_recording(path)
    set_tick(rec, 0)
    log_tick_record(rec, 0, replace(_fake_record(2, 2), refined=_fake_refine()), denoise=False)
    set_tick(rec, 1)
    log_tick_record(rec, 1, replace(_fake_record(2, 2), refined=_fake_refine(chosen=0, observed=False)), denoise=False)
    set_tick(rec, 2)
    log_tick_record(rec, 2, _fake_record(2, 2), denoise=False)  # refine off
    rec.disconnect()
    r = read_rrd(path)
    assert {E.TL_TICK, E.TL_SIM_TIME} <= r.timelines["/" + E.REFINE]
    assert not any(p.startswith("/" + E.REFINE + "/") for p in r.entities)  # one batched entity
    got = r.at(E.REFINE, "LineStrips2D:strips")
    assert sorted(got) == [0, 1]
    s0 = strips(got[0])
    assert len(s0) == 3
    assert np.allclose(s0[2][:, 1], 1.0) and np.allclose(s0[2][-1, 0], 32.0)  # xy of states[2]
    colors = r.at(E.REFINE, "LineStrips2D:colors")[0]
    radii = r.at(E.REFINE, "LineStrips2D:radii")[0]
    assert colors[2] != colors[0] and colors[0] == colors[1]
    assert radii[2] > radii[0] == radii[1]
    assert r.at(E.REFINE, "LineStrips2D:labels")[0][2] == "centerline offset +1 m, 0.6 x limit"
    assert np.allclose(r.at(E.REFINE, "aggregate")[0], [0.84, 0.6, 0.91])
    assert np.allclose(r.at(E.REFINE, "observed_total")[0], [0.7, 0.4, 0.95])
    assert np.allclose(r.at(E.REFINE, "mean_total")[0], [0.84, 0.6, 0.91])
    assert r.at(E.REFINE, "chosen")[0] == [False, False, True]
    # tick 1: the plan kept -> the plan is the thick one
    assert r.at(E.REFINE, "LineStrips2D:radii")[1][0] > r.at(E.REFINE, "LineStrips2D:radii")[1][2]
    assert 1 not in r.at(E.REFINE, "observed_total")
    # tick 2 (no refine): a Clear row and no strips, so tick 1's strips do not linger
    tick2 = [row for row in r.rows["/" + E.REFINE] if row.get(E.TL_TICK) == 2]
    assert len(tick2) == 1 and tick2[0].get("LineStrips2D:strips") is None
    assert any(k.startswith("Clear:") and v is not None for k, v in tick2[0].items())
    assert r.at(E.SERIES_REFINE_IMPROVED, "Scalars:scalars") == {0: [1.0], 1: [0.0]}


def test_decision_line_and_table_name_the_refine_winner():
    from dataclasses import replace

    record = replace(_fake_record(2, 2), refined=_fake_refine())
    line = decision_line(3, record)
    assert line.startswith("tick 3: kept anchors 0,1; chose group 0 candidate 0")
    assert "refine: 'centerline offset +1 m, 0.6 x limit' (aggregate 0.91 vs plan 0.84)" in line
    md = scores_markdown(record)
    assert "**refine**: 'centerline offset +1 m, 0.6 x limit' (aggregate 0.91 vs plan 0.84)" in md
    assert "| 2 | centerline offset +1 m, 0.6 x limit | 0.91 | 0.95 | **0.910 chosen** |" in md
    assert "| 0 | plan | 0.84 | 0.70 | 0.840 |" in md
    kept = replace(_fake_record(2, 2), refined=_fake_refine(chosen=0, observed=False))
    assert "refine: kept the plan" in decision_line(0, kept)
    assert "| 0 | plan | 0.84 | **0.840 chosen** |" in scores_markdown(kept)
    assert "observed total" not in scores_markdown(kept)
    plain = _fake_record(2, 2)
    assert "refine" not in decision_line(0, plain) and "refine" not in scores_markdown(plain)


def test_decision_line_and_table_of_a_real_coplanner_tick(checkpoint):
    from core.planners import make_planner

    planner = make_planner("coplanner", K=2, N=2, steps=2, checkpoint=checkpoint)
    sim = Simulation(small_scene(), planner, SimConfig(ticks=2))
    rec: TickRecord = sim.plan().info["record"]
    md = scores_markdown(rec)
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    kept = int(np.sum(rec.kept))
    # summary (one per candidate) + pre-filter (one per anchor) + detail (candidates x futures)
    assert len(rows) == kept * 2 + 2 + kept * 2 * 2
    assert (" chosen**" in md) == (rec.chosen is not None)
    line = decision_line(0, rec)
    assert line.startswith("tick 0: kept anchors")
    if rec.chosen is not None:
        assert f"chose group {rec.chosen[0]} candidate {rec.chosen[1]}" in line


class _Interrupt(SimObserver):
    def on_state(self, sim, tick):
        if tick == 3:
            raise KeyboardInterrupt


def test_interrupted_run_leaves_a_readable_recording(tmp_path):
    from coplanner_viz.app import run_headless
    from coplanner_viz.panel import Knobs

    path = tmp_path / "interrupted.rrd"
    with pytest.raises(KeyboardInterrupt):
        run_headless(small_scene(), Knobs(planner="idm", ticks=20), path, observers=[_Interrupt()])
    rr.chunk.RrdReader(str(path)).store()  # has its footer: finalised in the finally
    r = read_rrd(path)
    assert sorted(r.at(E.EGO_BOX, "LineStrips2D:strips")) == [0, 1, 2]


def _main(argv) -> int:
    from coplanner_viz.__main__ import main

    return main([str(a) for a in argv])


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("error: ")
    return err[0]


def test_bad_scenario_paths_give_one_line_and_exit_2(tmp_path, capsys):
    assert _main(["run", tmp_path / "missing.json", "--headless"]) == 2
    assert "missing.json" in _one_error_line(capsys)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert _main([bad, "--headless"]) == 2
    assert "malformed JSON" in _one_error_line(capsys)
    assert _main(["inspect", tmp_path / "missing.json", "--headless"]) == 2
    _one_error_line(capsys)


def test_unreadable_recordings_give_one_line(tmp_path, capsys):
    assert _main(["open", tmp_path / "none.rrd"]) == 2
    assert "no such recording" in _one_error_line(capsys)
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(os.urandom(256))
    assert _main(["open", junk]) == 2
    assert "not a Rerun recording" in _one_error_line(capsys)


def test_busy_port_gives_one_line(tmp_path, capsys):
    scen = tmp_path / "straight.json"
    save_scene(small_scene(), scen)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert _main(["run", scen, "--planner", "idm", "--viewer-port", port]) == 2
        assert f"--viewer-port {port} on 127.0.0.1: already in use" in _one_error_line(capsys)
        assert _main(["run", scen, "--planner", "idm", "--panel-port", port]) == 2
        assert "--panel-port" in _one_error_line(capsys)


def test_save_must_be_an_rrd(tmp_path, capsys):
    scen = tmp_path / "straight.json"
    save_scene(small_scene(), scen)
    assert _main(["run", scen, "--planner", "idm", "--headless", "--save", tmp_path / "x.txt"]) == 2
    assert ".rrd" in _one_error_line(capsys)


def test_inspect_logs_tracks_frames_metadata_and_warnings(tmp_path, capsys):
    scen = tmp_path / "straight.json"
    save_scene(small_scene(), scen)
    out = tmp_path / "inspect.rrd"
    assert _main(["inspect", scen, "--headless", "--save", out]) == 0
    assert str(out) in capsys.readouterr().out
    r = read_rrd(out)
    assert len(r.static["/" + E.TRACKS][0]["LineStrips2D:strips"]) == 3  # ego + 2 agents
    frames = r.at(E.AGENTS, "LineStrips2D:strips", timeline=E.TL_FRAME)
    assert len(frames) == small_scene().num_frames
    assert "/" + E.VALIDATION in r.entities and "/" + E.INFO in r.static


def test_help_documents_every_option(capsys):
    with pytest.raises(SystemExit):
        _main(["run", "--help"])
    text = capsys.readouterr().out
    for opt in (
        "--planner",
        "--mode",
        "--K",
        "--N",
        "--tb",
        "--steps",
        "--strategy",
        "--aggregator",
        "--seed",
        "--ticks",
        "--host",
        "--viewer-port",
        "--web-port",
        "--panel-port",
        "--save",
        "--headless",
        "--no-denoise",
        "--denoise-stride",
    ):
        assert opt in text, opt


def test_viewer_binary_is_started_bound_to_loopback(monkeypatch):
    from coplanner_viz import viewer
    from coplanner_viz.errors import UserError

    seen = {}

    class FakeProc:
        returncode, stderr = 1, None

        def __init__(self, cmd, **kw):
            seen["cmd"] = cmd

        def poll(self):
            return 1

    monkeypatch.setattr(viewer.subprocess, "Popen", FakeProc)
    with pytest.raises(UserError, match="exited with code 1"):
        viewer.start_viewer(grpc_port=viewer.free_port(), web_port=viewer.free_port(), web=True)
    cmd = seen["cmd"]
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1" and "--serve-web" in cmd


def test_short_labels_keep_readable_ids_and_cut_uuids():
    assert E.short_label("0a1e6f0a-1817-4a98-b02e-db8c9327d151") == "0a1e6f"  # AV2 track UUID
    assert E.short_label("5c3b2e9f8a7d4c1b0e6f5a4b3c2d1e0f") == "5c3b2e"  # nuScenes token
    assert E.short_label("main_behind1") == "main_behind1" and E.short_label("cross_E0") == "cross_E0"
    assert E.short_label("a_very_long_agent_name") == "a_very_long_\u2026"


def test_thinned_strips_fast_path_lays_out_the_same_strips_as_row_by_row():
    """Branch strips: the ego's rows keep every frame, the agents' every stride-th (and the last); the all-finite
    fast path gives the row-by-row layout exactly, and a row with a NaN falls back to dropping that point."""
    from coplanner_viz.arrow import thinned_strips as _thinned_strips

    rng = np.random.default_rng(1)
    poses = rng.normal(size=(6, 9, 3))  # N x A = 2 x 3 rows, 9 frames
    agent = np.tile(np.arange(3), 2)
    use = np.array([True, True, False, True, True, True])
    strips, rows = _thinned_strips(poses, use, agent, 4)
    assert rows.tolist() == [0, 1, 3, 4, 5]
    want = [poses[0, :, :2], poses[1, [0, 4, 8], :2], poses[3, :, :2], poses[4, [0, 4, 8], :2], poses[5, [0, 4, 8], :2]]
    got = [np.array(s.values.to_pylist()) for s in strips]  # one arrow list per strip
    assert len(got) == 5
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w.astype(np.float32))
    poses[4, 4, 0] = np.nan  # row 4 loses frame 4 only
    strips, rows = _thinned_strips(poses, use, agent, 4)
    assert rows.tolist() == [0, 1, 3, 4, 5]
    np.testing.assert_array_equal(np.array(strips[3].values.to_pylist()), poses[4, [0, 8], :2].astype(np.float32))


def test_prebuilt_arrow_components_equal_rerun_s_own():
    """``scalar`` and ``packed`` skip Rerun's converters; the arrow values must be the ones Rerun builds."""
    from coplanner_viz.arrow import any_values, batches, packed, scalar, strips_array, strips_batch

    for v in (0.0, -0.0, 1.5, -3.25e-7, np.inf, 1e300):
        (ours,) = scalar(v)
        (theirs,) = rr.Scalars(v).as_component_batches()
        assert ours.component_descriptor() == theirs.component_descriptor()
        assert ours.as_arrow_array().equals(theirs.as_arrow_array())
    assert np.isnan(scalar(np.nan)[0].as_arrow_array().to_numpy()).all()
    assert packed((1, 2, 3, 4))[0] == 0x01020304 and packed((255, 0, 128))[0] == 0xFF0080FF  # by hand
    strips = [np.array([[0.0, 1.0], [2.0, 3.5]]), np.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])]
    style = {"colors": np.array([[1, 2, 3, 4], [5, 6, 7, 8]], np.uint8), "radii": [0.1, 0.2], "draw_order": 3}
    hover = {"anchor": np.arange(2), "agent": ["ego", "car"]}
    theirs = [*rr.LineStrips2D(strips, **style).as_component_batches(), *rr.AnyValues(**hover).as_component_batches()]
    points = np.concatenate(strips)
    ours = [
        strips_batch(strips_array(points, [2, 3])),
        *batches(rr.LineStrips2D.from_fields(**style), rr.AnyValues(**hover)),
    ]
    assert [b.component_descriptor() for b in ours] == [b.component_descriptor() for b in theirs]
    assert all(a.as_arrow_array().equals(b.as_arrow_array()) for a, b in zip(ours, theirs))
    fields = {"speed": np.array([1.5, 0.0]), "accel": [-2.0], "heading": [float(np.pi)]}
    theirs, ours = rr.AnyValues(**fields).as_component_batches(), any_values(**fields)
    assert [b.component_descriptor() for b in ours] == [b.component_descriptor() for b in theirs]
    assert all(a.as_arrow_array().equals(b.as_arrow_array()) for a, b in zip(ours, theirs))
    for c in (E.COLOR_EGO, E.COLOR_DRIVEN, E.COLOR_PLAN, (9, 8, 7)):
        assert rr.components.ColorBatch(packed(c)).as_arrow_array().equals(rr.components.ColorBatch(c).as_arrow_array())


def test_score_table_rows_and_group_means_by_hand():
    """The candidate x future rows format every sub-score as %.2f (half-even on the binary value, nan kept) and
    the group means are the plain means over the futures."""
    from dataclasses import replace

    from coplanner_viz.report import SCORE_COLUMNS, group_sub_scores

    C, M = 2, 2
    vals = {c: np.full((C, M), 0.5) for c in SCORE_COLUMNS}
    vals["total"] = np.array([[0.125, 0.375], [np.nan, 1.0]])  # 0.125 -> "0.12", 0.375 -> "0.38" (exact binaries)
    vals["progress"] = np.array([[-0.0, 0.004], [0.996, 0.2]])
    hits = {"collision_step": np.array([[-1, 3], [-1, -1]]), "collision_agent": np.array([["", "car7"], ["", ""]])}
    res = SimpleNamespace(as_dict=lambda: {**vals, **hits})  # what the table reads of a ScoreResult
    record = replace(_fake_record(1, 2), scores=(res,), aggregate=np.array([[0.25, 0.5]]))
    md = scores_markdown(record).splitlines()
    assert "| 0 | 0 | 0 | 0.50 | 0.50 | 0.50 | -0.00 | 0.50 | 0.50 | 0.12 |  |" in md
    assert "| 0 | 0 | 1 | 0.50 | 0.50 | 0.50 | 0.00 | 0.50 | 0.50 | 0.38 | car7 @ 0.3 s |" in md
    assert "| 0 | 1 | 0 | 0.50 | 0.50 | 0.50 | 1.00 | 0.50 | 0.50 | nan |  |" in md
    assert "| 0 | 0 | 0.12 | 0.38 | **0.250 chosen** |" in md and "| 0 | 1 | nan | 1.00 | 0.500 |" in md
    means = group_sub_scores(record)
    assert means[(0, 0)]["total"] == 0.25 and means[(0, 0)]["progress"] == 0.002 and np.isnan(means[(0, 1)]["total"])
    assert means[(0, 1)]["progress"] == (0.996 + 0.2) / 2 and set(means) == {(0, 0), (0, 1)}


def test_row_points_lays_out_the_ego_then_its_agents_and_flags_non_finite_steps():
    from coplanner_viz.arrow import row_points

    rng = np.random.default_rng(2)
    xy = rng.normal(size=(3, 2, 4, 6, 2)).astype(np.float32)  # S steps, B samples, R rows, F frames
    xy[1, 1, 2, 5, 0] = np.nan  # step 1: a frame the agents keep
    xy[2, 0, 0, 1, 1] = np.inf  # step 2: a frame only the agents keep, on the ego's row: not laid out
    first, rest = np.array([0, 2, 5]), np.array([1, 5])
    out, ok = row_points(xy, first, rest)
    want = np.concatenate([xy[:, :, 0][:, :, first], xy[:, :, 1:][:, :, :, rest].reshape(3, 2, -1, 2)], 2)
    np.testing.assert_array_equal(out, want)
    assert ok.tolist() == [True, False, True] and out.dtype == np.float32
