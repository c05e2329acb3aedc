"""Savitzky-Golay comfort checks, in the PDM flavour (docs/spec/pdm-and-cls.md §2.3) and the nuPlan flavour (spec §4.2).

Signals are batched (B, n) at dt; every check must hold at every frame with strict inequalities;
filters are ``scipy.signal.savgol_filter`` with mode "interp", results rounded to 8 decimals.

Windows longer than the signal are shortened to n (and to an odd length where the spec's
window is n itself); a check whose window would not exceed its polynomial order passes (too few
frames to judge).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.signal import savgol_filter

from .datatypes import DT


@dataclass(frozen=True)
class ComfortConfig:
    """Bounds and filter windows; defaults are PDM's (spec §2.3)."""

    min_lon_accel: float = -4.05  # [m/s^2]
    max_lon_accel: float = 2.40  # [m/s^2]
    max_abs_lat_accel: float = 4.89  # [m/s^2]
    max_abs_jerk: float = 8.37  # [m/s^3] magnitude
    max_abs_lon_jerk: float = 4.13  # [m/s^3]
    max_abs_yaw_rate: float = 0.95  # [rad/s]
    max_abs_yaw_accel: float = 1.93  # [rad/s^2]
    accel_window: int = 41  # [frames] accel smoothing; PDM uses n = 41 (capped at n)
    accel_window_odd: bool = True  # PDM's window stands for n: shorter signals get the odd length <= n
    jerk_smooth_window: int = 8  # [frames] accel smoothing before differentiation
    jerk_window: int = 41  # [frames] SG derivative window for jerk (capped at n, made odd)
    yaw_window: int = 5  # [frames]
    centre_offset: float = 0.0  # [m] nuPlan evaluates lon accel at the box centre (1.461); PDM at the rear axle


PDM_COMFORT = ComfortConfig()
NUPLAN_COMFORT = ComfortConfig(accel_window=8, accel_window_odd=False, jerk_window=15, centre_offset=1.461)

CHECKS = ("lon_accel", "lat_accel", "jerk", "lon_jerk", "yaw_rate", "yaw_accel")


def _window(w: int, n: int, poly: int, odd: bool) -> int | None:
    w = min(w, n)
    if odd and w % 2 == 0:
        w -= 1
    return w if w > poly else None


@lru_cache(maxsize=64)
def _sg_matrix(n: int, w: int, poly: int, deriv: int, dt: float) -> np.ndarray:
    """(n, n) linear operator of savgol_filter(mode="interp") on length-n signals (it is linear in x)."""
    return savgol_filter(np.eye(n), w, poly, deriv=deriv, delta=dt, axis=-1, mode="interp")  # row i = response to e_i


def _sg(x: np.ndarray, w: int | None, poly: int, deriv: int = 0, dt: float = DT) -> np.ndarray | None:
    if w is None:
        return None
    return np.round(x @ _sg_matrix(x.shape[-1], w, poly, deriv, float(dt)), 8)


def _within(x: np.ndarray | None, lo: float, hi: float, batch: int) -> np.ndarray:
    if x is None:
        return np.ones(batch, bool)
    return ((x > lo) & (x < hi)).all(-1)


def comfort_checks(
    ax: np.ndarray,
    ay: np.ndarray,
    heading: np.ndarray,
    yaw_rate: np.ndarray | None = None,
    yaw_accel: np.ndarray | None = None,
    cfg: ComfortConfig = PDM_COMFORT,
    dt: float = DT,
) -> dict[str, np.ndarray]:
    """Per-check pass flags (B,) bool for signals (B, n): rear-axle ax, ay [m/s^2], heading [rad].

    yaw_rate, yaw_accel (B, n) are only needed when ``cfg.centre_offset`` != 0 (nuPlan's centre ax).
    Returns {check name: (B,) bool} for every name in ``CHECKS``.
    """
    ax, ay, heading = (np.atleast_2d(np.asarray(v, float)) for v in (ax, ay, heading))
    b, n = ax.shape
    lon = ax
    if cfg.centre_offset:
        # spec §4.2: centre ax = ax_rear + d (omega^2 + alpha), as nuPlan's state extractor writes it.
        lon = ax + cfg.centre_offset * (np.asarray(yaw_rate) ** 2 + np.asarray(yaw_accel))
    w_acc = _window(cfg.accel_window, n, 2, odd=cfg.accel_window_odd)
    w_smooth = _window(cfg.jerk_smooth_window, n, 2, odd=False)
    w_jerk = _window(cfg.jerk_window, n, 2, odd=True)
    w_yaw = _window(cfg.yaw_window, n, 3, odd=True)
    w_yaw2 = _window(cfg.yaw_window, n, 2, odd=True)
    unwrapped = np.unwrap(heading, axis=-1)
    mag = np.hypot(ax, ay)

    def jerk(sig):
        smooth = _sg(sig, w_smooth, 2)
        return None if smooth is None else _sg(smooth, w_jerk, 2, deriv=1, dt=dt)

    return {
        "lon_accel": _within(_sg(lon, w_acc, 2), cfg.min_lon_accel, cfg.max_lon_accel, b),
        "lat_accel": _within(_sg(ay, w_acc, 2), -cfg.max_abs_lat_accel, cfg.max_abs_lat_accel, b),
        "jerk": _within(jerk(mag), -cfg.max_abs_jerk, cfg.max_abs_jerk, b),
        "lon_jerk": _within(jerk(lon), -cfg.max_abs_lon_jerk, cfg.max_abs_lon_jerk, b),
        "yaw_rate": _within(_sg(unwrapped, w_yaw2, 2, 1, dt), -cfg.max_abs_yaw_rate, cfg.max_abs_yaw_rate, b),
        "yaw_accel": _within(_sg(unwrapped, w_yaw, 3, 2, dt), -cfg.max_abs_yaw_accel, cfg.max_abs_yaw_accel, b),
    }


def is_comfortable(checks: dict[str, np.ndarray]) -> np.ndarray:
    """(B,) bool: every check passed."""
    return np.logical_and.reduce([checks[k] for k in CHECKS])
