"""The viser panel: planner knobs and run controls that drive a ``Session`` (coplanner_viz.session) and
re-log to Rerun.

``Panel`` puts a viser GUI on top of the session: knobs (one control per knob of
core.coplanner_config.KNOBS that names a panel label, with the CLI's range), scenario list, buttons, and a
3D view of the current tick (map, agents, ego, anchors, branches, plan). Planning runs on one
worker thread, never on viser's event loop; the buttons are disabled while it works.

Knob semantics: changed knobs are *pending* until "reset", which starts a new, separately named run
(a new recording in the same application id, e.g. "merge · pivot K3 N3 seed0"). While the current
run is still at tick 0 (nothing to lose) any button applies pending knobs first. After tick 0,
"re-plan this tick" with pending knobs is a what-if (``whatif``): the current state planned with
them, logged beside the tick's own plan; the run does not change.

Refine: the "refine (hybrid PDM)" checkbox switches between the planners ``coplanner`` and
``coplanner-refine`` (it is disabled for every other planner, ``diffusion`` included); its two
sub-knobs (centreline proposals, scoring against the observed world) count only while refine is on.
"""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from core.coplanner_config import KNOBS
from core.datatypes import Scene, StateIndex
from core.geometry import rear_axle_to_center
from core.knobs import Knob
from core.records import TickRecord

from . import entities as E
from .logging import box_strips, route_polyline
from .report import decision_line
from .session import REFINE_PLANNERS, Knobs, RecordingFactory, Session  # noqa: F401 (re-exported)
from .whatif import what_if

STRATEGY_LABELS = {"direct": "direct assignment"}  # the strategy dropdown's labels (others: the value)
MODES = {"NR (log replay)": "nr", "R (reactive IDM)": "r"}


# ------------------------------------------------------------------ the panel's 3D drawing helpers
def polyline_segments(lines: list[np.ndarray], z: float = 0.0) -> np.ndarray:
    """Polylines (each (P, 2)) -> viser line segments (M, 2, 3)."""
    segs = [np.stack([p[:-1], p[1:]], 1) for p in lines if len(p) >= 2]
    if not segs:
        return np.zeros((0, 2, 3), np.float32)
    s = np.concatenate(segs)
    return np.concatenate([s, np.full((*s.shape[:2], 1), z)], -1).astype(np.float32)


def _colored_segments(lines: list[np.ndarray], colors: list, z: float) -> tuple[np.ndarray, np.ndarray]:
    pts, cols = [], []
    for p, c in zip(lines, colors):
        s = polyline_segments([p], z)
        pts.append(s)
        cols.append(np.broadcast_to(np.asarray(c[:3], np.uint8), (len(s), 2, 3)))
    if not pts:
        return np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8)
    return np.concatenate(pts), np.concatenate(cols)


class Panel:
    """viser GUI over a Session; every callback hands work to one worker thread.

    scenarios: scenario files offered in the dropdown; load_scene(path) -> Scene (raises on bad files).
    inspect_only: the inspector's panel (scenario list only; switching logs the chosen scenario).
    """

    def __init__(
        self,
        server,
        session: Session | None,
        scenarios: list[Path] = (),
        load_scene: Callable | None = None,
        inspect_fn: Callable[[Path], Scene] | None = None,
        current: Path | None = None,
    ):
        self.server = server
        self.session = session
        self.scenarios = {p.stem: Path(p) for p in scenarios}
        self.load_scene = load_scene
        self.inspect_fn = inspect_fn
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")
        self._future: Future | None = None
        self._working = False  # set on submit, cleared when the job ends (before the final status refresh)
        self._stop = threading.Event()
        self.error: str | None = None
        self._branch_handles: dict = {}
        self._build_gui(current)
        if session is not None:
            self.draw_scene(session.scene)

    # ------------------------------------------------------------------ GUI
    def _build_gui(self, current: Path | None) -> None:
        gui = self.server.gui
        gui.configure_theme(dark_mode=True, control_width="large")
        self.gui_status = gui.add_markdown("starting ...")
        with gui.add_folder("Scenario"):
            names = list(self.scenarios) or ["(none)"]
            initial = current.stem if current is not None and current.stem in self.scenarios else names[0]
            self.gui_scenario = gui.add_dropdown("scenario", names, initial_value=initial)
            self.gui_scenario.on_update(lambda _: self.submit(self._switch_scenario, self.gui_scenario.value))
        self.buttons = []
        if self.session is None:
            self._refresh_status()
            return
        k = self.session.knobs
        with gui.add_folder("Planner knobs"):
            # one control per panel knob, in the table's order; a knob that is None in the run's Knobs (the
            # planner's default) stays None until its control is touched
            self.gui_knobs = {}
            self._touched: set[str] = set()
            for name, spec in KNOBS.items():
                if spec.panel and name in Knobs.__dataclass_fields__:
                    handle = _control(gui, spec, getattr(k, name))
                    self.gui_knobs[name] = handle
                    setattr(self, f"gui_{name}", handle)
                    handle.on_update(lambda _, n=name: self._on_knob(n))
            minv = {v: lbl for lbl, v in MODES.items()}
            self.gui_mode = gui.add_dropdown("mode", list(MODES), initial_value=minv[k.mode])
            self.gui_mode.on_update(lambda _: self._refresh_status())
            self._refinable = k.planner in REFINE_PLANNERS.values()
            self.gui_refine = gui.add_checkbox(
                "refine (hybrid PDM)",
                initial_value=k.refine,
                disabled=not self._refinable,
                hint="PDM-Closed-style refine of the chosen plan (planner coplanner-refine)"
                if self._refinable
                else f"only for coplanner / coplanner-refine (this run: {k.planner})",
            )
            for name in self._refine_knobs:
                self.gui_knobs[name].disabled = not k.refine
            self.gui_refine.on_update(self._on_refine)
        with gui.add_folder("Run"):
            self.gui_replan = gui.add_button("re-plan this tick", icon=None)
            self.gui_step = gui.add_button("step one tick")
            self.gui_run = gui.add_button("run to the end")
            self.gui_reset = gui.add_button("reset (new run with these knobs)")
            self.gui_stop = gui.add_button("stop", color="red")
        self.gui_replan.on_click(lambda _: self.submit(self.act, "replan"))
        self.gui_step.on_click(lambda _: self.submit(self.act, "step"))
        self.gui_run.on_click(lambda _: self.submit(self.act, "run"))
        self.gui_reset.on_click(lambda _: self.submit(self.act, "reset"))
        self.gui_stop.on_click(lambda _: self._stop.set())
        self.buttons = [self.gui_replan, self.gui_step, self.gui_run, self.gui_reset]
        self._refresh_status()

    @property
    def _refine_knobs(self) -> list[str]:
        """The panel's refine sub-knobs: they count only while refine is on."""
        return [n for n in self.gui_knobs if KNOBS[n].concern == "refine"]

    def _on_knob(self, name: str) -> None:
        self._touched.add(name)
        self._refresh_status()

    def _on_refine(self, _) -> None:
        on = self._refinable and bool(self.gui_refine.value)
        for name in self._refine_knobs:
            self.gui_knobs[name].disabled = not on
        self._refresh_status()

    def knobs(self) -> Knobs:
        """The knobs as the GUI shows them now."""
        base = self.session.knobs
        values = {}
        for name, handle in self.gui_knobs.items():
            if KNOBS[name].concern == "refine" or (getattr(base, name) is None and name not in self._touched):
                continue
            values[name] = _value(KNOBS[name], handle.value)
        knobs = replace(base, mode=MODES[self.gui_mode.value], **values)
        if self._refinable:
            knobs = knobs.with_refine(bool(self.gui_refine.value))
            if knobs.refine:  # the sub-knobs count only while refine is on
                knobs = replace(knobs, **{n: _value(KNOBS[n], self.gui_knobs[n].value) for n in self._refine_knobs})
        return knobs

    @property
    def pending(self) -> bool:
        return self.session is not None and self.knobs() != self.session.knobs

    # ------------------------------------------------------------------ work off the event loop
    def submit(self, fn: Callable, *args) -> Future | None:
        """Run fn on the worker thread unless it is busy; buttons are disabled meanwhile."""
        if self.busy:
            return None
        self._stop.clear()
        for b in self.buttons:
            b.disabled = True
        self._working = True
        self._future = self._pool.submit(self._guarded, fn, *args)
        return self._future

    @property
    def busy(self) -> bool:
        return self._working

    def wait(self, timeout: float | None = None) -> None:
        """Block until the worker is idle (tests)."""
        if self._future is not None:
            self._future.result(timeout)

    def _guarded(self, fn: Callable, *args) -> None:
        self.error = None
        try:
            fn(*args)
        except Exception as err:  # shown in the panel; the server keeps running
            self.error = f"{type(err).__name__}: {err}"
            traceback.print_exc()
        finally:
            self._working = False
            for b in self.buttons:
                b.disabled = False
            self._refresh_status()
            self.redraw()

    def act(self, action: str) -> None:
        """One button's work ("replan" | "step" | "run" | "reset"); call it through ``submit``."""
        s = self.session
        if action == "reset" or (self.pending and s.sim.tick == 0):
            s.new_run(self.knobs())
            if action == "reset":
                return
        if action == "replan":
            if not s.sim.done and self.pending:  # changed knobs: a what-if beside this tick's plan
                what_if(s, self.knobs())
            elif not s.sim.done:
                s.replan()
        elif action == "step":
            s.step()
        elif action == "run":
            s.run_to_end(should_stop=self._stop.is_set, on_tick=self._progress)

    def _progress(self) -> None:
        s = self.session
        if s.sim.tick % 5 == 0 or s.sim.done:
            self._refresh_status()
            self.redraw()

    def _switch_scenario(self, name: str) -> None:
        path = self.scenarios.get(name)
        if path is None:
            return
        if self.session is None:
            if self.inspect_fn is not None:
                scene = self.inspect_fn(path)
                self.draw_scene(scene)
            return
        scene = self.load_scene(path)
        self.session.new_run(self.knobs(), scene=scene)
        self.draw_scene(scene)

    # ------------------------------------------------------------------ status and 3D view
    def _refresh_status(self) -> None:
        if self.session is None:
            self.gui_status.content = f"**inspector** · {len(self.scenarios)} scenarios" + (
                f"\n\n:red[{self.error}]" if self.error else ""
            )
            return
        s = self.session
        lines = [f"**run** {s.name}", f"tick {s.sim.tick} / {s.sim.num_ticks}" + (" (done)" if s.sim.done else "")]
        lines.append(self._refine_line())
        if self.busy:
            lines.append("_planning ..._")
        if self.pending:
            lines.append(f"knobs changed: **reset** starts run '{self.knobs().run_name(s.scene.name)}'")
        plan = s.last.plan
        if plan is not None:
            rec = plan.info.get("record") if isinstance(plan.info, dict) else None
            if isinstance(rec, TickRecord):
                lines.append(decision_line(s.last.obs.tick, rec))
            elif plan.emergency_brake:
                lines.append(f"EMERGENCY BRAKE: {plan.reason}")
        if self.error:
            lines.append(f"**error** {self.error}")
        self.gui_status.content = "  \n".join(lines)

    def _refine_line(self) -> str:
        """The status line on refine: the current run's state, and the pending one if it differs."""
        k = self.session.knobs
        if k.planner not in REFINE_PLANNERS.values():
            return f"refine **off** (the refine switch is for coplanner only; planner {k.planner})"

        def state(kn: Knobs, bold: str = "") -> str:
            if not kn.refine:
                return f"{bold}off{bold}"
            onoff = {True: "on", False: "off"}
            return (
                f"{bold}on{bold} (hybrid PDM: centreline proposals {onoff[kn.refine_centerline]}, "
                f"observed world {onoff[kn.refine_observed]})"
            )

        line, new = f"refine {state(k, '**')}", state(self.knobs())
        return line if new == state(k) else f"{line} · after reset: {new}"

    def draw_scene(self, scene: Scene) -> None:
        """Static map of a scene and a camera above the ego's start."""
        m = scene.map
        bounds = [b for ln in m.lanes.values() for b in (ln.left_boundary, ln.right_boundary)]
        route = route_polyline(scene)
        ego0 = scene.ego.track.xy[scene.start_frame]
        with self.server.atomic():
            self.server.scene.set_up_direction("+z")
            self.server.scene.add_line_segments(
                "/map/boundaries", polyline_segments(bounds), E.COLOR_BOUNDARY[:3], thickness=0.15
            )
            self.server.scene.add_line_segments(
                "/map/lanes",
                polyline_segments([ln.centerline for ln in m.lanes.values()]),
                E.COLOR_LANE[:3],
                thickness=0.06,
            )
            if route is not None:
                self.server.scene.add_line_segments(
                    "/map/route", polyline_segments([route], -0.01), E.COLOR_ROUTE[:3], thickness=1.2
                )
            self.server.initial_camera.position = (float(ego0[0]) - 10.0, float(ego0[1]) - 35.0, 55.0)
            self.server.initial_camera.look_at = (float(ego0[0]) + 25.0, float(ego0[1]), 0.0)
            self.server.initial_camera.up_direction = (0.0, 0.0, 1.0)
        for client in self.server.get_clients().values():
            client.camera.position = self.server.initial_camera.position
            client.camera.look_at = self.server.initial_camera.look_at

    def redraw(self) -> None:
        """The current tick: agents, ego, anchors, branches (one segment set per anchor), plan."""
        s = self.session
        if s is None or s.last.obs is None:
            return
        obs, plan = s.last.obs, s.last.plan
        sc = self.server.scene
        with s.lock:  # the worker may be mid-tick; read a consistent pair
            ag = obs.agents
            valid = ag.valid[-1]
            agent_lines = list(
                box_strips(ag.xy[-1][valid], ag.heading[-1][valid], ag.sizes[valid, 0], ag.sizes[valid, 1])
            )
            agent_cols = [E.AGENT_COLORS.get(t.value, E.AGENT_COLORS["vehicle"]) for t, v in zip(ag.types, valid) if v]
            st = obs.ego_state
            centre = rear_axle_to_center(st[:2], st[StateIndex.HEADING], obs.ego_spec.rear_axle_to_center)
            ego = box_strips(centre[None], np.array([st[StateIndex.HEADING]]), obs.ego_spec.length, obs.ego_spec.width)[
                0
            ]
            rec = plan.info.get("record") if isinstance(plan.info, dict) else None
        with self.server.atomic():
            pts, cols = _colored_segments(agent_lines, agent_cols, 0.1)
            sc.add_line_segments("/tick/agents", pts, cols if len(cols) else (0, 0, 0), thickness=0.25)
            sc.add_line_segments("/tick/ego", polyline_segments([ego], 0.1), E.COLOR_EGO[:3], thickness=0.35)
            color = E.COLOR_EMERGENCY if plan.emergency_brake else E.COLOR_PLAN
            sc.add_line_segments(
                "/tick/plan", polyline_segments([np.asarray(plan.trajectory)[:, :2]], 0.3), color[:3], thickness=0.5
            )
            K = 0
            if isinstance(rec, TickRecord):
                anchors = np.asarray(rec.anchors, float)
                K = anchors.shape[0]
                lines = [anchors[k, a, :, :2] for k in range(K) for a in range(anchors.shape[1])]
                keep = [np.isfinite(p).all() for p in lines]
                kept = np.asarray(rec.kept, bool)
                cols = [
                    E.anchor_color(k) if kept[k] else E.COLOR_DROPPED for k in range(K) for _ in range(anchors.shape[1])
                ]
                pts, c = _colored_segments(
                    [p for p, ok in zip(lines, keep) if ok], [c for c, ok in zip(cols, keep) if ok], 0.25
                )
                sc.add_line_segments("/tick/anchors", pts, c if len(c) else (0, 0, 0), thickness=0.45)
                br = np.asarray(rec.branches, float)
                for k in range(br.shape[0] if br.ndim == 5 else 0):
                    lines = [br[k, n, a, :, :2] for n in range(br.shape[1]) for a in range(br.shape[2])]
                    lines = [p for p in lines if np.isfinite(p).all()]
                    self._branch_handles[k] = sc.add_line_segments(
                        f"/tick/branches/k{k}", polyline_segments(lines, 0.2), E.anchor_color(k)[:3], thickness=0.18
                    )
            for k in [k for k in self._branch_handles if k >= K]:  # fewer anchors than last tick
                self._branch_handles.pop(k).remove()

    def close(self) -> None:
        self._stop.set()
        self._pool.shutdown(wait=True, cancel_futures=True)


# ------------------------------------------------------------------ knob controls from the knob table
def _control(gui, spec: Knob, value):
    """The viser control of one knob: a slider over its range, a number (no upper bound), a dropdown of its
    choices or a checkbox; value None shows the knob's default."""
    value = spec.default if value is None else value
    hint = f"{spec.help} ({spec.range})"
    if spec.choices:
        labels = [STRATEGY_LABELS.get(c, c) for c in spec.choices]
        return gui.add_dropdown(spec.panel, labels, initial_value=STRATEGY_LABELS.get(value, value), hint=hint)
    if spec.kind is bool:
        return gui.add_checkbox(spec.panel, initial_value=bool(value), hint=hint)
    lo, hi = panel_range(spec)
    if hi is None:
        return gui.add_number(spec.panel, initial_value=spec.kind(value), step=spec.step, hint=hint)
    return gui.add_slider(spec.panel, min=lo, max=hi, step=spec.step, initial_value=spec.kind(value), hint=hint)


def panel_range(spec: Knob) -> tuple:
    """(min, max) of a knob's slider: the knob's range (an open lower end starts one step above it)."""
    if spec.lo is None:
        return None, spec.hi
    return (spec.lo + spec.step if spec.lo_open else spec.lo), spec.hi


def _value(spec: Knob, shown):
    """A control's value as the knob's kind (a dropdown's label as its choice)."""
    if spec.choices:
        inv = {lbl: c for c, lbl in STRATEGY_LABELS.items()}
        return inv.get(shown, shown)
    return spec.kind(shown)
