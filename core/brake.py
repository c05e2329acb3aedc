"""The emergency stop of both planners: rear-axle poses at the distances s(t) a braking ego travels.

The planners share the geometry (``brake_poses``) and differ only where their references do: the
distance profile and the path. CoPlanner stops at a constant deceleration (``stop_distances``) along
the route centreline when the ego is on it, so a stop in a bend stays in its lane. PDM-Closed holds
tuplan_garage's one-step speed command (``constant_speed_distances``; the speed may be < 0) straight
along the heading, as PDM does (spec §1.1 step 8).
"""

from __future__ import annotations

import numpy as np

from .datatypes import DT, FUTURE_FRAMES, StateIndex
from .geometry import wrap_angle
from .route import Path

BRAKE_PATH_OFFSET = 2.0  # [m] the stop follows the path within this lateral offset of it ...
BRAKE_PATH_HEADING = np.deg2rad(30.0)  # [rad] ... and this heading difference, else it is straight


def stop_distances(v0: float, decel: float, horizon: int = FUTURE_FRAMES) -> np.ndarray:
    """(horizon + 1,) distances [m] of a stop from speed v0 (< 0 counts as 0) at deceleration decel
    [m/s^2]: s = v0 t - decel t^2 / 2 until v = 0 at t = v0 / decel, then held at v0^2 / (2 decel)."""
    t = np.arange(horizon + 1) * DT
    v0 = max(float(v0), 0.0)
    t_stop = v0 / decel
    return np.where(t < t_stop, v0 * t - 0.5 * decel * t**2, 0.5 * v0 * t_stop)


def constant_speed_distances(speed: float, horizon: int = FUTURE_FRAMES) -> np.ndarray:
    """(horizon + 1,) distances [m] at a held speed [m/s]."""
    return speed * (np.arange(horizon + 1) * DT)


def brake_poses(state: np.ndarray, s: np.ndarray, path: Path | None = None) -> np.ndarray:
    """(len(s), 3) poses at distances s (s[0] = 0, s[-1] the furthest) from the ego's rear axle.

    Along ``path`` at the ego's current lateral offset when the ego is on it (offset <= BRAKE_PATH_OFFSET,
    heading within BRAKE_PATH_HEADING of the path's) and the path is long enough; otherwise straight along
    the heading, which is then held."""
    h = state[StateIndex.HEADING]
    if path is not None:
        s0 = float(path.project(state[None, :2])[0])
        ref = path.interpolate(np.array([s0]))[0]
        normal = np.array([-np.sin(ref[2]), np.cos(ref[2])])
        offset = float((state[:2] - ref[:2]) @ normal)
        along = abs(wrap_angle(h - ref[2])) <= BRAKE_PATH_HEADING
        if along and abs(offset) <= BRAKE_PATH_OFFSET and s0 + s[-1] <= path.length:
            poses = path.interpolate(s0 + s)  # (T + 1, 3)
            poses[:, :2] += offset * np.stack([-np.sin(poses[:, 2]), np.cos(poses[:, 2])], -1)
            poses[0] = state[:3]
            poses[:, 2] = h + np.unwrap(wrap_angle(poses[:, 2] - h))
            return poses
    return np.stack([state[0] + s * np.cos(h), state[1] + s * np.sin(h), np.full_like(s, h)], -1)
