"""The viser panel: planner knobs and run controls that drive a ``Session`` and re-log to Rerun.

``Session`` is the panel-free core of the debugger (scene + knobs -> Simulation + recording); the
headless CLI uses it too. ``Panel`` puts a viser GUI on top: knobs, scenario list, buttons, and a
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
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import rerun as rr

from core.datatypes import Observation, PlanResult, Scene, StateIndex
from core.geometry import rear_axle_to_center
from core.records import TickRecord
from core.simulator import SimConfig, SimObserver, Simulation

from . import entities as E
from .logging import DEFAULT_DENOISE_EGO_STRIDE, DEFAULT_DENOISE_STRIDE, RerunObserver, box_strips, route_polyline

STRATEGIES = {"pivot": "pivot", "direct assignment": "direct", "regular": "regular"}
AGGREGATORS = ("mean", "min", "cvar")
MODES = {"NR (log replay)": "nr", "R (reactive IDM)": "r"}
COPLANNERS = ("coplanner", "coplanner-refine", "diffusion")
REFINE_PLANNERS = {False: "coplanner", True: "coplanner-refine"}  # the panel's refine switch


@dataclass(frozen=True)
class Knobs:
    """Everything that names a run. steps None: the planner's own default."""

    planner: str = "coplanner"
    mode: str = "nr"
    K: int = 3
    N: int = 3
    tb: float = 4.0  # [s]
    steps: int | None = None
    strategy: str = "pivot"
    continuity: bool = False  # pivot / direct: branches continue from the anchor's last frame
    guidance: float = 0.0  # collision guidance strength of the sampler (0 = off)
    aggregator: str = "mean"
    seed: int = 0
    ticks: int | None = None
    record_denoising: bool = True
    checkpoint: str | None = None  # generator checkpoint folder; None: the shipped one
    # the hybrid refine's knobs (they act only when refine is on, i.e. coplanner-refine); the defaults
    # are CoPlannerConfig's (core.coplanner is not imported here: it pulls in torch)
    refine_centerline: bool = True  # PDM-Closed's route-centreline proposals compete too
    refine_observed: bool = True  # candidates are also scored against the observed world (CV forecast)

    @property
    def refine(self) -> bool:
        """Whether the planner runs the refine stage: the planner is ``coplanner-refine``."""
        return self.planner == REFINE_PLANNERS[True]

    def with_refine(self, on: bool) -> Knobs:
        """Switch refine: coplanner <-> coplanner-refine; every other planner is returned unchanged."""
        if self.planner not in REFINE_PLANNERS.values():
            return self
        return replace(self, planner=REFINE_PLANNERS[bool(on)])

    def planner_kwargs(self) -> dict:
        if self.planner not in COPLANNERS:
            return {}
        kw = dict(K=self.K, N=self.N, tb=self.tb, strategy=self.strategy, aggregator=self.aggregator, seed=self.seed)
        kw["record_denoising"] = self.record_denoising
        if self.continuity:
            kw["continuity"] = True
        if self.guidance:
            kw["guidance"] = float(self.guidance)
        kw["refine_centerline"], kw["refine_observed"] = self.refine_centerline, self.refine_observed
        if self.steps is not None:
            kw["steps"] = self.steps
        if self.checkpoint is not None:
            kw["checkpoint"] = self.checkpoint
        return kw

    def run_name(self, scene_name: str) -> str:
        """e.g. "merge · pivot K3 N3 seed0" (plus t_b / steps / mode where they differ from the defaults)."""
        if self.planner not in COPLANNERS:
            return f"{scene_name} · {self.planner} {self.mode}"
        extra = "" if self.planner == "coplanner" else f"{self.planner} "
        name = f"{scene_name} · {extra}{self.strategy} K{self.K} N{self.N} seed{self.seed}"
        if self.tb != 4.0:
            name += f" tb{self.tb:g}"
        if self.steps is not None:
            name += f" S{self.steps}"
        if self.continuity:
            name += " continuity"
        if self.guidance:
            name += f" guided{self.guidance:g}"
        if self.aggregator != "mean":
            name += f" {self.aggregator}"
        if self.refine and not self.refine_centerline:
            name += " no-centreline"
        if self.refine and not self.refine_observed:
            name += " no-observed"
        if self.mode != "nr":
            name += f" {self.mode.upper()}"
        return name


# factory(run_name, run_index, scene) -> a RecordingStream with its sinks (viewer, file) set
RecordingFactory = Callable[[str, int, Scene], rr.RecordingStream]


class _LastTick(SimObserver):
    """Remembers the latest observation and plan for the panel's own 3D view."""

    def __init__(self):
        self.obs: Observation | None = None
        self.plan: PlanResult | None = None

    def on_plan(self, sim, tick, obs, plan, wall_s):
        self.obs, self.plan = obs, plan


class Session:
    """One scene, a current run (Simulation + RecordingStream) and the runs made so far."""

    def __init__(
        self,
        scene: Scene,
        knobs: Knobs,
        factory: RecordingFactory,
        make_planner: Callable | None = None,
        denoise: bool = True,
        denoise_stride: int = DEFAULT_DENOISE_STRIDE,
        denoise_ego_stride: int = DEFAULT_DENOISE_EGO_STRIDE,
    ):
        from core.planners import make_planner as core_make_planner

        self.scene = scene
        self.knobs = knobs
        self.factory = factory
        self.make_planner = make_planner or core_make_planner
        self.denoise = denoise
        self.denoise_stride, self.denoise_ego_stride = denoise_stride, denoise_ego_stride
        self.lock = threading.RLock()  # one planner call at a time; the panel reads under it too
        self.runs: list[str] = []
        self.rec: rr.RecordingStream | None = None
        self.sim: Simulation | None = None
        self.last = _LastTick()
        self.new_run(knobs)

    # ------------------------------------------------------------------ runs
    def new_run(self, knobs: Knobs | None = None, scene: Scene | None = None) -> str:
        """Close the current recording and start a new run (a new recording) with these knobs."""
        with self.lock:
            knobs = knobs or self.knobs
            planner = self.make_planner(knobs.planner, **knobs.planner_kwargs())  # may raise: keep the old run
            self.close()
            self.knobs, self.scene = knobs, scene or self.scene
            name = knobs.run_name(self.scene.name)
            if name in self.runs:  # same knobs again: still a separate run
                name = f"{name} #{sum(r.startswith(name) for r in self.runs) + 1}"
            self.runs.append(name)
            self.rec = self.factory(name, len(self.runs) - 1, self.scene)
            info = {"run": name, **{k: v for k, v in asdict(knobs).items() if v is not None}}
            self.observer = RerunObserver(
                self.rec,
                info=info,
                denoise=self.denoise,
                denoise_stride=self.denoise_stride,
                denoise_ego_stride=self.denoise_ego_stride,
            )
            self.last = _LastTick()
            self.sim = Simulation(
                self.scene, planner, SimConfig(mode=knobs.mode, ticks=knobs.ticks), observers=[self.observer, self.last]
            )
            return name

    @property
    def name(self) -> str:
        return self.runs[-1]

    def replan(self) -> PlanResult:
        with self.lock:
            return self.sim.plan()

    def step(self) -> PlanResult | None:
        with self.lock:
            return None if self.sim.done else self.sim.step()

    def run_to_end(
        self, should_stop: Callable[[], bool] = lambda: False, on_tick: Callable[[], None] | None = None
    ) -> int:
        """Step until the end (or should_stop()); returns the ticks run. The lock is released between ticks."""
        n = 0
        while True:
            with self.lock:
                if self.sim.done or should_stop():
                    break
                self.sim.step()
            n += 1
            if on_tick is not None:
                on_tick()
        return n

    def close(self) -> None:
        """Flush and finalise the current recording (a file is complete only after disconnect)."""
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()
            self.rec = None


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
            self.gui_K = gui.add_slider("K anchors", min=1, max=8, step=1, initial_value=k.K)
            self.gui_N = gui.add_slider("N branches", min=1, max=8, step=1, initial_value=k.N)
            self.gui_tb = gui.add_slider("t_b [s]", min=1.0, max=6.0, step=0.5, initial_value=k.tb)
            self.gui_steps = gui.add_slider("solver steps", min=1, max=50, step=1, initial_value=k.steps or 10)
            self.gui_seed = gui.add_slider("seed", min=0, max=99, step=1, initial_value=k.seed)
            inv = {v: lbl for lbl, v in STRATEGIES.items()}
            self.gui_strategy = gui.add_dropdown(
                "strategy", list(STRATEGIES), initial_value=inv.get(k.strategy, "pivot")
            )
            self.gui_continuity = gui.add_checkbox(
                "continuity at t_b",
                initial_value=k.continuity,
                hint="pivot / direct: move each branch after t_b to continue from its anchor's last frame",
            )
            self.gui_guidance = gui.add_slider(
                "collision guidance",
                min=0.0,
                max=3.0,
                step=0.25,
                initial_value=float(k.guidance),
                hint="strength of the sampler's collision guidance of every step's x0 estimate (0 = off)",
            )
            self.gui_aggregator = gui.add_dropdown("aggregator", list(AGGREGATORS), initial_value=k.aggregator)
            minv = {v: lbl for lbl, v in MODES.items()}
            self.gui_mode = gui.add_dropdown("mode", list(MODES), initial_value=minv[k.mode])
            self._refinable = k.planner in REFINE_PLANNERS.values()
            self.gui_refine = gui.add_checkbox(
                "refine (hybrid PDM)",
                initial_value=k.refine,
                disabled=not self._refinable,
                hint="PDM-Closed-style refine of the chosen plan (planner coplanner-refine)"
                if self._refinable
                else f"only for coplanner / coplanner-refine (this run: {k.planner})",
            )
            self.gui_refine_centerline = gui.add_checkbox(
                "refine: centreline proposals", initial_value=k.refine_centerline, disabled=not k.refine
            )
            self.gui_refine_observed = gui.add_checkbox(
                "refine: score vs observed world", initial_value=k.refine_observed, disabled=not k.refine
            )
            self._steps_touched = k.steps is not None
            for h in (
                self.gui_K,
                self.gui_N,
                self.gui_tb,
                self.gui_seed,
                self.gui_strategy,
                self.gui_continuity,
                self.gui_guidance,
                self.gui_aggregator,
                self.gui_mode,
                self.gui_refine_centerline,
                self.gui_refine_observed,
            ):
                h.on_update(lambda _: self._refresh_status())
            self.gui_steps.on_update(self._on_steps)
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

    def _on_steps(self, _) -> None:
        self._steps_touched = True
        self._refresh_status()

    def _on_refine(self, _) -> None:
        on = self._refinable and bool(self.gui_refine.value)
        self.gui_refine_centerline.disabled = self.gui_refine_observed.disabled = not on
        self._refresh_status()

    def knobs(self) -> Knobs:
        """The knobs as the GUI shows them now."""
        base = self.session.knobs
        knobs = replace(
            base,
            K=int(self.gui_K.value),
            N=int(self.gui_N.value),
            tb=float(self.gui_tb.value),
            steps=int(self.gui_steps.value) if self._steps_touched else base.steps,
            seed=int(self.gui_seed.value),
            strategy=STRATEGIES[self.gui_strategy.value],
            continuity=bool(self.gui_continuity.value),
            guidance=float(self.gui_guidance.value),
            aggregator=self.gui_aggregator.value,
            mode=MODES[self.gui_mode.value],
        )
        if self._refinable:
            knobs = knobs.with_refine(bool(self.gui_refine.value))
            if knobs.refine:  # the sub-knobs count only while refine is on
                knobs = replace(
                    knobs,
                    refine_centerline=bool(self.gui_refine_centerline.value),
                    refine_observed=bool(self.gui_refine_observed.value),
                )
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
                from .whatif import what_if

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
                from .report import decision_line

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
