"""PDM-Closed (docs/spec/pdm-and-cls.md §1): IDM proposals along the route centerline, tracked, scored, best one executed.

One tick, as in tuplan_garage's planner (numbered like the spec):

  1. centerline   chain the route lanes' centerlines from the lane under the ego (iteration 0 only)
  2. context      drivable polygons, on-route lanes, red-light connectors (ScoringContext)
  3. forecast     constant-velocity boxes of the other agents, minus the ones already touched
  4. paths        centerline and copies offset by -1 / +1 m (iteration 0 only)
  5. IDM unroll   3 paths x 5 target-speed fractions = 15 proposals, leading agent every 2 steps
  6. simulate     LQR + kinematic bicycle over 4 s (tracking.simulate_plans)
  7. score        PDM scorer over [0, 4 s]; argmax, ties to the lowest index
  8. brake        emergency brake if the best proposal's at-fault collision is <= 2 s away at <= 5 m/s
  9. output       the chosen proposal's IDM unroll continued to 8 s (81 poses)

Steps 1 and 4 live in ``core.route`` (``route_centerline``, ``Path``), step 5 in ``core.proposals``
(``idm_unroll``). ``core.refine`` reuses steps 4-7 around any plan's path: other planners (CoPlanner
"w/ refine") let their plan compete with IDM speed variants and lateral offsets of itself under their
own (multi-future) score.

Deviations from PDM (documented): the route is a lane-id list, so the centerline is a chain of
route-lane successors instead of a Dijkstra over roadblocks; the step-1 leading-agent zero quirk
(spec §1.2) is not reproduced; the forecast hold is ``ForecastConfig.hold_steps`` (1 = none);
the IDM unroll runs to 8 s for all proposals at once (steps 5 and 9 share one loop).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from .brake import brake_poses, constant_speed_distances
from .datatypes import DT, FUTURE_FRAMES, Observation, PlanResult, Scene, StateIndex
from .forecast import Forecast, ForecastConfig
from .geometry import box_corners
from .proposals import ProposalConfig, idm_unroll
from .route import Path, lane_under, route_centerline, speed_limit_at
from .scorer import ScorerConfig, ScoringContext, score_candidates
from .tracking import simulate_plans


@dataclass(frozen=True)
class PDMClosedConfig:
    proposals: ProposalConfig = ProposalConfig()
    scorer: ScorerConfig = ScorerConfig()
    forecast: ForecastConfig = ForecastConfig()
    score_steps: int = 40  # [steps] 4 s proposals, simulated and scored
    output_steps: int = FUTURE_FRAMES  # [steps] 8 s output trajectory
    centerline_length: float = 400.0  # [m] max centerline length chained along the route
    brake_time: float = 2.0  # [s] emergency brake if the best at-fault collision is this close ...
    brake_max_speed: float = 5.0  # [m/s] ... and the ego is not faster than this (spec §1.1 step 8)
    brake_min_accel: float = -4.05  # [m/s^2] brake speed clip (the comfort bounds)
    brake_max_accel: float = 2.40  # [m/s^2]
    recompute_paths: bool = False  # PDM builds centerline and paths at iteration 0 only


# --------------------------------------------------------------------------------------------------
# 8. emergency brake


def emergency_brake_speed(state: np.ndarray, cfg: PDMClosedConfig = PDMClosedConfig()) -> float:
    """tuplan_garage's one-step speed command [m/s], held over the brake (core.brake); it may be < 0 (spec
    §1.1 step 8): above 0.2 m/s 1.1 (v + clip(-10 v)), else clip(-4 v - a)."""
    v, a = float(state[StateIndex.VX]), float(state[StateIndex.AX])
    if v > 0.2:
        return 1.1 * (v + np.clip(-10.0 * v, cfg.brake_min_accel, cfg.brake_max_accel))
    return np.clip(-4.0 * v - a, cfg.brake_min_accel, cfg.brake_max_accel)


# --------------------------------------------------------------------------------------------------
# the planner


def touching_ids(obs: Observation, forecast: Forecast, ctx: ScoringContext) -> set[str]:
    """Agents overlapping the real ego footprint now, and red-light connectors that contain it (spec §1.3)."""
    spec, st = obs.ego_spec, obs.ego_state
    centre = st[:2] + spec.rear_axle_to_center * np.array([np.cos(st[2]), np.sin(st[2])])
    ego = shapely.Polygon(box_corners(centre, st[2], spec.length, spec.width))
    out = set()
    if forecast.num_agents:
        boxes = box_corners(
            forecast.poses[:, 0, :2], forecast.poses[:, 0, 2], forecast.sizes[:, 0], forecast.sizes[:, 1]
        )
        out |= {forecast.ids[i] for i in np.flatnonzero(shapely.intersects(ego, shapely.polygons(boxes)))}
    out |= {k for k, g in ctx.red_lights.items() if shapely.contains(g, ego)}
    return out


class PDMClosedPlanner:
    """PDM-Closed; ``plan(obs).info``: proposals (15, 41, 3), states (15, 41, STATE_DIM), scores
    (ScoreResult of (15,) arrays), chosen (int), labels, centerline (P, 2)."""

    name = "pdm-closed"

    def __init__(self, cfg: PDMClosedConfig = PDMClosedConfig()):
        self.cfg = cfg
        self.reset(None)

    def reset(self, scene: Scene | None) -> None:
        self._centerline: np.ndarray | None = None
        self._paths: list[Path] | None = None
        self._lanes: tuple[str, ...] = ()
        self._collided: set[str] = set()  # persistent for the scenario (spec §1.3)

    def _ensure_paths(self, obs: Observation) -> None:
        cfg, pc = self.cfg, self.cfg.proposals
        if self._paths is None or cfg.recompute_paths:
            self._centerline, self._lanes = route_centerline(
                obs.map, obs.route, obs.ego_state, obs.ego_spec, cfg.centerline_length
            )
            base = Path.from_polyline(self._centerline, pc.path_spacing)
            self._paths = [base.offset(d, pc.path_spacing) for d in pc.lateral_offsets]

    def _unroll(self, obs: Observation, forecast: Forecast, ctx: ScoringContext):
        cfg, pc, state = self.cfg, self.cfg.proposals, obs.ego_state
        limit = speed_limit_at(obs.map, lane_under(obs.map, state[:2], state[2], self._lanes), pc.fallback_speed_limit)
        path_index = np.repeat(np.arange(len(self._paths)), len(pc.speed_fractions))
        v_target = np.tile(np.asarray(pc.speed_fractions) * limit, len(self._paths))
        poses = idm_unroll(
            self._paths,
            path_index,
            v_target,
            state,
            forecast,
            obs.ego_spec,
            cfg.output_steps,
            ctx.red_lights,
            sorted(self._collided),
            pc,
        )  # (P x S, output_steps + 1, 3)  fmt: skip
        labels = tuple(f"offset {d:+.0f} m, {f:.1f} x limit" for d in pc.lateral_offsets for f in pc.speed_fractions)
        return poses, labels, limit

    def refine_paths(self, obs: Observation) -> tuple[list[Path], tuple[str, ...]]:
        """PDM-Closed's route-centreline paths (3 lateral offsets) and their names, for a hybrid planner's
        refine stage (``refine(..., extra_paths=...)``). Updates this planner's state as ``plan`` does
        (paths from the first call; collided ids)."""
        if not np.isfinite(obs.ego_state).all():
            raise ValueError("pdm_closed: ego state is not finite")
        self._ensure_paths(obs)
        ctx = ScoringContext.from_observation(obs, self._centerline)
        forecast = Forecast.constant_velocity(obs, self.cfg.output_steps + 1, self.cfg.forecast)
        self._collided |= touching_ids(obs, forecast, ctx)
        return list(self._paths), tuple(f"centerline {d:+g} m" for d in self.cfg.proposals.lateral_offsets)

    @property
    def collided_ids(self) -> tuple[str, ...]:
        return tuple(sorted(self._collided))

    def plan(self, obs: Observation) -> PlanResult:
        cfg = self.cfg
        state = obs.ego_state
        if not np.isfinite(state).all():
            raise ValueError("pdm_closed: ego state is not finite")
        # 1. centerline and 4. paths (iteration 0 only, spec §1.1)
        self._ensure_paths(obs)
        # 2. context and 3. forecast
        ctx = ScoringContext.from_observation(obs, self._centerline)
        forecast = Forecast.constant_velocity(obs, cfg.output_steps + 1, cfg.forecast)
        self._collided |= touching_ids(obs, forecast, ctx)
        # 5. IDM unroll of 3 paths x 5 speeds (to 8 s; the first 4 s are the scored proposals)
        poses, labels, limit = self._unroll(obs, forecast, ctx)  # (15, 81, 3)
        # 6. simulate and 7. score over 4 s
        proposals = poses[:, : cfg.score_steps + 1]
        states = simulate_plans(state, proposals)
        scores = score_candidates(states, forecast, ctx, cfg.score_steps, sorted(self._collided), cfg.scorer)
        best = scores.best
        info = {
            "proposals": proposals,
            "states": states,
            "scores": scores,
            "chosen": best,
            "labels": labels,
            "centerline": self._centerline,
            "speed_limit": limit,
            "collided_ids": tuple(sorted(self._collided)),
        }
        # 8. emergency brake (spec §1.1 step 8)
        step = int(scores.collision_step[best])
        speed = float(np.hypot(state[StateIndex.VX], state[StateIndex.VY]))
        if step >= 0 and step * DT <= cfg.brake_time and speed <= cfg.brake_max_speed:
            reason = f"at-fault collision with {scores.collision_agent[best]} in {step * DT:.1f} s at {speed:.1f} m/s"
            brake = brake_poses(state, constant_speed_distances(emergency_brake_speed(state, cfg), cfg.output_steps))
            return PlanResult(brake, info, emergency_brake=True, reason=reason)
        # 9. the chosen proposal continued to 8 s
        return PlanResult(poses[best], info)
