"""Baseline planners: log-replay expert, constant velocity, and IDM along the route."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .agents import box_extents_on_path, pick_leader
from .datatypes import DT, FUTURE_FRAMES, LightState, Observation, PlanResult, Scene, StateIndex
from .geometry import (
    arc_length,
    box_corners,
    center_to_rear_axle,
    interpolate_polyline,
    polyline_headings,
    project_to_dense_polyline,
    project_to_polyline,
)
from .idm import IDMConfig, idm_accel_scalar
from .observation import ego_states_from_log
from .route import lane_at, route_path


def constant_velocity_poses(state: np.ndarray, horizon: int = FUTURE_FRAMES) -> np.ndarray:
    """(horizon + 1, 3) rear-axle poses along the current heading at the current speed."""
    t = np.arange(horizon + 1) * DT
    v, h = state[StateIndex.VX], state[StateIndex.HEADING]
    return np.stack([state[0] + v * t * np.cos(h), state[1] + v * t * np.sin(h), np.full_like(t, h)], -1)


class ExpertPlanner:
    """Log replay: the logged ego future (rear axle) from the current time, tracked like any plan."""

    name = "expert"

    def reset(self, scene: Scene) -> None:
        self._states = ego_states_from_log(scene)
        self._start = scene.start_frame

    def plan(self, obs: Observation) -> PlanResult:
        f = self._start + obs.tick
        idx = np.arange(f, f + FUTURE_FRAMES + 1)
        n = len(self._states)
        poses = self._states[np.minimum(idx, n - 1)][:, :3].copy()
        past = idx >= n  # extrapolate at the last logged speed past the end of the log
        if past.any():
            last = self._states[-1]
            dt = (idx[past] - (n - 1)) * DT
            poses[past, 0] += last[StateIndex.VX] * dt * np.cos(last[StateIndex.HEADING])
            poses[past, 1] += last[StateIndex.VX] * dt * np.sin(last[StateIndex.HEADING])
        return PlanResult(poses, info={"source": "log"})


class ConstantVelocityPlanner:
    name = "constant-velocity"

    def reset(self, scene: Scene) -> None:
        pass

    def plan(self, obs: Observation) -> PlanResult:
        return PlanResult(constant_velocity_poses(obs.ego_state))


@dataclass(frozen=True)
class IDMPlannerConfig:
    idm: IDMConfig = IDMConfig(accel_max=1.0, decel_max=3.0, exponent=4.0)
    default_speed_limit: float = 15.0  # [m/s]
    lookahead: float = 80.0  # [m]


class IDMPlanner:
    """IDM along the route centerline: the leader is the nearest object in the corridor, or a red light."""

    name = "idm"

    def __init__(self, cfg: IDMPlannerConfig = IDMPlannerConfig()):
        self.cfg = cfg

    def reset(self, scene: Scene) -> None:
        self._path = route_path(scene.map, scene.route)
        self._cum = arc_length(self._path)
        self._heading = np.unwrap(polyline_headings(self._path))
        self._tree = cKDTree(self._path)
        # per path point: the lane it belongs to (speed limits and lights)
        self._lane_of = _lanes_along(scene, self._path)

    def plan(self, obs: Observation) -> PlanResult:
        cfg, spec = self.cfg, obs.ego_spec
        ego = obs.ego_state
        center = ego[:2] + spec.rear_axle_to_center * np.array([np.cos(ego[2]), np.sin(ego[2])])
        s0 = float(project_to_polyline(center[None], self._path)[0][0])
        k = int(np.clip(np.searchsorted(self._cum, s0), 0, len(self._path) - 1))
        lane = obs.map.lanes[self._lane_of[k]]
        v_target = lane.speed_limit or cfg.default_speed_limit

        ag = obs.agents
        now = ag.valid[-1]
        corners = box_corners(ag.xy[-1][now], ag.heading[-1][now], ag.sizes[now, 0], ag.sizes[now, 1])
        speeds = np.hypot(ag.velocity[-1][now, 0], ag.velocity[-1][now, 1])
        heads, vel = ag.heading[-1][now], ag.velocity[-1][now]
        stop = _red_light_stop(obs, self._path, self._cum, self._lane_of, s0 + spec.length / 2)

        s, v = s0, max(float(ego[StateIndex.VX]), 0.0)
        # other agents move at constant velocity over the unroll: project all their future boxes at once
        steps = np.arange(FUTURE_FRAMES + 1) * DT
        reach = s0 + v * steps[-1] + 0.5 * cfg.idm.accel_max * steps[-1] ** 2 + cfg.lookahead
        # only agents whose centre comes near the corridor can lead: test centres first (4x fewer points)
        centres = ag.xy[-1][now][None] + vel[None] * steps[:, None, None]  # (T+1, O, 2)
        if len(centres[0]):
            cs, cd = project_to_dense_polyline(centres.reshape(-1, 2), self._path, self._tree)
            cs, cd = cs.reshape(centres.shape[:2]), cd.reshape(centres.shape[:2])
            reach_d = spec.width / 2 + np.hypot(ag.sizes[now, 0], ag.sizes[now, 1]) / 2 + 0.5  # (O,)
            near = ((np.abs(cd) < reach_d) & (cs > s0 - 10.0) & (cs < reach)).any(0)
        else:
            near = np.zeros(0, bool)
        corners, speeds, heads, vel = corners[near], speeds[near], heads[near], vel[near]
        moved = corners[None] + (vel[None, :, None, :] * steps[:, None, None, None])  # (T+1, O', 4, 2)
        ext = box_extents_on_path(self._path, self._cum, s0 - 5.0, reach, moved, self._tree)  # 4 x (T+1, O')
        s_seq = np.zeros(FUTURE_FRAMES + 1)
        front_off = spec.length / 2
        for i in range(FUTURE_FRAMES + 1):
            s_seq[i] = s
            gap, v_lead = 1e3, v_target
            if len(speeds):
                h = float(np.interp(s, self._cum, self._heading))
                lead = pick_leader(
                    tuple(e[i] for e in ext), s, spec.length, spec.width / 2, cfg.lookahead, speeds, heads, h
                )
                if lead is not None:
                    gap, v_lead = lead
            if stop is not None and stop - (s + front_off) < gap:
                gap, v_lead = max(stop - (s + front_off), 0.0), 0.0
            a = idm_accel_scalar(v, v_target, gap, v_lead, cfg.idm)
            s += DT * v
            v = max(0.0, v + DT * a)
        poses = interpolate_polyline(self._path, s_seq, self._cum)
        rear = center_to_rear_axle(poses[:, :2], poses[:, 2], spec.rear_axle_to_center)
        return PlanResult(np.concatenate([rear, poses[:, 2:]], 1), info={"v_target": v_target})


def _lanes_along(scene: Scene, path: np.ndarray) -> list[str]:
    out, last = [], scene.route[0]
    h = np.arctan2(np.gradient(path[:, 1]), np.gradient(path[:, 0]))
    for p, hh in zip(path, h):
        lane = lane_at(scene.map, p, hh, candidates=set(scene.route)) or last
        out.append(lane)
        last = lane
    return out


def _red_light_stop(obs: Observation, path, cum, lane_of, front_s: float) -> float | None:
    """Arc length where the path enters a red (or yellow, if there is room to stop) lane ahead."""
    for k in range(1, len(path)):
        if cum[k] <= front_s:
            continue
        if lane_of[k] != lane_of[k - 1]:
            state = obs.traffic_lights.get(lane_of[k])
            if state is LightState.RED:
                return float(cum[k])
        if cum[k] > front_s + 80.0:
            break
    return None


PLANNERS = {
    "expert": ExpertPlanner,
    "constant-velocity": ConstantVelocityPlanner,
    "idm": IDMPlanner,
}
