"""Forecasts of the other agents that the PDM scorer and PDM-Closed score against.

A ``Forecast`` holds A agents over F frames at DT starting now: box-centre poses (A, F, 3)
[x, y, heading], speeds (A, F) [m/s], sizes (A, 2) [length, width] in m, types (A,) and a
validity mask (A, F). Two sources, mixable per agent:

* constant velocity (PDM's default, docs/spec/pdm-and-cls.md §1.3): a dynamic box is translated, never rotated, by
  speed * (cos psi, sin psi) * t, where psi is the box heading flipped by pi when the velocity
  points more than 90 deg away from it; static objects stay put. An optional zero-order hold
  (``hold_steps=2`` = PDM's 0.2 s occupancy maps) freezes the forecast over blocks of frames;
* explicit futures, e.g. the diffusion model's generated agent trajectories (A', F, 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .datatypes import DT, AgentType, Observation
from .geometry import rear_axle_to_center


@dataclass(frozen=True)
class ForecastConfig:
    radius: float = 50.0  # [m] keep objects whose centre is within this distance of the ego centre (spec §1.3)
    hold_steps: int = 1  # zero-order hold in frames; 2 reproduces PDM's 0.2 s maps (spec §1.3)
    stopped_speed: float = 0.05  # [m/s] below this a dynamic agent counts as stopped (spec §2.2)


@dataclass(frozen=True)
class Forecast:
    """Agents over F frames at ``dt`` from now (index 0 = now); see the module docstring for shapes."""

    ids: tuple[str, ...]
    types: tuple[AgentType, ...]
    sizes: np.ndarray  # (A, 2) [m] length, width
    poses: np.ndarray  # (A, F, 3) [m, m, rad] box centres
    speeds: np.ndarray  # (A, F) [m/s]
    valid: np.ndarray | None = None  # (A, F) bool; None = all valid
    dt: float = DT  # [s]

    def __post_init__(self):
        a = len(self.ids)
        if len(self.types) != a or self.sizes.shape != (a, 2):
            raise ValueError(f"Forecast: ids ({a}), types ({len(self.types)}), sizes {self.sizes.shape} disagree")
        if self.poses.ndim != 3 or self.poses.shape[0] != a or self.poses.shape[2] != 3:
            raise ValueError(f"Forecast: poses must be (A={a}, F, 3), got {self.poses.shape}")
        if self.speeds.shape != self.poses.shape[:2]:
            raise ValueError(f"Forecast: speeds {self.speeds.shape} do not match poses {self.poses.shape[:2]}")
        if self.valid is not None and self.valid.shape != self.poses.shape[:2]:
            raise ValueError(f"Forecast: valid {self.valid.shape} does not match poses {self.poses.shape[:2]}")
        if not (np.isfinite(self.poses).all() and np.isfinite(self.speeds).all() and np.isfinite(self.sizes).all()):
            raise ValueError("Forecast: poses, speeds or sizes contain NaN or infinite values")

    @property
    def num_agents(self) -> int:
        return len(self.ids)

    @property
    def num_frames(self) -> int:
        return self.poses.shape[1]

    @property
    def valid_mask(self) -> np.ndarray:
        """(A, F) bool."""
        return np.ones(self.poses.shape[:2], bool) if self.valid is None else self.valid

    @property
    def is_agent(self) -> np.ndarray:
        """(A,) bool: vehicle, pedestrian or cyclist (the others are static objects)."""
        return np.array([t.is_dynamic for t in self.types], bool)

    @staticmethod
    def empty(num_frames: int, dt: float = DT) -> Forecast:
        return Forecast((), (), np.zeros((0, 2)), np.zeros((0, num_frames, 3)), np.zeros((0, num_frames)), None, dt)

    @staticmethod
    def constant_velocity(obs: Observation, num_frames: int, cfg: ForecastConfig = ForecastConfig()) -> Forecast:
        """CV forecast (F = num_frames, index 0 = now) of every agent valid now within ``cfg.radius``."""
        if num_frames < 1:
            raise ValueError(f"Forecast.constant_velocity: num_frames must be >= 1, got {num_frames}")
        ag = obs.agents
        keep = _nearby(obs, cfg.radius)
        xy = ag.xy[-1, keep]  # (A, 2)
        heading = ag.heading[-1, keep]  # (A,)
        vel = ag.velocity[-1, keep]  # (A, 2)
        types = tuple(ag.types[i] for i in keep)
        dynamic = np.array([t.is_dynamic for t in types], bool)
        speed = np.where(dynamic, np.hypot(vel[:, 0], vel[:, 1]), 0.0)  # (A,)
        # spec §1.3: move along the box heading, flipped when the velocity points backwards.
        backwards = (np.cos(heading) * vel[:, 0] + np.sin(heading) * vel[:, 1]) < 0.0
        psi = heading + np.where(backwards, np.pi, 0.0)
        hold = max(int(cfg.hold_steps), 1)
        t = (np.arange(num_frames) // hold) * hold * DT  # (F,) zero-order hold
        poses = np.empty((len(keep), num_frames, 3))
        poses[..., 0] = xy[:, None, 0] + (speed * np.cos(psi))[:, None] * t[None]
        poses[..., 1] = xy[:, None, 1] + (speed * np.sin(psi))[:, None] * t[None]
        poses[..., 2] = heading[:, None]
        speeds = np.broadcast_to(speed[:, None], (len(keep), num_frames)).copy()
        return Forecast(tuple(ag.ids[i] for i in keep), types, ag.sizes[keep].reshape(-1, 2), poses, speeds)

    @staticmethod
    def with_explicit(
        obs: Observation,
        ids,
        poses: np.ndarray,
        num_frames: int,
        sizes: np.ndarray | None = None,
        types=None,
        cfg: ForecastConfig = ForecastConfig(),
        cv: Forecast | None = None,
    ) -> Forecast:
        """CV forecast of everyone, with explicit futures (A', F, 3) box-centre poses overriding the given ids.

        poses[:, 0] is now. Ids not in the observation need ``sizes`` (A', 2) and ``types`` (A',).
        Speeds of explicit agents are finite differences of their poses. Explicit agents are kept
        whatever their distance from the ego. ``cv``: ``constant_velocity(obs, num_frames, cfg)`` when the
        caller has it already (many explicit forecasts of one observation share it).
        """
        return Forecast.with_explicit_many(obs, ids, np.asarray(poses, float)[None], num_frames, sizes, types, cfg, cv)[
            0
        ]

    @staticmethod
    def with_explicit_many(
        obs: Observation,
        ids,
        poses: np.ndarray,
        num_frames: int,
        sizes: np.ndarray | None = None,
        types=None,
        cfg: ForecastConfig = ForecastConfig(),
        cv: Forecast | None = None,
    ) -> list[Forecast]:
        """``with_explicit`` for M futures (M, A', F, 3) of the same agents: one forecast each, equal to M calls
        (a tick builds 12 of them; the shared work is done once)."""
        ids = tuple(str(i) for i in ids)
        poses = np.asarray(poses, float)
        if poses.ndim != 4 or poses.shape[1] != len(ids) or poses.shape[3] != 3:
            raise ValueError(f"Forecast.with_explicit: poses must be (A'={len(ids)}, F, 3), got {poses.shape[1:]}")
        if poses.shape[2] != num_frames:
            raise ValueError(
                f"Forecast.with_explicit: explicit futures have {poses.shape[2]} frames, expected {num_frames} "
                "(index 0 = now, at DT)"
            )
        if not np.isfinite(poses).all():
            raise ValueError("Forecast.with_explicit: explicit futures contain NaN or infinite poses")
        if cv is None:
            cv = Forecast.constant_velocity(obs, num_frames, cfg)
        elif cv.num_frames != num_frames:
            raise ValueError(f"Forecast.with_explicit: cv has {cv.num_frames} frames, expected {num_frames}")
        index = {a: i for i, a in enumerate(obs.agents.ids)}
        exp_sizes = np.zeros((len(ids), 2))
        exp_types = []
        for j, a in enumerate(ids):
            if sizes is not None:
                exp_sizes[j] = sizes[j]
            elif a in index:
                exp_sizes[j] = obs.agents.sizes[index[a]]
            else:
                raise ValueError(f"Forecast.with_explicit: agent {a!r} is not observed; pass sizes and types")
            if types is not None:
                exp_types.append(AgentType(types[j]))
            elif a in index:
                exp_types.append(obs.agents.types[index[a]])
            else:
                raise ValueError(f"Forecast.with_explicit: agent {a!r} is not observed; pass sizes and types")
        if len(ids) and num_frames > 1:
            d = np.gradient(poses[..., :2], DT, axis=2)  # (M, A', F, 2)
            exp_speeds = np.hypot(d[..., 0], d[..., 1])
        else:
            exp_speeds = np.zeros(poses.shape[:3])
        explicit = set(ids)
        rest = [i for i, a in enumerate(cv.ids) if a not in explicit]
        all_ids = ids + tuple(cv.ids[i] for i in rest)
        all_types = tuple(exp_types) + tuple(cv.types[i] for i in rest)
        all_sizes = np.concatenate([exp_sizes, cv.sizes[rest]]).reshape(-1, 2)
        all_sizes.flags.writeable = False  # shared by the M forecasts
        rest_poses, rest_speeds = cv.poses[rest], cv.speeds[rest]
        return [
            Forecast(
                ids=all_ids,
                types=all_types,
                sizes=all_sizes,
                poses=np.concatenate([p, rest_poses]).reshape(-1, num_frames, 3),
                speeds=np.concatenate([v, rest_speeds]).reshape(-1, num_frames),
            )
            for p, v in zip(poses, exp_speeds)
        ]


def _nearby(obs: Observation, radius: float) -> np.ndarray:
    """Indices of agents valid now whose centre lies within radius of the ego centre."""
    ag = obs.agents
    if ag.num_agents == 0:
        return np.zeros(0, int)
    ego = obs.ego_state
    centre = rear_axle_to_center(ego[:2], ego[2], obs.ego_spec.rear_axle_to_center)
    dist = np.hypot(ag.xy[-1, :, 0] - centre[0], ag.xy[-1, :, 1] - centre[1])
    return np.flatnonzero(ag.valid[-1] & (dist <= radius))
