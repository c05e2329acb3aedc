"""Analytic motion primitives: speed profiles, lateral blends, and tracks built from them.

All arrays are per frame (F,) at 10 Hz. Speeds are specified at an anchor frame (the scene's
start frame) so that the quantities a decision depends on are exactly the sampled parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..datatypes import DT, Track
from .roads import RoadRef

MOVING_SPEED = 0.3  # [m/s] below this the heading is held instead of read off the velocity


def smoothstep(u):
    """Cubic ease 0 -> 1 on u in [0, 1] (clipped)."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def quintic(u):
    """Quintic ease 0 -> 1 with zero velocity and acceleration at both ends."""
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10.0 - 15.0 * u + 6.0 * u * u)


@dataclass(frozen=True)
class SpeedChange:
    """Change speed to ``target`` [m/s] starting at ``frame``, peak acceleration ``accel`` [m/s^2] (> 0)."""

    frame: int
    target: float
    accel: float


def speed_profile(
    num_frames: int,
    anchor: int,
    v_anchor: float,
    history_accel: float = 0.0,
    changes: tuple[SpeedChange, ...] = (),
    settle_s: float = 1.0,
) -> np.ndarray:
    """(F,) speed: constant-accel ``history_accel`` up to the anchor, settling to constant over ``settle_s``,
    then the changes in order (each a cubic ease, so acceleration is continuous at its peak)."""
    t = (np.arange(num_frames) - anchor) * DT
    tau = np.clip(t, 0.0, settle_s)
    v = np.where(t <= 0, v_anchor + history_accel * t, v_anchor + history_accel * (tau - tau**2 / (2 * settle_s)))
    for ch in changes:
        v0 = v[min(ch.frame, num_frames - 1)]
        dur = max(1.5 * abs(ch.target - v0) / ch.accel, DT)
        u = (np.arange(num_frames) - ch.frame) * DT / dur
        v = np.where(np.arange(num_frames) >= ch.frame, v0 + (ch.target - v0) * smoothstep(u), v)
    return np.maximum(v, 0.0)


def integrate(v: np.ndarray, anchor: int, s_anchor: float) -> np.ndarray:
    """(F,) positions from speeds (trapezoid rule), equal to s_anchor at the anchor frame."""
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)])
    return s - s[anchor] + s_anchor


@dataclass(frozen=True)
class LateralMove:
    """Move to lateral offset ``target`` [m] starting at ``frame`` over ``duration`` [s] (quintic)."""

    frame: int
    target: float
    duration: float


def lateral_profile(num_frames: int, d0: float, moves: tuple[LateralMove, ...] = ()) -> np.ndarray:
    d = np.full(num_frames, float(d0))
    frames = np.arange(num_frames)
    for mv in moves:
        start = d[min(mv.frame, num_frames - 1)]
        u = (frames - mv.frame) * DT / mv.duration
        d = np.where(frames >= mv.frame, start + (mv.target - start) * quintic(u), d)
    return d


def _hold_heading(heading: np.ndarray, moving: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Heading where moving; elsewhere the last moving heading (or the next one, or the fallback)."""
    if moving.all():
        return heading
    if not moving.any():
        return fallback
    idx = np.arange(len(heading))
    last = np.maximum.accumulate(np.where(moving, idx, -1))
    nxt = np.minimum.accumulate(np.where(moving, idx, len(idx))[::-1])[::-1]
    src = np.where(last >= 0, last, nxt)
    return np.where(moving, heading, heading[src])


def track_from_xy(xy: np.ndarray, fallback_heading, valid: np.ndarray | None = None) -> Track:
    """Track (F frames) from centre positions (F, 2): velocity = central differences, heading along the motion.

    fallback_heading: scalar or (F,) heading used where the object never moves.
    """
    vel = np.gradient(xy, DT, axis=0)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    heading = np.arctan2(vel[:, 1], vel[:, 0])
    fallback = np.broadcast_to(np.asarray(fallback_heading, float), speed.shape)
    heading = _hold_heading(heading, speed > MOVING_SPEED, fallback)
    if valid is None:
        valid = np.ones(len(xy), bool)
    return Track(xy=xy, heading=np.angle(np.exp(1j * heading)), velocity=vel, valid=valid)


def track_on_ref(ref: RoadRef, s: np.ndarray, d: np.ndarray, direction: int = 1) -> Track:
    """Vehicle track at road coordinates s, d (F,); direction -1 drives against the reference.

    Stopped frames take the road heading so that a vehicle waiting in its lane faces along it.
    """
    xy = ref.to_world(s, d)
    road_h = ref.heading_at(s) + (0.0 if direction > 0 else np.pi)
    vel = np.gradient(xy, DT, axis=0)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    heading = np.where(speed > MOVING_SPEED, np.arctan2(vel[:, 1], vel[:, 0]), road_h)
    return Track(xy=xy, heading=np.angle(np.exp(1j * heading)), velocity=vel, valid=np.ones(len(s), bool))


def static_track(num_frames: int, xy, heading: float) -> Track:
    return Track(
        xy=np.tile(np.asarray(xy, float), (num_frames, 1)),
        heading=np.full(num_frames, float(heading)),
        velocity=np.zeros((num_frames, 2)),
        valid=np.ones(num_frames, bool),
    )
