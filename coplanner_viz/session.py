"""The debugger's run session, with or without a GUI: a scene and ``Knobs`` -> a Simulation whose every
tick is logged to a Rerun recording. ``run --headless`` drives it straight to a file; the viser panel
(coplanner_viz.panel) drives it from its buttons, on a worker thread, under ``Session.lock``.

Each ``new_run`` is a separately named recording in the same application id, e.g.
"merge · pivot K3 N3 seed0".
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import rerun as rr

from core.coplanner_config import KNOBS
from core.datatypes import Observation, PlanResult, Scene
from core.planners import DEFAULT_PLANNER, MODEL_PLANNERS
from core.planners import make_planner as core_make_planner
from core.simulator import SimConfig, SimObserver, Simulation

from .logging import DEFAULT_DENOISE_EGO_STRIDE, DEFAULT_DENOISE_STRIDE, RerunObserver

REFINE_PLANNERS = {False: "coplanner", True: "coplanner-refine"}  # the panel's refine switch


def _default(name: str):
    return KNOBS[name].default


@dataclass(frozen=True)
class Knobs:
    """Everything that names a run: the planner, the mode, and its knobs (defaults: CoPlannerConfig's, from
    core.coplanner_config.KNOBS). A knob that is None is the planner's own default (and is not named)."""

    planner: str = DEFAULT_PLANNER
    mode: str = "nr"
    K: int = _default("K")
    N: int = _default("N")
    tb: float = _default("tb")  # [s]
    steps: int | None = None
    strategy: str = _default("strategy")
    continuity: bool = _default("continuity")
    guidance: float = _default("guidance")
    aggregator: str = _default("aggregator")
    seed: int = _default("seed")
    ticks: int | None = None
    record_denoising: bool = True
    checkpoint: str | None = None  # generator checkpoint folder; None: the shipped one
    # the hybrid refine's knobs (they act only when refine is on, i.e. coplanner-refine)
    refine_centerline: bool = _default("refine_centerline")
    refine_observed: bool = _default("refine_observed")
    # the knobs that name a run only when set
    cvar_alpha: float | None = None
    score_window: float | None = None
    refine_observed_weight: float | None = None
    brake_decel: float | None = None
    carry_anchor: bool | None = None
    plan_output: str | None = None
    device: str | None = None  # where the generator runs (None: the CPU)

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
        if self.planner not in MODEL_PLANNERS:
            return {}
        kw = dict(K=self.K, N=self.N, tb=self.tb, strategy=self.strategy, aggregator=self.aggregator, seed=self.seed)
        kw["record_denoising"] = self.record_denoising
        if self.continuity:
            kw["continuity"] = True
        if self.guidance:
            kw["guidance"] = float(self.guidance)
        kw["refine_centerline"], kw["refine_observed"] = self.refine_centerline, self.refine_observed
        for name in ("steps", "checkpoint", "cvar_alpha", "score_window", "refine_observed_weight", "brake_decel",
                     "carry_anchor", "plan_output", "device"):  # fmt: skip
            if getattr(self, name) is not None:
                kw[name] = getattr(self, name)
        return kw

    def run_name(self, scene_name: str) -> str:
        """e.g. "merge · pivot K3 N3 seed0" (plus t_b / steps / mode where they differ from the defaults)."""
        if self.planner not in MODEL_PLANNERS:
            return f"{scene_name} · {self.planner} {self.mode}"
        extra = "" if self.planner == "coplanner" else f"{self.planner} "
        name = f"{scene_name} · {extra}{self.strategy} K{self.K} N{self.N} seed{self.seed}"
        if self.tb != KNOBS["tb"].default:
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
        for name_, tag in (
            ("cvar_alpha", "alpha"),
            ("score_window", "T"),
            ("refine_observed_weight", "w"),
            ("brake_decel", "brake"),
        ):
            if getattr(self, name_) is not None:
                name += f" {tag}{getattr(self, name_):g}"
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
