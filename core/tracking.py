"""Track planned trajectories through LQR + kinematic bicycle (what PDM calls 'simulating' a proposal).

The rollout is sequential in time (each command depends on the state the previous one produced), so
the per-step loop runs in a numba kernel (``_track``): the same arithmetic as ``lqr.commands`` +
``bicycle.propagate``, which stay the readable reference (tests compare the two).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numba
import numpy as np

from . import bicycle, lqr
from .datatypes import STATE_DIM, StateIndex


def _setup(initial_state, plans, steps, lqr_cfg):
    """Validated plans -> (initial states (B, STATE_DIM), fitted references, steps)."""
    plans = np.asarray(plans, float)
    if plans.ndim != 3 or plans.shape[-1] != 3:
        raise ValueError(f"plans must have shape (B, M, 3), got {plans.shape}")
    if not np.isfinite(plans).all():
        raise ValueError("plans contain NaN or infinite poses")
    b, m, _ = plans.shape
    state = np.broadcast_to(np.asarray(initial_state, float), (b, STATE_DIM)).copy()
    return state, lqr.fit_profiles(plans, lqr_cfg), m - 1 if steps is None else steps


@lru_cache(maxsize=8)
def _kernel_constants(c: lqr.LQRConfig, bc: bicycle.BicycleConfig) -> tuple[np.ndarray, np.ndarray]:
    """The kernel's power sums and controller / vehicle constants (built once per configuration)."""
    params = [c.horizon, c.dt, c.q_longitudinal, c.r_longitudinal, *c.q_lateral, c.r_lateral, c.stopping_gain]
    params += [c.stopping_velocity, c.wheelbase, bc.wheelbase, bc.max_steering, bc.accel_time_constant]
    params += [bc.steering_time_constant, bc.dt]
    return np.array(lqr._power_sums(c.horizon)), np.array(params, float)


def simulate_plans(
    initial_state: np.ndarray,
    plans: np.ndarray,
    steps: int | None = None,
    lqr_cfg: lqr.LQRConfig = lqr.LQRConfig(),
    bicycle_cfg: bicycle.BicycleConfig = bicycle.BicycleConfig(),
) -> np.ndarray:
    """Roll the tracker along each plan from the current state.

    initial_state (STATE_DIM,) or (B, STATE_DIM); plans (B, M, 3) rear-axle poses at DT whose index 0 is
    now. Returns states (B, steps + 1, STATE_DIM), row 0 the initial state; steps defaults to M - 1.
    """
    state, ref, steps = _setup(initial_state, plans, steps, lqr_cfg)
    out = np.empty((len(state), steps + 1, STATE_DIM))
    power_sums, params = _kernel_constants(lqr_cfg, bicycle_cfg)
    poses, velocity, moments = (np.ascontiguousarray(x) for x in (ref.poses, ref.velocity, ref.moments))
    _track(state, poses, velocity, moments, out, power_sums, params)
    return out


def simulate_plans_reference(
    initial_state: np.ndarray,
    plans: np.ndarray,
    steps: int | None = None,
    lqr_cfg: lqr.LQRConfig = lqr.LQRConfig(),
    bicycle_cfg: bicycle.BicycleConfig = bicycle.BicycleConfig(),
) -> np.ndarray:
    """``simulate_plans`` written with the vectorised numpy ``lqr.commands`` / ``bicycle.propagate`` per step."""
    state, ref, steps = _setup(initial_state, plans, steps, lqr_cfg)
    out = np.empty((len(state), steps + 1, STATE_DIM))
    out[:, 0] = state
    for k in range(steps):
        accel, steer_rate = lqr.commands(state, ref, k, lqr_cfg)
        state = bicycle.propagate(state, accel, steer_rate, bicycle_cfg)
        out[:, k + 1] = state
    return out


_X, _Y, _H, _V = int(StateIndex.X), int(StateIndex.Y), int(StateIndex.HEADING), int(StateIndex.VX)
_AX, _ST, _STR = int(StateIndex.AX), int(StateIndex.STEERING), int(StateIndex.STEERING_RATE)
_YR, _YA = int(StateIndex.YAW_RATE), int(StateIndex.YAW_ACCEL)


@numba.njit(cache=True)
def _wrap(a):
    # numpy's float modulo (sign of the divisor), as geometry.wrap_angle
    return (a + math.pi) - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi)) - math.pi


@numba.njit(cache=True)
def _track(state0, poses, velocity, moments, out, ps, p):
    """out[b, k] = state after k steps of tracking reference b (the math of lqr.commands + bicycle.propagate)."""
    n = int(p[0])
    dt, q_lon, r_lon, q0, q1, q2, r_lat = p[1], p[2], p[3], p[4], p[5], p[6], p[7]
    stop_gain, stop_v, wb = p[8], p[9], p[10]
    b_wb, max_steer, tau_a, tau_d, b_dt = p[11], p[12], p[13], p[14], p[15]
    p1, p2, st1, skt1, st2, skt2, t1n, t2n = ps[0], ps[1], ps[2], ps[3], ps[4], ps[5], ps[6], ps[7]
    nb, m = velocity.shape
    steps = out.shape[1] - 1
    dim = out.shape[2]
    for b in range(nb):
        s = state0[b].copy()
        for j in range(dim):
            out[b, 0, j] = s[j]
        for k in range(steps):
            # --- LQR (lqr.commands)
            v0 = s[_V]
            v_ref = velocity[b, min(k + n, m - 1)]
            accel = -q_lon * n * dt * (v0 - v_ref) / ((n * dt) ** 2 * q_lon + r_lon)
            i = min(k, m - 1)
            dx, dy = s[_X] - poses[b, i, 0], s[_Y] - poses[b, i, 1]
            sin_r, cos_r = math.sin(poses[b, i, 2]), math.cos(poses[b, i, 2])
            x_lat = -dx * sin_r + dy * cos_r
            x_head = _wrap(s[_H] - poses[b, i, 2])
            x_steer = s[_ST]
            c = dt * accel
            vv, vc, cc = v0 * v0, v0 * c, c * c
            lin = n * v0 + c * t1n
            a01 = dt * lin
            a02 = dt**2 / wb * (vv * p1 + vc * (st1 + p2) + cc * skt1)
            a12 = dt / wb * lin
            b0 = dt**3 / wb * (vv * st1 + vc * (st2 + skt1) + cc * skt2)
            b1 = dt**2 / wb * (v0 * t1n + c * t2n)
            b2 = n * dt
            mo = moments[b, i]
            g0 = -(dt**2) * (vv * mo[2] + vc * (mo[3] + mo[4]) + cc * mo[5])
            g1 = -dt * (v0 * mo[0] + c * mo[1])
            e_lat = x_lat + a01 * x_head + a02 * x_steer + g0
            e_head = _wrap(x_head + a12 * x_steer + g1)
            e_steer = _wrap(x_steer)
            num = b0 * q0 * e_lat + b1 * q1 * e_head + b2 * q2 * e_steer
            den = q0 * b0**2 + q1 * b1**2 + q2 * b2**2 + r_lat
            steer_cmd = -num / den
            if v_ref <= stop_v and v0 <= stop_v:
                accel = -stop_gain * (v0 - v_ref)
                steer_cmd = 0.0
            # --- kinematic bicycle (bicycle.propagate)
            th, a, delta, yaw_old = s[_H], s[_AX], s[_ST], s[_YR]
            a_new = a + b_dt / (b_dt + tau_a) * (accel - a)
            delta_ideal = delta + b_dt * steer_cmd
            delta_f = delta + b_dt / (b_dt + tau_d) * (delta_ideal - delta)
            steering_rate = (delta_f - delta) / b_dt
            x_new = s[_X] + b_dt * v0 * math.cos(th)
            y_new = s[_Y] + b_dt * v0 * math.sin(th)
            h_new = _wrap(th + b_dt * v0 * math.tan(delta) / b_wb)
            v_new = v0 + b_dt * a_new
            delta_new = min(max(delta + b_dt * steering_rate, -max_steer), max_steer)
            yaw_rate = v_new * math.tan(delta_new) / b_wb
            for j in range(dim):
                s[j] = 0.0
            s[_X], s[_Y], s[_H], s[_V] = x_new, y_new, h_new, v_new
            s[_AX], s[_ST], s[_STR] = a_new, delta_new, steering_rate
            s[_YR], s[_YA] = yaw_rate, (yaw_rate - yaw_old) / b_dt
            for j in range(dim):
                out[b, k + 1, j] = s[j]
