"""Anchor carry-over (issue 34): the previous tick's executed short-term segment, one tick on.

The paper's claim is that CoPlanner "maintains a consistent shared short-term segment". With fresh
anchors every tick the chosen anchor is re-drawn from scratch, and the group switch rate sits at its
chance level. ``CoPlannerConfig.carry_anchor`` puts the previous tick's chosen anchor, shifted by one
tick (0.1 s), into the next tick's anchor set in place of one fresh sample; it is pre-filtered and
scored with the others, so it survives only while it still wins.

Per generated row: frames 2..t_b of the previous anchor become frames 1..t_b - 1, the last frame is
extrapolated linearly, and frame 0 is the current pose. Agents that the previous tick did not
generate (new, or padding rows) continue at constant velocity from their current pose.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .datatypes import DT
from .geometry import wrap_angle


def carried_anchor(
    prev_anchor: np.ndarray,
    prev_ids: Sequence[str],
    ids: Sequence[str],
    now: np.ndarray,
    velocity: np.ndarray,
    tb_frames: int,
) -> np.ndarray:
    """World poses (A, tb_frames + 1, 3) of the carried anchor.

    prev_anchor (A', tb' + 1, 3): the previous tick's chosen anchor (frame 0 = that tick's now), rows
    named by prev_ids (row 0 the ego); ids (A,): this tick's generated rows (row 0 the ego, "" padding);
    now (A, 3) their current poses; velocity (A, 2) [m/s] world velocities for the constant-velocity rows.
    """
    prev_anchor = np.asarray(prev_anchor, float)
    if prev_anchor.ndim != 3 or prev_anchor.shape[1] < 3:
        raise ValueError(f"carried_anchor: previous anchor must be (A, >= 3 frames, 3), got {prev_anchor.shape}")
    t = np.arange(tb_frames + 1) * DT
    out = np.repeat(np.asarray(now, float)[:, None], tb_frames + 1, 1)
    out[..., :2] += np.asarray(velocity, float)[:, None] * t[None, :, None]
    index = {a: i for i, a in enumerate(prev_ids) if a}
    for j, a in enumerate(ids):
        i = 0 if j == 0 else index.get(a) if a else None
        if i is None:
            continue
        rows = prev_anchor[i, 2:]  # (tb' - 1, 3): previous frames 2.. = this tick's frames 1..
        step = rows[-1] - rows[-2]
        step[2] = wrap_angle(step[2])
        extra = max(0, tb_frames - len(rows))
        seg = np.concatenate([rows, rows[-1] + step * np.arange(1, extra + 1)[:, None]])[:tb_frames]
        out[j, 1:] = seg
    out[..., 2] = wrap_angle(out[..., 2])
    out[:, 0] = now
    return out
