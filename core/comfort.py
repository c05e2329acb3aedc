"""Savitzky-Golay comfort checks, in the PDM flavour (docs/spec/pdm-and-cls.md §2.3) and the nuPlan flavour (spec §4.2).

Signals are batched (B, n) at dt; every check must hold at every frame with strict inequalities;
filters are ``scipy.signal.savgol_filter`` with mode "interp" (its linear operator rebuilt in numpy: importing
scipy.signal costs ~0.8 s of every start-up), results rounded to 8 decimals.

Windows longer than the signal are shortened to n (and to an odd length where the spec's
window is n itself); a check whose window would not exceed its polynomial order passes (too few
frames to judge).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from math import factorial

import numpy as np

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
    """(n, n) linear operator M of scipy's savgol_filter(x, w, poly, deriv, delta=dt, mode="interp") on length-n
    signals: filtered = x @ M (column j = output frame j). Equal to scipy's to ~1e-12 (tests/test_comfort_filter.py).

    Interior frames: the least-squares polynomial fit over the window around the frame, its deriv-th derivative
    at the window centre (an even window has its centre half a frame before the frame, and starts h - 1 frames
    before it). The first and last w // 2 frames ("interp"): one fit over the first / last w frames, evaluated
    at each of those frames."""
    h = w // 2
    powers = np.arange(poly + 1)
    centre = h - 0.5 if w % 2 == 0 else float(h)
    weights = np.linalg.pinv((np.arange(w) - centre)[:, None] ** powers)[deriv] * (factorial(deriv) / dt**deriv)
    M = np.zeros((n, n))
    before = h - 1 if w % 2 == 0 else h  # window frames before the output frame
    for j in range(h, n - h):
        M[j - before : j - before + w, j] = weights
    fit = np.linalg.pinv(np.arange(w, dtype=float)[:, None] ** powers)  # (poly + 1, w) polynomial coefficients
    rate = np.array([factorial(k) / factorial(k - deriv) if k >= deriv else 0.0 for k in powers]) / dt**deriv
    shift = np.maximum(powers - deriv, 0)

    def at(t: float) -> np.ndarray:  # (w,) the fit's deriv-th derivative at window position t
        return (rate * float(t) ** shift) @ fit

    for i in range(h):
        M[:w, i] = at(i)
        M[n - w :, n - h + i] = at(w - h + i)
    return M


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
