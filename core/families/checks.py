"""Validator of the logged expert: is it good driving by nuPlan's closed-loop criteria?

``check_expert(scene)`` returns a list of one-line problems (empty: the expert is fine). It is run
on every generated scene (generation retries until it passes) and on every curated file.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from scipy.spatial import cKDTree

from ..datatypes import DT, LightState, Scene
from ..geometry import box_corners, resample_polyline


@dataclass(frozen=True)
class CheckConfig:
    collision_margin: float = 0.25  # [m] the ego box is inflated by this on every side
    drivable_tolerance: float = 0.1  # [m] corners may stick out this far (nuPlan allows 0.3)
    speed_tolerance: float = 0.1  # [m/s] over the lane's speed limit
    accel_max: float = 2.4  # [m/s^2] nuPlan comfort bounds (strict)
    decel_max: float = 4.05  # [m/s^2]
    jerk_max: float = 4.0  # [m/s^3]
    yaw_rate_max: float = 0.95  # [rad/s]
    lat_accel_max: float = 4.0  # [m/s^2]
    smooth_frames: int = 5  # moving-average window before differentiating (nuPlan uses SG filters)
    min_headway_s: float = 1.0  # [s] time gap to the leader in the ego's own path
    headway_min_speed: float = 1.0  # [m/s] headway only checked above this ego speed
    heading_tolerance: float = 0.25  # [rad] heading vs direction of motion for a moving ego
    velocity_tolerance: float = 0.3  # [m/s] logged velocity vs finite difference of positions


def _smooth(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1 or len(x) < n:
        return x
    pad = np.concatenate([np.full(n // 2, x[0]), x, np.full(n - 1 - n // 2, x[-1])])
    return np.convolve(pad, np.ones(n) / n, mode="valid")


def _boxes_overlap(c1: np.ndarray, c2: np.ndarray) -> np.ndarray:
    """Separating-axis test for convex quads c1, c2 (..., 4, 2) -> (...) bool."""
    overlap = np.ones(c1.shape[:-2], bool)
    for c in (c1, c2):
        for e in range(2):
            axis = c[..., e + 1, :] - c[..., e, :]
            axis = np.stack([-axis[..., 1], axis[..., 0]], -1)
            p1 = np.einsum("...kj,...j->...k", c1, axis)
            p2 = np.einsum("...kj,...j->...k", c2, axis)
            overlap &= (p1.max(-1) >= p2.min(-1)) & (p2.max(-1) >= p1.min(-1))
    return overlap


def comfort_signals(scene: Scene, cfg: CheckConfig = CheckConfig()) -> dict[str, np.ndarray]:
    """(F,) longitudinal accel, jerk, yaw rate and lateral accel of the logged ego centre."""
    tr = scene.ego.track
    heading = np.unwrap(tr.heading)
    v_lon = np.cos(heading) * tr.velocity[:, 0] + np.sin(heading) * tr.velocity[:, 1]
    accel = _smooth(np.gradient(_smooth(v_lon, cfg.smooth_frames), DT), cfg.smooth_frames)
    jerk = _smooth(np.gradient(accel, DT), cfg.smooth_frames)
    yaw_rate = _smooth(np.gradient(heading, DT), cfg.smooth_frames)
    return {"accel": accel, "jerk": jerk, "yaw_rate": yaw_rate, "lat_accel": v_lon * yaw_rate, "speed": v_lon}


def check_expert(scene: Scene, cfg: CheckConfig = CheckConfig()) -> list[str]:
    """Problems with the logged ego (empty list: fine). One line each, naming frame and quantity."""
    problems: list[str] = []
    tr, spec = scene.ego.track, scene.ego_spec
    F = tr.num_frames
    ego_c = box_corners(
        tr.xy, tr.heading, spec.length + 2 * cfg.collision_margin, spec.width + 2 * cfg.collision_margin
    )
    # 1. collisions with every agent, whenever it is valid
    reach_e = np.hypot(spec.length, spec.width) / 2 + cfg.collision_margin * 1.5
    for a in scene.agents:
        # only frames where the bounding circles touch can overlap
        near = np.hypot(*(a.track.xy - tr.xy).T) <= reach_e + np.hypot(a.length, a.width) / 2
        near &= a.track.valid
        if not near.any():
            continue
        c = box_corners(a.track.xy[near], a.track.heading[near], a.length, a.width)
        hit = np.zeros(F, bool)
        hit[near] = _boxes_overlap(ego_c[near], c)
        if hit.any():
            problems.append(f"collision with {a.id} at frame {int(np.argmax(hit))}")
    # 2. drivable area: all four corners inside lanes or drivable areas
    # a corner is fine inside the union of lanes and drivable areas (cached on the map, shared by
    # both outcomes of a scene), or within the tolerance of it
    area = scene.map.drivable_union
    shapely.prepare(area)
    corners = box_corners(tr.xy, tr.heading, spec.length, spec.width).reshape(-1, 2)
    ok = shapely.contains_xy(area, corners[:, 0], corners[:, 1])
    if not ok.all():
        out = np.nonzero(~ok)[0]
        ok[out] = shapely.distance(area, shapely.points(corners[out])) <= cfg.drivable_tolerance
    inside = ok.reshape(F, 4).all(1)
    if not inside.all():
        problems.append(f"off the drivable area at frame {int(np.argmin(inside))}")
    # 3. speed limits of the lanes under the ego centre
    sig = comfort_signals(scene, cfg)
    speed = np.hypot(tr.velocity[:, 0], tr.velocity[:, 1])
    limit = np.full(F, -np.inf)  # the highest limit among the lanes containing the centre
    for lane in scene.map.lanes.values():
        poly = lane.polygon
        shapely.prepare(poly)
        inside_lane = shapely.contains_xy(poly, tr.xy[:, 0], tr.xy[:, 1])
        limit[inside_lane] = np.maximum(limit[inside_lane], np.inf if lane.speed_limit is None else lane.speed_limit)
    limit[limit == -np.inf] = np.inf
    over = speed > limit + cfg.speed_tolerance
    if over.any():
        f = int(np.argmax(over))
        problems.append(f"speed {speed[f]:.2f} m/s over the limit {limit[f]:.2f} m/s at frame {f}")
    # 4. comfort
    for name, lo, hi in (
        ("accel", -cfg.decel_max, cfg.accel_max),
        ("jerk", -cfg.jerk_max, cfg.jerk_max),
        ("yaw_rate", -cfg.yaw_rate_max, cfg.yaw_rate_max),
        ("lat_accel", -cfg.lat_accel_max, cfg.lat_accel_max),
    ):
        bad = (sig[name] <= lo) | (sig[name] >= hi)
        if bad.any():
            f = int(np.argmax(bad))
            problems.append(f"{name} {sig[name][f]:.2f} out of ({lo}, {hi}) at frame {f}")
    # 5. kinematic consistency: velocity matches positions, heading follows the motion
    fd = np.gradient(tr.xy, DT, axis=0)
    if np.abs(fd - tr.velocity).max() > cfg.velocity_tolerance:
        problems.append("velocity inconsistent with positions")
    moving = speed > 1.0
    dir_err = np.abs(np.angle(np.exp(1j * (np.arctan2(tr.velocity[:, 1], tr.velocity[:, 0]) - tr.heading))))
    if (dir_err[moving] > cfg.heading_tolerance).any():
        problems.append("heading not along the motion")
    if (sig["speed"] < -0.05).any():
        problems.append("ego drives backwards")
    # 6. time headway to the leader along the ego's own driven path
    problems += _headway_problems(scene, cfg)
    # 7. red lights: the front bumper must not cross a red stop line
    problems += _red_light_problems(scene)
    return problems


def _headway_problems(scene: Scene, cfg: CheckConfig) -> list[str]:
    tr, spec = scene.ego.track, scene.ego_spec
    path = resample_polyline(
        np.concatenate([tr.xy, tr.xy[-1:] + 80 * np.array([np.cos(tr.heading[-1]), np.sin(tr.heading[-1])])]), 0.5
    )
    if len(path) < 3:
        return []
    seg = np.diff(path, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    h = np.arctan2(seg[:, 1], seg[:, 0])
    h = np.concatenate([h, h[-1:]])
    tree = cKDTree(path)

    def proj(p):
        _, i = tree.query(p)
        r = p - path[i]
        c, s = np.cos(h[i]), np.sin(h[i])
        return cum[i] + r[..., 0] * c + r[..., 1] * s, c * r[..., 1] - s * r[..., 0], h[i]

    s_e, _, _ = proj(tr.xy)
    speed = np.hypot(tr.velocity[:, 0], tr.velocity[:, 1])
    out = []
    for a in scene.agents:
        s_a, d_a, h_a = proj(a.track.xy)
        aligned = np.abs(np.angle(np.exp(1j * (a.track.heading - h_a)))) < np.pi / 4
        lead = a.track.valid & aligned & (np.abs(d_a) < (spec.width + a.width) / 2) & (s_a > s_e)
        gap = s_a - s_e - (spec.length + a.length) / 2
        bad = lead & (speed > cfg.headway_min_speed) & (gap < cfg.min_headway_s * speed)
        if bad.any():
            f = int(np.argmax(bad))
            out.append(f"headway {gap[f] / speed[f]:.2f} s to {a.id} at frame {f}")
    return out


def _red_light_problems(scene: Scene) -> list[str]:
    tr, spec = scene.ego.track, scene.ego_spec
    front = tr.xy + spec.length / 2 * np.stack([np.cos(tr.heading), np.sin(tr.heading)], -1)
    out = []
    for stop in scene.map.stop_lines:
        states = scene.traffic_lights.get(stop.lane_id)
        if states is None or stop.lane_id not in scene.route:
            continue
        lane = scene.map.lanes[stop.lane_id]
        mid = stop.points.mean(0)
        d = lane.centerline[1] - lane.centerline[0]
        d = d / np.linalg.norm(d)
        u = (front - mid) @ d
        lat = np.abs((front - mid) @ np.array([-d[1], d[0]]))
        cross = np.nonzero((u[:-1] < 0) & (u[1:] >= 0) & (lat[1:] < 4.0))[0] + 1
        for f in cross:
            if states[f] is LightState.RED:
                out.append(f"ran the red light of {stop.lane_id} at frame {f}")
    return out
