"""Intelligent Driver Model: longitudinal acceleration towards a target speed behind a leader.

s* = s0 + v T + v (v - v_lead) / (2 sqrt(a_max b_max))
a  = a_max [1 - (v / v_target)^delta - (s* / gap)^2],  clipped to [-b_max, a_max]
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np


@dataclass(frozen=True)
class IDMConfig:
    min_gap: float = 1.0  # [m] s0
    headway: float = 1.5  # [s] T
    accel_max: float = 1.0  # [m/s^2]
    decel_max: float = 2.0  # [m/s^2]
    exponent: float = 4.0  # delta (nuPlan agents 4, PDM-Closed proposals 10)


AGENT_IDM = IDMConfig()  # nuPlan's reactive agents
PDM_IDM = IDMConfig(accel_max=1.5, decel_max=3.0, exponent=10.0)  # PDM-Closed proposals


def idm_accel(v, v_target, gap, v_lead, cfg: IDMConfig = AGENT_IDM) -> np.ndarray:
    """Acceleration [m/s^2] for speeds v (...), targets (...), bumper gaps (...) [m] and leader speeds (...)."""
    v = np.asarray(v, float)
    v_target = np.maximum(np.asarray(v_target, float), 1e-3)
    s_star = cfg.min_gap + v * cfg.headway + v * (v - v_lead) / (2.0 * np.sqrt(cfg.accel_max * cfg.decel_max))
    gap = np.maximum(np.asarray(gap, float), cfg.min_gap)
    a = cfg.accel_max * (1.0 - (np.abs(v) / v_target) ** cfg.exponent - (s_star / gap) ** 2)
    return np.clip(a, -cfg.decel_max, cfg.accel_max)


def idm_accel_scalar(v: float, v_target: float, gap: float, v_lead: float, cfg: IDMConfig = AGENT_IDM) -> float:
    """``idm_accel`` for Python floats (the planners' unroll loops call it thousands of times a second)."""
    v_target = max(v_target, 1e-3)
    s_star = cfg.min_gap + v * cfg.headway + v * (v - v_lead) / (2.0 * math.sqrt(cfg.accel_max * cfg.decel_max))
    gap = max(gap, cfg.min_gap)
    a = cfg.accel_max * (1.0 - (abs(v) / v_target) ** cfg.exponent - (s_star / gap) ** 2)
    return min(max(a, -cfg.decel_max), cfg.accel_max)


@numba.njit(cache=True)
def idm_accel_compiled(v, v_target, gap, v_lead, min_gap, headway, accel_max, decel_max, exponent):
    """``idm_accel_scalar`` for compiled loops (PDM's IDM unroll kernel), the config passed as numbers."""
    v_target = max(v_target, 1e-3)
    s_star = min_gap + v * headway + v * (v - v_lead) / (2.0 * math.sqrt(accel_max * decel_max))
    gap = max(gap, min_gap)
    a = accel_max * (1.0 - (abs(v) / v_target) ** exponent - (s_star / gap) ** 2)
    return min(max(a, -decel_max), accel_max)
