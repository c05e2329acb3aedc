"""Track planned trajectories through LQR + kinematic bicycle (what PDM calls 'simulating' a proposal)."""

from __future__ import annotations

import numpy as np

from . import bicycle, lqr
from .datatypes import STATE_DIM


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
    plans = np.asarray(plans, float)
    if plans.ndim != 3 or plans.shape[-1] != 3:
        raise ValueError(f"plans must have shape (B, M, 3), got {plans.shape}")
    if not np.isfinite(plans).all():
        raise ValueError("plans contain NaN or infinite poses")
    b, m, _ = plans.shape
    steps = m - 1 if steps is None else steps
    state = np.broadcast_to(np.asarray(initial_state, float), (b, STATE_DIM)).copy()
    ref = lqr.fit_profiles(plans, lqr_cfg)
    out = np.empty((b, steps + 1, STATE_DIM))
    out[:, 0] = state
    for k in range(steps):
        accel, steer_rate = lqr.commands(state, ref, k, lqr_cfg)
        state = bicycle.propagate(state, accel, steer_rate, bicycle_cfg)
        out[:, k + 1] = state
    return out
