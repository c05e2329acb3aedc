"""What the expert perceives: the agents in its path frame, and their constant-velocity conflicts.

``agents_in_path`` turns world tracks into (F, A) arrays along the ego path: arc length, lateral
offset (relative to the preset nudge), their rates, whether the agent drives along the path, and,
for crossing or oncoming agents, when their constant-velocity (CV) prediction enters and leaves
the ego corridor and where along the path that zone lies.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from ..datatypes import DT, AgentType
from .roads import RoadRef

if TYPE_CHECKING:
    from .expert import EgoTask, ExpertConfig


def project(path: RoadRef, tree: cKDTree, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Path coordinates (s, d) of points (..., 2) via the nearest path vertex and its tangent."""
    flat = pts.reshape(-1, 2)
    _, i = tree.query(flat)
    h = path.heading[i]
    r = flat - path.xy[i]
    c, sn = np.cos(h), np.sin(h)
    s = path.s[i] + r[:, 0] * c + r[:, 1] * sn
    d = c * r[:, 1] - sn * r[:, 0]
    return s.reshape(pts.shape[:-1]), d.reshape(pts.shape[:-1])


@dataclass
class PathAgents:
    """Agents in the path frame, (F, A) arrays, converted to lists for the scalar loop."""

    s: list
    d: list  # lateral offset relative to the preset nudge at the agent's s
    vs: list
    vd: list
    aligned: list
    tin: list
    tout: list
    z0: list
    z1: list
    length: list
    width: list


def agents_in_path(task: EgoTask, tree: cKDTree, cfg: ExpertConfig) -> PathAgents:
    F, path = task.num_frames, task.path
    A = len(task.agents)
    xy = np.stack([a.track.xy for a in task.agents], 1) if A else np.zeros((F, 0, 2))  # (F, A, 2)
    vel = np.stack([a.track.velocity for a in task.agents], 1) if A else np.zeros((F, 0, 2))
    head = np.stack([a.track.heading for a in task.agents], 1) if A else np.zeros((F, 0))
    valid = np.stack([a.track.valid for a in task.agents], 1) if A else np.zeros((F, 0), bool)
    nudge = task.nudge if task.nudge is not None else np.zeros_like(path.s)
    s, d_abs = project(path, tree, xy)
    d = d_abs - np.interp(s, path.s, nudge)
    vs = np.gradient(s, DT, axis=0) if F > 1 else np.zeros_like(s)
    vd = np.gradient(d, DT, axis=0) if F > 1 else np.zeros_like(d)
    vd_abs = np.gradient(d_abs, DT, axis=0) if F > 1 else np.zeros_like(d)
    dh = np.angle(np.exp(1j * (head - path.heading_at(s))))
    speed = np.hypot(vel[..., 0], vel[..., 1])
    is_static = np.array([a.type is AgentType.STATIC for a in task.agents], bool)
    aligned = (np.abs(dh) < np.pi / 4) | (speed < 0.2) & is_static[None]
    # crossing / oncoming agents: when does their CV prediction enter the ego corridor? Sampled by
    # distance along the velocity line, so the zone's extent does not grow as the agent comes closer
    inf = np.full((F, A), np.inf)
    tin, tout, z0, z1 = inf.copy(), inf.copy(), inf.copy(), inf.copy()
    widths = np.array([a.width for a in task.agents])
    lengths = np.array([a.length for a in task.agents])
    # samples along the longest possible line (conflict_zone_reach), ~conflict_spacing apart, at least 8;
    # not along each track's longest line: its top speed may lie after a decision, and the count set the
    # zone's resolution before it (the expert's past then differed between outcomes)
    m = int(np.clip(np.ceil(cfg.conflict_zone_reach / cfg.conflict_spacing), 8, cfg.conflict_samples))
    frac = np.linspace(0.0, 1.0, m)  # (M,)
    for j in (j for j in range(A) if not aligned[:, j].all()):
        reach_max = min(float(speed[:, j].max()) * cfg.conflict_zone_horizon_s, cfg.conflict_zone_reach)
        if np.abs(d_abs[:, j]).min() > reach_max + task.width + widths[j] + cfg.conflict_lat_margin:
            continue  # never comes near the path
        key = (id(task.agents[j].track), F)
        if task.cache is not None and key in task.cache:
            tin[:, j], tout[:, j], z0[:, j], z1[:, j] = task.cache[key]
            continue
        # evaluated every conflict_every frames and held in between (times counted down)
        rows = np.arange(0, F, cfg.conflict_every)
        if task.path_frame_prediction:  # roads: extrapolate (s, d), so oncoming cars follow the curve
            v = np.maximum(np.hypot(vs[rows, j], vd_abs[rows, j]), 1e-3)  # (R,)
        else:
            v = np.maximum(speed[rows, j], 1e-3)
        reach = np.minimum(v * cfg.conflict_zone_horizon_s, cfg.conflict_zone_reach)  # (R,) [m]
        r = reach[:, None] * frac[None]  # (R, M) distance along the line
        taus = r / v[:, None]
        if task.path_frame_prediction:
            sp = s[rows, j, None] + vs[rows, j, None] * taus
            dp = d_abs[rows, j, None] + vd_abs[rows, j, None] * taus
        else:
            unit = vel[rows, j] / v[:, None]
            sp, dp = project(path, tree, xy[rows, j, None, :] + unit[:, None, :] * r[..., None])  # (R, M)
        dp = dp - np.interp(sp, path.s, nudge)
        thr = (task.width + widths[j]) / 2 + cfg.conflict_lat_margin
        zone = (np.abs(dp) < thr) & (sp > path.s[0] - 5) & valid[rows, j, None]  # (R, M)
        inside = zone & (taus <= cfg.conflict_horizon_s)
        any_in = inside.any(1)
        ri = np.arange(len(rows))
        first = np.argmax(inside, 1)
        last = inside.shape[1] - 1 - np.argmax(inside[:, ::-1], 1)
        step = reach / max(m - 1, 1) / v
        c_in = np.where(any_in, taus[ri, first], np.inf)
        c_out = np.where(any_in & ~zone[:, -1], taus[ri, last] + step, np.inf)
        c_out = np.where(any_in & (speed[rows, j] < 0.2), np.inf, c_out)  # standing in the way
        c_z0 = np.where(any_in, np.where(zone, sp, np.inf).min(1) - lengths[j] / 2, np.inf)
        c_z1 = np.where(any_in, np.where(zone, sp, -np.inf).max(1) + lengths[j] / 2, np.inf)
        src = np.arange(F) // cfg.conflict_every
        age = (np.arange(F) - rows[src]) * DT
        tin[:, j] = np.where(c_in[src] > 0, np.maximum(c_in[src] - age, 1e-3), 0.0)
        tout[:, j] = np.maximum(c_out[src] - age, 1e-3)
        z0[:, j], z1[:, j] = c_z0[src], c_z1[src]
        if task.cache is not None:
            task.cache[key] = (tin[:, j], tout[:, j], z0[:, j], z1[:, j])
    s = np.where(valid, s, np.inf)
    return PathAgents(
        s.tolist(),
        d.tolist(),
        vs.tolist(),
        vd.tolist(),
        (aligned & valid).tolist(),
        tin.tolist(),
        tout.tolist(),
        z0.tolist(),
        z1.tolist(),
        lengths.tolist(),
        widths.tolist(),
    )
