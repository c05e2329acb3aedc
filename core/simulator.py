"""nuPlan-style closed loop: 10 Hz ticks, planner -> LQR -> kinematic bicycle, NR or R agents.

One tick (docs/spec/pdm-and-cls.md §6.3): build the observation (2 s history), ask the planner, track the
plan for one step, then move the agents: the log's next frame (NR) or IDM agents reacting to the
ego of *this* tick (R). Observers see every step; ``Simulation`` also lets a UI step, re-plan the
current tick and reset.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from . import bicycle, lqr
from .agents import Frame, IDMAgents, IDMAgentsConfig, log_frame
from .datatypes import (
    DT,
    HISTORY_FRAMES,
    AgentsHistory,
    Observation,
    PlanResult,
    Scene,
    SimLog,
    StateIndex,
)
from .geometry import rear_axle_to_center
from .observation import ego_states_from_log

MODES = ("nr", "r")


class Planner(Protocol):
    """Anything that turns an observation into an 8 s rear-axle trajectory."""

    name: str

    def reset(self, scene: Scene) -> None: ...

    def plan(self, obs: Observation) -> PlanResult: ...


class SimObserver:
    """Base class for subscribers to simulation events; override what you need."""

    def on_start(self, sim: Simulation) -> None: ...

    def on_tick_start(self, sim: Simulation, tick: int, obs: Observation) -> None: ...

    def on_plan(self, sim: Simulation, tick: int, obs: Observation, plan: PlanResult, wall_s: float) -> None: ...

    def on_state(self, sim: Simulation, tick: int) -> None:
        """After the state advanced to ``tick`` (ego and agents)."""

    def on_end(self, sim: Simulation, log: SimLog) -> None: ...


class PlanError(ValueError):
    """A planner returned something that cannot be tracked."""


@dataclass(frozen=True)
class SimConfig:
    mode: str = "nr"  # "nr" log-replay agents | "r" reactive IDM agents
    ticks: int | None = None  # default: as many as the log supports (150 for 15 s)
    agents: IDMAgentsConfig = field(default_factory=IDMAgentsConfig)
    lqr: lqr.LQRConfig = field(default_factory=lqr.LQRConfig)
    bicycle: bicycle.BicycleConfig = field(default_factory=bicycle.BicycleConfig)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode: unknown value {self.mode!r} (allowed: nr, r)")
        if self.ticks is not None and self.ticks < 1:
            raise ValueError(f"ticks: must be >= 1, got {self.ticks}")


def validate_plan(plan: PlanResult, planner: str) -> np.ndarray:
    traj = np.asarray(plan.trajectory, float)
    if traj.ndim != 2 or traj.shape[1] != 3 or traj.shape[0] < 3:
        raise PlanError(f"planner {planner!r}: trajectory must have shape (M >= 3, 3), got {traj.shape}")
    if not np.isfinite(traj).all():
        raise PlanError(f"planner {planner!r}: trajectory contains NaN or infinite poses")
    return traj


class Simulation:
    """A closed-loop run that can be stepped, re-planned and reset (the debugger panel drives it)."""

    def __init__(self, scene: Scene, planner: Planner, cfg: SimConfig = SimConfig(), observers=()):
        self.scene = scene
        self.planner = planner
        self.cfg = cfg
        self.observers = list(observers)
        self.num_ticks = min(cfg.ticks or scene.num_ticks, scene.num_ticks)
        self._log_ego = ego_states_from_log(scene)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        scene = self.scene
        self.tick = 0
        self.planner.reset(scene)
        start = scene.start_frame
        # history before t=0 comes from the log; the simulated ego starts at the logged state
        self._ego = [s for s in self._log_ego[start - HISTORY_FRAMES + 1 : start + 1]]
        self._agents_hist: list[Frame] = [log_frame(scene, f) for f in range(start - HISTORY_FRAMES + 1, start + 1)]
        self._idm = IDMAgents(scene, self.cfg.agents) if self.cfg.mode == "r" else None
        if self._idm is not None:
            self._agents_hist[-1] = self._idm.frame()
        self.plans: list[np.ndarray] = []
        self.results: list[PlanResult] = []
        self.wall: list[float] = []
        self._pending: PlanResult | None = None
        for ob in self.observers:
            ob.on_start(self)

    @property
    def done(self) -> bool:
        return self.tick >= self.num_ticks

    @property
    def frame(self) -> int:
        return self.scene.start_frame + self.tick

    @property
    def ego_state(self) -> np.ndarray:
        return self._ego[-1]

    def ego_states(self) -> np.ndarray:
        """(tick + 1, STATE_DIM) simulated states from t=0."""
        return np.array(self._ego[HISTORY_FRAMES - 1 :])

    def agents_now(self) -> Frame:
        return self._agents_hist[-1]

    def observation(self) -> Observation:
        hist = self._agents_hist[-HISTORY_FRAMES:]
        now = hist[-1]
        keep = np.flatnonzero(now.valid)
        agents = self.scene.agents
        return Observation(
            tick=self.tick,
            time_s=self.tick * DT,
            ego_history=np.array(self._ego[-HISTORY_FRAMES:]),
            agents=AgentsHistory(
                ids=tuple(agents[i].id for i in keep),
                types=tuple(agents[i].type for i in keep),
                sizes=np.array([[agents[i].length, agents[i].width] for i in keep]).reshape(-1, 2),
                xy=np.stack([f.xy[keep] for f in hist]),
                heading=np.stack([f.heading[keep] for f in hist]),
                velocity=np.stack([f.velocity[keep] for f in hist]),
                valid=np.stack([f.valid[keep] for f in hist]),
            ),
            traffic_lights=self.scene.light_states(self.frame),
            map=self.scene.map,
            route=self.scene.route,
            ego_spec=self.scene.ego_spec,
        )

    # ------------------------------------------------------------------ stepping
    def plan(self) -> PlanResult:
        """Plan (or re-plan) the current tick without advancing."""
        if self.done:
            raise RuntimeError("the simulation has ended; reset() to start again")
        obs = self.observation()
        for ob in self.observers:
            ob.on_tick_start(self, self.tick, obs)
        t0 = time.perf_counter()
        result = self.planner.plan(obs)
        wall = time.perf_counter() - t0
        validate_plan(result, getattr(self.planner, "name", type(self.planner).__name__))
        self._pending, self._pending_wall = result, wall
        for ob in self.observers:
            ob.on_plan(self, self.tick, obs, result, wall)
        return result

    def step(self) -> PlanResult:
        """Plan the current tick (unless re-planned already) and advance the world by DT."""
        result = self._pending if self._pending is not None else self.plan()
        traj = np.asarray(result.trajectory, float)
        self._pending = None
        self.plans.append(traj)
        self.results.append(result)
        self.wall.append(self._pending_wall)

        ego = self._ego[-1]
        ref = lqr.fit_profiles(traj[None], self.cfg.lqr)
        accel, steer = lqr.commands(ego[None], ref, 0, self.cfg.lqr)
        ego_next = bicycle.propagate(ego[None], accel, steer, self.cfg.bicycle)[0]

        if self._idm is not None:
            spec = self.scene.ego_spec
            center = rear_axle_to_center(ego[:2], ego[StateIndex.HEADING], spec.rear_axle_to_center)
            self._idm.step(center, float(ego[StateIndex.HEADING]), float(ego[StateIndex.VX]))
            agents_next = self._idm.frame()
        else:
            agents_next = log_frame(self.scene, self.frame + 1)
        self._ego.append(ego_next)
        self._agents_hist.append(agents_next)
        self.tick += 1
        for ob in self.observers:
            ob.on_state(self, self.tick)
        if self.done:
            log = self.log()
            for ob in self.observers:
                ob.on_end(self, log)
        return result

    def run(self) -> SimLog:
        while not self.done:
            self.step()
        return self.log()

    def log(self) -> SimLog:
        """The run so far as a SimLog (frames 0..tick)."""
        frames = self._agents_hist[HISTORY_FRAMES - 1 :]
        agents = self.scene.agents
        return SimLog(
            scene=self.scene,
            mode=self.cfg.mode,
            planner=getattr(self.planner, "name", type(self.planner).__name__),
            ego_states=self.ego_states(),
            agents=AgentsHistory(
                ids=tuple(a.id for a in agents),
                types=tuple(a.type for a in agents),
                sizes=np.array([[a.length, a.width] for a in agents]).reshape(-1, 2),
                xy=np.stack([f.xy for f in frames]).reshape(len(frames), len(agents), 2),
                heading=np.stack([f.heading for f in frames]).reshape(len(frames), len(agents)),
                velocity=np.stack([f.velocity for f in frames]).reshape(len(frames), len(agents), 2),
                valid=np.stack([f.valid for f in frames]).reshape(len(frames), len(agents)),
            ),
            plans=tuple(self.plans),
            lights=tuple(self.scene.light_states(self.scene.start_frame + i) for i in range(len(frames))),
            tick_wall_s=np.array(self.wall),
        )


def simulate(scene: Scene, planner: Planner, cfg: SimConfig = SimConfig(), observers=()) -> SimLog:
    """Run a whole closed-loop episode and return its log."""
    return Simulation(scene, planner, cfg, observers).run()
