"""The viser panel without a browser: setting handle values runs the callbacks synchronously."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import viser

from coplanner_viz import entities as E
from coplanner_viz.app import recording_factory, run_path
from coplanner_viz.panel import Knobs, Panel, Session
from coplanner_viz.viewer import free_port
from core.planners import make_planner
from core.scenario import load_scene, save_scene
from tests.test_viz_logging import checkpoint, read_rrd, small_scene  # noqa: F401


@pytest.fixture
def server():
    srv = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    yield srv
    srv.stop()


@pytest.fixture
def folder(tmp_path) -> Path:
    save_scene(small_scene("straight"), tmp_path / "straight.json")
    save_scene(small_scene("other"), tmp_path / "other.json")
    return tmp_path


def _panel(server, folder, knobs: Knobs, planner_factory=make_planner):
    save = folder / "runs" / "panel.rrd"
    save.parent.mkdir()
    session = Session(
        load_scene(folder / "straight.json"),
        knobs,
        recording_factory(None, save, knobs.ticks),
        make_planner=planner_factory,
    )
    panel = Panel(
        server,
        session,
        scenarios=sorted(folder.glob("*.json")),
        load_scene=load_scene,
        current=folder / "straight.json",
    )
    return panel, session, save


def test_binds_loopback_only(server):
    assert server.get_host() == "127.0.0.1"


def test_buttons_step_replan_run_and_reset(server, folder):
    panel, session, save = _panel(server, folder, Knobs(planner="idm", ticks=6))
    panel.gui_step.value = True
    panel.wait(30)
    assert session.sim.tick == 1
    panel.gui_replan.value = True
    panel.wait(30)
    assert session.sim.tick == 1 and session.last.obs.tick == 1
    panel.gui_run.value = True
    panel.wait(60)
    assert session.sim.done and session.sim.tick == 6
    assert "(done)" in panel.gui_status.content
    panel.gui_reset.value = True
    panel.wait(30)
    assert session.sim.tick == 0 and len(session.runs) == 2
    panel.close()
    session.close()
    first = read_rrd(save)
    assert sorted(first.at(E.EGO_BOX, "LineStrips2D:strips")) == list(range(6))
    assert run_path(save, 1).exists()


def test_new_knobs_start_a_separately_named_run(server, folder, checkpoint):  # noqa: F811
    knobs = Knobs(K=2, N=2, steps=2, ticks=3, checkpoint=checkpoint)
    panel, session, save = _panel(server, folder, knobs)
    first = session.name
    assert first == "straight · pivot K2 N2 seed0 S2"
    panel.gui_step.value = True
    panel.wait(60)
    panel.gui_strategy.value = "direct assignment"
    panel.gui_K.value = 3
    assert panel.pending and "reset" in panel.gui_status.content
    assert session.knobs.strategy == "pivot"  # pending until reset
    panel.gui_reset.value = True
    panel.wait(60)
    assert session.name == "straight · direct K3 N2 seed0 S2" and session.runs == [first, session.name]
    panel.gui_step.value = True
    panel.wait(60)
    rec = session.last.plan.info["record"]
    assert rec.config["strategy"] == "direct" and rec.anchors.shape[0] == 3
    # the panel's own 3D view shows this tick's anchors and one segment set per anchor's branches
    assert sorted(panel._branch_handles) == [0, 1, 2]
    panel.close()
    session.close()
    assert "direct K3" in str(read_rrd(run_path(save, 1)).static["/__properties"])


def test_switching_scenario_loads_it(server, folder):
    panel, session, _ = _panel(server, folder, Knobs(planner="idm", ticks=3))
    panel.gui_scenario.value = "other"
    panel.wait(30)
    assert session.scene.name == "other" and session.name == "other · idm nr"
    panel.close()
    session.close()


class _Slow:
    """A planner that waits for a go signal: lets the test see the panel while the worker is busy."""

    name = "slow"

    def __init__(self, go: threading.Event):
        self.inner, self.go = make_planner("idm"), go

    def reset(self, scene):
        self.inner.reset(scene)

    def plan(self, obs):
        self.go.wait(20)
        return self.inner.plan(obs)


def test_buttons_are_disabled_while_planning_and_the_event_loop_stays_free(server, folder):
    go = threading.Event()
    panel, session, _ = _panel(server, folder, Knobs(planner="idm", ticks=3), planner_factory=lambda *a, **k: _Slow(go))
    panel.gui_step.value = True  # returns at once: planning runs on the worker thread
    assert panel.busy and all(b.disabled for b in panel.buttons)
    panel.gui_step.value = True  # ignored while busy
    go.set()
    panel.wait(30)
    assert not panel.busy and not any(b.disabled for b in panel.buttons)
    assert session.sim.tick == 1
    panel.close()
    session.close()


def test_polyline_segments_shape():
    from coplanner_viz.panel import polyline_segments

    seg = polyline_segments([np.zeros((5, 2)), np.ones((3, 2))], z=0.5)
    assert seg.shape == (4 + 2, 2, 3) and np.all(seg[..., 2] == 0.5)


def _recording_factory(built: list):
    """make_planner that remembers every planner it built (the reset's planner is built[-1])."""

    def factory(name, **kw):
        built.append(make_planner(name, **kw))
        return built[-1]

    return factory


def test_refine_checkbox_switches_coplanner_and_coplanner_refine(server, folder, checkpoint):  # noqa: F811
    built = []
    knobs = Knobs(K=2, N=2, steps=2, ticks=3, checkpoint=checkpoint)
    panel, session, _ = _panel(server, folder, knobs, planner_factory=_recording_factory(built))
    assert built[-1].cfg.refine is False and built[-1].name == "coplanner"
    assert panel.gui_refine.value is False and not panel.gui_refine.disabled
    assert panel.gui_refine_centerline.disabled and panel.gui_refine_observed.disabled
    assert "refine **off**" in panel.gui_status.content and not panel.pending

    panel.gui_refine.value = True
    assert panel.knobs().planner == "coplanner-refine" and panel.knobs().refine
    assert panel.pending and session.knobs.planner == "coplanner"  # pending until reset
    assert not panel.gui_refine_centerline.disabled and not panel.gui_refine_observed.disabled
    assert "after reset: on" in panel.gui_status.content
    panel.gui_refine_centerline.value = False
    assert panel.knobs().refine_centerline is False and panel.knobs().refine_observed is True

    # refine off again: the sub-knobs no longer count, nothing is pending
    panel.gui_refine.value = False
    assert panel.knobs() == session.knobs and not panel.pending
    assert panel.gui_refine_centerline.disabled

    panel.gui_refine.value = True
    panel.gui_reset.value = True
    panel.wait(60)
    cfg = session.sim.planner.cfg
    assert session.sim.planner is built[-1] and session.sim.planner.name == "coplanner-refine"
    assert cfg.refine is True and cfg.refine_centerline is False and cfg.refine_observed is True
    assert session.knobs.planner == "coplanner-refine" and not panel.pending
    assert session.name == "straight · coplanner-refine pivot K2 N2 seed0 S2 no-centreline"
    assert "refine **on** (hybrid PDM: centreline proposals off, observed world on)" in panel.gui_status.content

    panel.gui_refine.value = False
    assert panel.pending and panel.knobs().planner == "coplanner"
    panel.gui_reset.value = True
    panel.wait(60)
    assert session.sim.planner.name == "coplanner" and session.sim.planner.cfg.refine is False
    assert session.name == "straight · pivot K2 N2 seed0 S2 #2" and len(built) == 3  # same name as run 1
    assert "refine **off**" in panel.gui_status.content
    panel.close()
    session.close()


def test_refine_checkboxes_start_from_the_session_knobs(server, folder, checkpoint):  # noqa: F811
    knobs = Knobs(planner="coplanner-refine", K=2, N=2, steps=2, ticks=3, refine_observed=False, checkpoint=checkpoint)
    panel, session, _ = _panel(server, folder, knobs)
    assert panel.gui_refine.value is True and panel.gui_refine_centerline.value is True
    assert panel.gui_refine_observed.value is False and not panel.gui_refine_observed.disabled
    assert panel.knobs() == knobs and not panel.pending
    cfg = session.sim.planner.cfg
    assert cfg.refine is True and cfg.refine_centerline is True and cfg.refine_observed is False
    assert "observed world off" in panel.gui_status.content
    panel.gui_refine_observed.value = True
    assert panel.pending and panel.knobs().refine_observed is True
    assert "after reset: on (hybrid PDM: centreline proposals on, observed world on)" in panel.gui_status.content
    panel.close()
    session.close()


def test_refine_checkbox_is_disabled_for_other_planners(server, folder):
    panel, session, _ = _panel(server, folder, Knobs(planner="idm", ticks=3))
    assert panel.gui_refine.disabled and panel.gui_refine.value is False
    panel.gui_refine.value = True  # a browser cannot, but even so: no effect on the knobs
    assert panel.knobs() == session.knobs and not panel.pending
    assert "refine **off**" in panel.gui_status.content
    panel.close()
    session.close()


def test_knobs_refine_switch_and_defaults():
    from core.coplanner import CoPlannerConfig

    k = Knobs()
    assert not k.refine and k.with_refine(True).planner == "coplanner-refine" and k.with_refine(True).refine
    assert k.with_refine(True).with_refine(False) == k
    assert Knobs(planner="diffusion").with_refine(True).planner == "diffusion"  # single stage: unchanged
    assert (k.refine_centerline, k.refine_observed) == (
        CoPlannerConfig.refine_centerline,
        CoPlannerConfig.refine_observed,
    )
    kw = Knobs(planner="diffusion", refine_observed=False).planner_kwargs()
    assert kw["refine_centerline"] is True and kw["refine_observed"] is False
    assert make_planner("diffusion", **Knobs(planner="diffusion").planner_kwargs()).cfg.refine is False
    assert Knobs(planner="idm").planner_kwargs() == {}


def test_knobs_continuity_reaches_the_planner_and_names_the_run():
    from core.coplanner import CoPlannerConfig

    assert Knobs().continuity is CoPlannerConfig.continuity is False
    assert "continuity" not in Knobs().planner_kwargs() and "continuity" not in Knobs().run_name("merge")
    k = Knobs(continuity=True)
    assert make_planner("coplanner", **k.planner_kwargs()).cfg.continuity is True
    assert k.run_name("merge") == "merge · pivot K3 N3 seed0 continuity"


def test_knobs_guidance_reaches_the_planner_and_names_the_run():
    from core.coplanner import CoPlannerConfig
    from core.plausibility import Guidance
    from core.strategies import guidance_of

    assert Knobs().guidance == CoPlannerConfig.guidance == 0.0
    assert guidance_of(CoPlannerConfig().sampling) is None  # off by default: the sampler of Tables I and II
    assert "guidance" not in Knobs().planner_kwargs() and "guided" not in Knobs().run_name("merge")
    k = Knobs(guidance=1.5)
    cfg = make_planner("coplanner", **k.planner_kwargs()).cfg
    assert cfg.guidance == 1.5 and guidance_of(cfg.sampling) == Guidance(strength=1.5)
    assert k.run_name("merge") == "merge · pivot K3 N3 seed0 guided1.5"


def test_replan_with_changed_knobs_is_a_what_if_beside_the_tick(server, folder, checkpoint):  # noqa: F811
    """ "re-plan this tick" with changed knobs plans the same state with them; the run itself does not change."""
    panel, session, save = _panel(server, folder, Knobs(K=2, N=2, steps=2, ticks=4, checkpoint=checkpoint))
    panel.gui_step.value = True
    panel.wait(60)
    assert session.sim.tick == 1
    own = np.asarray(session.last.plan.trajectory).copy()
    panel.gui_K.value = 3
    panel.gui_strategy.value = "direct assignment"
    panel.gui_replan.value = True
    panel.wait(60)
    assert session.sim.tick == 1 and session.knobs.K == 2 and len(session.runs) == 1  # the run is untouched
    np.testing.assert_array_equal(np.asarray(session.last.plan.trajectory), own)
    panel.gui_step.value = True  # the run goes on with its own knobs
    panel.wait(60)
    assert session.sim.tick == 2 and session.last.plan.info["record"].anchors.shape[0] == 2
    panel.close()
    session.close()
    r = read_rrd(save)
    whatif = r.at(E.WHATIF_PLAN, "LineStrips2D:strips")
    assert list(whatif) == [1]  # at the tick it was asked for, beside the tick's own plan
    assert 1 in r.at(E.PLAN, "LineStrips2D:strips")
    lines = [str(row["TextLog:text"]) for row in r.rows["/" + E.DECISIONS] if row.get(E.TL_TICK) == 1]
    assert any("WHAT-IF (K=3 strategy=direct)" in t and "chose group" in t for t in lines), lines
    assert "direct" in str(r.at(E.WHATIF_SCORES, "TextDocument:text")[1])
