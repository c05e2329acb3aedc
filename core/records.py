"""What one CoPlanner tick exposes to observers (the visual debugger logs these as they are).

All poses are world-frame [x, y, heading]. Generated agents: index 0 is the ego (rear axle), the
others are box centres of ``agent_ids[1:]``. Shapes use the legend of ``core.datatypes``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numba
import numpy as np


@dataclass(frozen=True, eq=False)
class DenoiseStep:
    """One reverse-diffusion step of one sampling stage.

    stage: "shared" (G_shared, K anchors) | "full" (G_full, K x N branches) | "regular".
    x_t, x0: world poses (B, A, T', 3) of the state after the step and of the model's x0 estimate, converted
    from the model-unit ``samples`` on first use: converting every step of a tick whole took ~20 ms, while the
    debugger logs only some frames' xy of the real agents (``denoise_xy``).
    """

    stage: str
    step: int
    num_steps: int
    h: float  # diffusion time in [0, 1]
    sigma: float  # noise level of x_t
    samples: tuple[np.ndarray, np.ndarray]  # (x_t, x0) in model units (B, A, T', D), float32
    to_world: Callable = field(repr=False)  # model units -> world poses, ``features.to_world``'s keywords

    @cached_property
    def x_t(self) -> np.ndarray:
        return self.to_world(self.samples[0]).astype(np.float32)

    @cached_property
    def x0(self) -> np.ndarray:
        return self.to_world(self.samples[1]).astype(np.float32)


def denoise_xy(steps: Sequence[DenoiseStep], which: str, agents, frames) -> np.ndarray:
    """World xy (S, B, len(agents), len(frames), 2) float32 of x_t or x0 (``which``; "both": (2, S, ...), x_t
    first) of consecutive steps of one stage, at those agent rows and frames only: equal to ``x_t`` / ``x0``
    there, in one conversion."""
    parts = {"x_t": (0,), "x0": (1,), "both": (0, 1)}.get(which)
    if parts is None:
        raise ValueError(f"denoise_xy: which must be 'x_t', 'x0' or 'both', got {which!r}")
    convert = steps[0].to_world
    if any(st.to_world is not convert for st in steps):
        raise ValueError("denoise_xy: the steps come from different ticks")
    agents, frames = np.asarray(agents, np.int64), np.asarray(frames, np.int64)
    B, A, T = steps[0].samples[0].shape[:3]
    if not (_within(agents, A) and _within(frames, T)):  # the kernel does not check bounds
        raise IndexError(f"denoise_xy: agents / frames out of range for samples of shape {(A, T)}")
    raw = np.empty((len(parts), len(steps), B, len(agents), len(frames), 2), steps[0].samples[0].dtype)
    for p, k in enumerate(parts):
        for s, st in enumerate(steps):
            _gather_xy(st.samples[k], agents, frames, raw[p, s])
    xy = convert(raw, agents=agents, frames=frames, heading=False).astype(np.float32)
    return xy if which == "both" else xy[0]


def _within(idx: np.ndarray, n: int) -> bool:
    return not len(idx) or (idx.min() >= 0 and idx.max() < n)


@numba.njit(cache=True)
def _gather_xy(src, agents, frames, out):
    """out[b, i, j] = src[b, agents[i], frames[j], :2]: numpy's fancy-index gather cost ~35 us a step in
    indexing set-up alone (40 steps a tick)."""
    for b in range(src.shape[0]):
        for i in range(agents.shape[0]):
            for j in range(frames.shape[0]):
                out[b, i, j, 0] = src[b, agents[i], frames[j], 0]
                out[b, i, j, 1] = src[b, agents[i], frames[j], 1]


@dataclass(frozen=True)
class TickRecord:
    """Every intermediate of one CoPlanner tick (paper Sec. IV, steps A-C and the two-stage score).

    anchors        (K, A, tb + 1, 3) shared segments, frame 0 = now
    prefilter      scorer result over [0, t_b] for the K ego anchors (one row per anchor)
    kept           (K,) bool, prefilter total > 0
    branches       (K, N, A, T + 1, 3) long-term completions (equal to the anchor up to t_b under pivot/direct)
    candidates     (K, N, T + 1, STATE_DIM) ego branches tracked through LQR + bicycle
    scores         per kept group k: scorer result of shape (N candidates, N futures) or None
    aggregate      (K, N) aggregated score of each candidate over its group's futures (NaN for dropped groups,
                   -inf for regular-strategy samples that failed their own pre-filter)
    (strategy "regular": anchors are the [0, t_b] prefixes of all K x N samples, each its own anchor, and
    prefilter / kept have K x N rows; single-stage "diffusion": no anchors, branches (1, K x N, ...), one
    (K x N,) CV-forecast score)
    chosen         (k, n) indices of the output plan, or None when no group was executable: an emergency
                   brake, or (refine on) the refine's proposal that replaced it (``refined`` holds it)
    """

    config: dict[str, Any]
    agent_ids: tuple[str, ...]
    anchors: np.ndarray
    prefilter: Any
    kept: np.ndarray
    branches: np.ndarray
    candidates: np.ndarray
    scores: tuple[Any, ...]
    aggregate: np.ndarray
    chosen: tuple[int, int] | None
    plan: np.ndarray  # (T + 1, 3) the output trajectory
    emergency_brake: bool = False
    reason: str = ""
    denoise: tuple[DenoiseStep, ...] = ()
    timings_ms: dict[str, float] = field(default_factory=dict)
    refined: Any = None  # refine stage result when enabled
