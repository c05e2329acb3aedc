"""Kinematic bicycle model with actuation lags (nuPlan's ``kinematic_bicycle.py`` constants).

State rows follow ``StateIndex`` (rear axle). Explicit Euler on the *old* speed, heading and
steering angle, as nuPlan does, after first-order lags on the commands:

    a'      = a + dt / (dt + tau_a) * (a_cmd - a)
    delta_f = delta + dt / (dt + tau_d) * (delta + dt * delta_dot_cmd - delta)
    x += dt v cos(theta);  y += dt v sin(theta);  theta += dt v tan(delta) / L
    v += dt a';  delta = clip(delta + dt * delta_dot', +-max_steer)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .datatypes import DT, StateIndex
from .geometry import wrap_angle


@dataclass(frozen=True)
class BicycleConfig:
    wheelbase: float = 3.089  # [m]
    max_steering: float = np.pi / 3  # [rad]
    accel_time_constant: float = 0.2  # [s] tau_a
    steering_time_constant: float = 0.05  # [s] tau_delta
    dt: float = DT  # [s]


def propagate(state: np.ndarray, accel_cmd, steering_rate_cmd, cfg: BicycleConfig = BicycleConfig()) -> np.ndarray:
    """One step for a batch: state (B, STATE_DIM), commands (B,) -> next state (B, STATE_DIM)."""
    s = np.atleast_2d(state)
    dt = cfg.dt
    x, y, th, v = s[:, StateIndex.X], s[:, StateIndex.Y], s[:, StateIndex.HEADING], s[:, StateIndex.VX]
    a, delta, yaw_rate_old = s[:, StateIndex.AX], s[:, StateIndex.STEERING], s[:, StateIndex.YAW_RATE]

    a_new = a + dt / (dt + cfg.accel_time_constant) * (np.asarray(accel_cmd) - a)
    delta_ideal = delta + dt * np.asarray(steering_rate_cmd)
    delta_f = delta + dt / (dt + cfg.steering_time_constant) * (delta_ideal - delta)
    steering_rate = (delta_f - delta) / dt

    out = np.zeros_like(s)
    out[:, StateIndex.X] = x + dt * v * np.cos(th)
    out[:, StateIndex.Y] = y + dt * v * np.sin(th)
    out[:, StateIndex.HEADING] = wrap_angle(th + dt * v * np.tan(delta) / cfg.wheelbase)
    v_new = v + dt * a_new
    delta_new = np.clip(delta + dt * steering_rate, -cfg.max_steering, cfg.max_steering)
    yaw_rate = v_new * np.tan(delta_new) / cfg.wheelbase
    out[:, StateIndex.VX] = v_new
    out[:, StateIndex.AX] = a_new
    out[:, StateIndex.STEERING] = delta_new
    out[:, StateIndex.STEERING_RATE] = steering_rate
    out[:, StateIndex.YAW_RATE] = yaw_rate
    out[:, StateIndex.YAW_ACCEL] = (yaw_rate - yaw_rate_old) / dt
    return out.reshape(np.shape(state))
