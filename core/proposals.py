"""IDM proposals along paths (PDM-Closed step 5, docs/spec/pdm-and-cls.md §1.2): ``idm_unroll``.

Every proposal follows one ``Path`` with an IDM speed profile towards its target speed behind the
leading agent, re-searched every ``leader_update_steps``. The step loop is a numba kernel
(``_idm_loop``) with its own box / polygon distances; ``_idm_loop_reference`` is the numpy + shapely
formulation it is tested against.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
import shapely

from .collision import boxes_intersect
from .datatypes import DT, EgoSpec, StateIndex
from .forecast import Forecast
from .geometry import box_corners
from .idm import PDM_IDM, IDMConfig, idm_accel, idm_accel_compiled
from .inside import PolygonIndex
from .route import Path


@dataclass(frozen=True)
class ProposalConfig:
    """IDM proposal generation (spec §1.2)."""

    lateral_offsets: tuple[float, ...] = (0.0, -1.0, 1.0)  # [m] left-normal offsets; centerline first
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)  # of the lane's speed limit
    fallback_speed_limit: float = 15.0  # [m/s] when the lane has none
    idm: IDMConfig = PDM_IDM  # s0 1 m, T 1.5 s, a 1.5, b 3.0 m/s^2, delta 10
    leader_update_steps: int = 2  # [steps] leading agent recomputed every 2 steps, held in between
    corridor_time: float = 8.0  # [s] corridor length = max target speed x this
    path_spacing: float = 0.5  # [m] resampling of the paths
    path_extension: float = 100.0  # [m] straight extension past a path's end (refine paths)


def _rect_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K,) distance between rectangles a, b (K, 4, 2): 0 if they overlap, else the vertex-to-edge minimum."""

    def vert_edge(p, q):  # vertices p (K, 4, 2) to edges of q
        e0, e1 = q, np.roll(q, -1, axis=1)  # (K, 4, 2)
        ab = e1 - e0
        ap = p[:, :, None] - e0[:, None]  # (K, 4 vertices, 4 edges, 2)
        u = np.clip((ap * ab[:, None]).sum(-1) / np.maximum((ab**2).sum(-1)[:, None], 1e-12), 0, 1)
        foot = e0[:, None] + u[..., None] * ab[:, None]
        return np.linalg.norm(p[:, :, None] - foot, axis=-1).min((1, 2))

    k = len(a)
    d = vert_edge(np.concatenate([a, b]), np.concatenate([b, a]))  # both directions in one pass
    return np.where(boxes_intersect(a, b), 0.0, np.minimum(d[:k], d[k:]))


@numba.njit(cache=True)
def _box_distance(p, q):
    """Distance between rectangles p, q (4, 2): 0 if they overlap or touch (SAT), else the vertex-edge minimum."""
    apart = False
    for axis_box in range(2):
        r = p if axis_box == 0 else q
        for e in range(2):
            ax, ay = r[e + 1, 0] - r[e, 0], r[e + 1, 1] - r[e, 1]
            pmin, pmax, qmin, qmax = np.inf, -np.inf, np.inf, -np.inf
            for i in range(4):
                u = ax * p[i, 0] + ay * p[i, 1]
                w = ax * q[i, 0] + ay * q[i, 1]
                pmin, pmax, qmin, qmax = min(pmin, u), max(pmax, u), min(qmin, w), max(qmax, w)
            if pmax < qmin or qmax < pmin:
                apart = True
    if not apart:
        return 0.0
    best = np.inf
    for side in range(2):
        v, e = (p, q) if side == 0 else (q, p)
        for j in range(4):
            x0, y0, x1, y1 = e[j, 0], e[j, 1], e[(j + 1) % 4, 0], e[(j + 1) % 4, 1]
            for i in range(4):
                best = min(best, _point_segment(v[i, 0], v[i, 1], x0, y0, x1, y1))
    return best


def idm_unroll(
    paths: Sequence[Path],
    path_index: np.ndarray,
    v_target: np.ndarray,
    state: np.ndarray,
    forecast: Forecast,
    spec: EgoSpec,
    steps: int,
    obstacles: dict | None = None,
    ignore: Sequence[str] = (),
    cfg: ProposalConfig = ProposalConfig(),
    compiled: bool = True,
) -> np.ndarray:
    """IDM speed profiles along paths: rear-axle poses (B, steps + 1, 3) at DT, row 0 at the ego's projection.

    paths: the distinct paths; path_index (B,) which path each proposal follows; v_target (B,) [m/s].
    Leading agent (spec §1.2): among forecast boxes at the current frame (and static ``obstacles``
    polygons, e.g. red-light connectors) that intersect the path's corridor, are not ignored and
    project ahead of the proposal's progress, the nearest by polygon distance from the ego footprint;
    its speed along the ego heading is the leader speed. Recomputed every ``cfg.leader_update_steps``.
    The step loop is a numba kernel (``_idm_loop``); ``compiled=False`` runs the numpy + shapely reference.
    """
    b = len(path_index)
    s = np.empty(b)
    for p, path in enumerate(paths):
        s[path_index == p] = path.project(state[None, :2])[0]
    v = np.full(b, float(state[StateIndex.VX]))
    frames = min(forecast.num_frames, steps + 1)
    keep = np.array([i not in set(ignore) for i in forecast.ids], bool) if forecast.num_agents else np.zeros(0, bool)
    a_poses = forecast.poses[keep]  # (A, F, 3)
    a_speed = forecast.speeds[keep]
    a_valid = forecast.valid_mask[keep]
    a_corners = box_corners(
        a_poses[..., :2], a_poses[..., 2], forecast.sizes[keep, 0, None], forecast.sizes[keep, 1, None]
    )
    static = ~forecast.is_agent[keep]
    num_a = len(a_poses)
    obstacles = {k: g for k, g in (obstacles or {}).items() if k not in set(ignore)}
    obs_geoms = list(obstacles.values())

    # corridor per path (spec §1.2): substring from the initial progress over max v_target x 8 s, buffered
    upd = np.arange(0, frames, cfg.leader_update_steps)
    in_corridor = np.zeros((len(paths), num_a, frames), bool)
    s_obj = np.zeros((len(paths), num_a, frames))
    obs_in = np.zeros((len(paths), len(obs_geoms)), bool)
    obs_s = np.zeros((len(paths), len(obs_geoms)))
    reach = max(float(np.max(v_target)), 1.0) * cfg.corridor_time
    a_boxes, a_seen = a_corners[:, upd].reshape(-1, 4, 2), a_valid[:, upd].reshape(-1)  # (A x U, 4, 2), (A x U,)
    for p, path in enumerate(paths):
        s0 = float(np.min(s[path_index == p])) if (path_index == p).any() else 0.0
        sel = (path.s >= s0) & (path.s <= s0 + reach)
        pts = path.poses[sel, :2] if sel.sum() >= 2 else path.interpolate(np.array([s0, s0 + reach]))[:, :2]
        corridor = shapely.LineString(pts).buffer(spec.width / 2, cap_style="square")
        shapely.prepare(corridor)
        if num_a:  # shapely.intersects(corridor, boxes) & valid, compiled
            in_corridor[p][:, upd] = (
                PolygonIndex.build([corridor]).intersects_boxes(0, a_boxes, a_seen).reshape(num_a, -1)
            )
            hit_a, hit_t = np.nonzero(in_corridor[p])
            if len(hit_a):
                s_obj[p, hit_a, hit_t] = path.project(a_poses[hit_a, hit_t, :2])
        if obs_geoms:
            obs_in[p] = shapely.intersects(corridor, obs_geoms)
            cent = shapely.get_coordinates(shapely.centroid(obs_geoms))
            obs_s[p] = path.project(cent)

    # all paths in one monotone table: path p lives at arc lengths [base_p, base_p + length_p]
    base = np.concatenate([[0.0], np.cumsum([pa.length + 1.0 for pa in paths])[:-1]])
    table_s = np.concatenate([pa.s + base[p] for p, pa in enumerate(paths)])
    table = np.ascontiguousarray(np.concatenate([pa.poses for pa in paths]).T)  # (3, sum P)
    lengths = np.array([paths[p].length for p in path_index])
    offset = base[path_index]
    idm = cfg.idm
    geometry = (
        lengths, offset, table_s, table,
        np.ascontiguousarray(in_corridor[path_index]), np.ascontiguousarray(s_obj[path_index]),  # (B, A, F)
        np.ascontiguousarray(a_corners[:, :frames]), np.ascontiguousarray(a_speed[:, :frames]),
        np.ascontiguousarray(a_poses[:, :frames, 2]), static,
        np.ascontiguousarray(obs_in[path_index]), np.ascontiguousarray(obs_s[path_index]),  # (B, O)
    )  # fmt: skip
    params = (
        steps, frames, cfg.leader_update_steps, spec.rear_axle_to_center, spec.length, spec.width,
        idm.min_gap, idm.headway, idm.accel_max, idm.decel_max, idm.exponent,
    )  # fmt: skip
    if compiled:
        s_all = _idm_loop(s, v, v_target, *geometry, *_polygon_rings(obs_geoms), *params)
    else:
        s_all = _idm_loop_reference(s, v, v_target, *geometry, obs_geoms, *params)
    q = np.clip(s_all.T, 1e-5, lengths[:, None]) + offset[:, None]  # (B, steps + 1), clipped to [1e-5, length]
    return np.stack([np.interp(q, table_s, table[j]) for j in range(3)], -1)  # (B, steps + 1, 3)


def _polygon_rings(geoms: Sequence) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Obstacle polygons as closed rings for the kernel: vertices (V, 2), ring starts (R + 1,) into them
    (each ring repeats its first vertex last), and per obstacle its rings (O + 1,): obstacle o owns rings
    rings[o] .. rings[o + 1] (exterior and holes, every part of a multi-polygon)."""
    verts, starts, rings = [np.zeros((0, 2))], [0], [0]
    for g in geoms:
        for ring in shapely.get_rings(shapely.get_parts(g)):
            xy = shapely.get_coordinates(ring)
            verts.append(xy)
            starts.append(starts[-1] + len(xy))
        rings.append(len(starts) - 1)
    return np.concatenate(verts), np.array(starts, np.int64), np.array(rings, np.int64)


@numba.njit(cache=True)
def _ego_box(px, py, h, rear_to_center, length, width, out):
    """Corners (4, 2) of the ego box for a rear-axle pose, in ``box_corners``' order and arithmetic."""
    c, s = math.cos(h), math.sin(h)
    cx, cy = px + rear_to_center * c, py + rear_to_center * s
    hl, hw = length / 2.0, width / 2.0
    lx = (hl, -hl, -hl, hl)
    ly = (hw, hw, -hw, -hw)
    for i in range(4):
        out[i, 0] = c * lx[i] - s * ly[i] + cx
        out[i, 1] = s * lx[i] + c * ly[i] + cy


@numba.njit(cache=True)
def _inside_rings(x, y, verts, starts, r0, r1):
    """Even-odd point-in-polygon over rings r0..r1 (exterior and holes)."""
    inside = False
    for r in range(r0, r1):
        for j in range(starts[r], starts[r + 1] - 1):
            x0, y0, x1, y1 = verts[j, 0], verts[j, 1], verts[j + 1, 0], verts[j + 1, 1]
            if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
                inside = not inside
    return inside


@numba.njit(cache=True)
def _segments_cross(ax, ay, bx, by, cx, cy, dx, dy):
    """Whether segments ab and cd share a point (touching included)."""
    d1 = (dx - cx) * (ay - cy) - (dy - cy) * (ax - cx)
    d2 = (dx - cx) * (by - cy) - (dy - cy) * (bx - cx)
    d3 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    d4 = (bx - ax) * (dy - ay) - (by - ay) * (dx - ax)
    if ((d1 > 0 and d2 < 0) or (d1 < 0 and d2 > 0)) and ((d3 > 0 and d4 < 0) or (d3 < 0 and d4 > 0)):
        return True
    return (
        (d1 == 0 and min(cx, dx) <= ax <= max(cx, dx) and min(cy, dy) <= ay <= max(cy, dy))
        or (d2 == 0 and min(cx, dx) <= bx <= max(cx, dx) and min(cy, dy) <= by <= max(cy, dy))
        or (d3 == 0 and min(ax, bx) <= cx <= max(ax, bx) and min(ay, by) <= cy <= max(ay, by))
        or (d4 == 0 and min(ax, bx) <= dx <= max(ax, bx) and min(ay, by) <= dy <= max(ay, by))
    )


@numba.njit(cache=True)
def _point_segment(px, py, x0, y0, x1, y1):
    bx, by = x1 - x0, y1 - y0
    u = min(max(((px - x0) * bx + (py - y0) * by) / max(bx * bx + by * by, 1e-12), 0.0), 1.0)
    return math.hypot(px - x0 - u * bx, py - y0 - u * by)


@numba.njit(cache=True)
def _box_polygon_distance(box, verts, starts, r0, r1):
    """shapely.distance(box polygon, polygon of rings r0..r1): 0 if they intersect, else the nearest
    vertex-to-edge distance between the two boundaries (the minimum of two disjoint polygons is there)."""
    for i in range(4):
        if _inside_rings(box[i, 0], box[i, 1], verts, starts, r0, r1):
            return 0.0
    bx0, by0 = min(box[0, 0], box[1, 0], box[2, 0], box[3, 0]), min(box[0, 1], box[1, 1], box[2, 1], box[3, 1])
    bx1, by1 = max(box[0, 0], box[1, 0], box[2, 0], box[3, 0]), max(box[0, 1], box[1, 1], box[2, 1], box[3, 1])
    best = np.inf
    for r in range(r0, r1):
        for j in range(starts[r], starts[r + 1] - 1):
            x0, y0, x1, y1 = verts[j, 0], verts[j, 1], verts[j + 1, 0], verts[j + 1, 1]
            # an edge whose bounding box is farther from the box's than the nearest found so far can neither cross
            # the box nor come nearer (the gap bounds both from below; the margins dwarf the rounding of either
            # side), so skipping it leaves the answer as it was: a red light's connector has ~100 edges
            gap = math.hypot(
                max(min(x0, x1) - bx1, bx0 - max(x0, x1), 0.0), max(min(y0, y1) - by1, by0 - max(y0, y1), 0.0)
            )
            if gap > best * (1.0 + 1e-9) + 1e-9:
                continue
            for i in range(4):
                ax, ay, bx, by = box[i, 0], box[i, 1], box[(i + 1) % 4, 0], box[(i + 1) % 4, 1]
                if _segments_cross(ax, ay, bx, by, x0, y0, x1, y1):
                    return 0.0
                best = min(best, _point_segment(ax, ay, x0, y0, x1, y1), _point_segment(x0, y0, ax, ay, bx, by))
    # no corner inside the polygon and no crossing edges: they intersect only if a ring (a part of a
    # multi-polygon, or a hole's boundary) lies inside the box, and then so does its first vertex
    ring4 = _box_ring(box)
    for r in range(r0, r1):
        if _inside_rings(verts[starts[r], 0], verts[starts[r], 1], ring4, _RING4, 0, 1):
            return 0.0
    return best


_RING4 = np.array([0, 5], np.int64)


@numba.njit(cache=True)
def _box_ring(box):
    ring = np.empty((5, 2))
    ring[:4] = box
    ring[4] = box[0]
    return ring


@numba.njit(cache=True)
def _idm_loop(
    s, v, v_target, lengths, offset, table_s, table, in_corr, s_obj, a_corners, a_speed, a_heading, static,
    obs_in, obs_s, verts, starts, rings,
    steps, frames, update, rear_to_center, length, width, s0, headway, a_max, b_max, delta,
):  # fmt: skip
    """The IDM unroll of ``idm_unroll`` for all B proposals: arc lengths (steps + 1, B).

    Every ``update`` steps (while k < frames) the leader is re-searched: agents in the proposal's
    corridor at frame k that project ahead of it, nearest by box distance (ties to the lowest index),
    with their speed along the ego heading (0 for static objects); then obstacle polygons ahead in
    the corridor, distance 0 when touching, at speed 0 if nearer. Forward Euler, no v >= 0 clamp."""
    b = len(s)
    num_a = in_corr.shape[1]
    num_o = obs_in.shape[1]
    s_all = np.empty((steps + 1, b))
    s = s.copy()
    v = v.copy()
    s_all[0] = s
    s_lead = lengths.copy()
    v_lead = np.zeros(b)
    l_rear = np.full(b, length / 2.0)
    box = np.empty((4, 2))
    for k in range(steps):
        if k % update == 0 and k < frames:
            for i in range(b):
                q = min(max(s[i], 1e-5), lengths[i]) + offset[i]
                px = np.interp(q, table_s, table[0])
                py = np.interp(q, table_s, table[1])
                ph = np.interp(q, table_s, table[2])
                _ego_box(px, py, ph, rear_to_center, length, width, box)
                s_lead[i], v_lead[i], l_rear[i] = lengths[i], 0.0, length / 2.0
                best = np.inf
                agent = -1
                for a in range(num_a):
                    if in_corr[i, a, k] and s_obj[i, a, k] > s[i]:
                        d = _box_distance(box, a_corners[a, k])
                        if d < best:
                            best, agent = d, a
                if agent >= 0:
                    speed = 0.0 if static[agent] else a_speed[agent, k] * math.cos(a_heading[agent, k] - ph)
                    s_lead[i], v_lead[i], l_rear[i] = s[i] + best, speed, 0.0
                for o in range(num_o):
                    if obs_in[i, o] and obs_s[i, o] > s[i]:
                        d = _box_polygon_distance(box, verts, starts, rings[o], rings[o + 1])
                        if d < best:
                            best = d
                            s_lead[i], v_lead[i], l_rear[i] = s[i] + d, 0.0, 0.0
        for i in range(b):
            gap = s_lead[i] - s[i] - l_rear[i]
            acc = idm_accel_compiled(v[i], v_target[i], gap, v_lead[i], s0, headway, a_max, b_max, delta)
            s[i] = s[i] + DT * v[i]
            v[i] = v[i] + DT * acc
        s_all[k + 1] = s
    return s_all


def _idm_loop_reference(
    s, v, v_target, lengths, offset, table_s, table, in_corr, s_obj, a_corners, a_speed, a_heading, static,
    obs_in, obs_s, obs_geoms,
    steps, frames, update, rear_to_center, length, width, s0, headway, a_max, b_max, delta,
):  # fmt: skip
    """numpy + shapely version of ``_idm_loop`` (the spec's formulation, the kernel is tested against it)."""
    b = len(s)
    cfg = IDMConfig(min_gap=s0, headway=headway, accel_max=a_max, decel_max=b_max, exponent=delta)
    s_all = np.empty((steps + 1, b))
    s_all[0] = s
    s_lead, v_lead, l_rear = lengths.copy(), np.zeros(b), np.full(b, length / 2)
    for k in range(steps):
        if k % update == 0 and k < frames:
            q = np.clip(s, 1e-5, lengths) + offset
            pose = np.stack([np.interp(q, table_s, table[j]) for j in range(3)], -1)  # (B, 3)
            s_lead, v_lead, l_rear = lengths.copy(), np.zeros(b), np.full(b, length / 2)
            centre = pose[:, :2] + rear_to_center * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
            ego_box = box_corners(centre, pose[:, 2], length, width)  # (B, 4, 2)
            best = np.full(b, np.inf)
            cand = in_corr[:, :, k] & (s_obj[:, :, k] > s[:, None])  # (B, A)
            if cand.any():
                d = np.where(cand, 0.0, np.inf)
                for a in range(cand.shape[1]):
                    bi = np.flatnonzero(cand[:, a])
                    d[bi, a] = _rect_distance(ego_box[bi], np.repeat(a_corners[a : a + 1, k], len(bi), 0))
                agent = np.argmin(d, 1)  # ties to the lowest index
                bi = np.flatnonzero(np.isfinite(d[np.arange(b), agent]))
                ai, dist = agent[bi], d[bi, agent[bi]]
                best[bi] = dist
                speed = np.where(static[ai], 0.0, a_speed[ai, k] * np.cos(a_heading[ai, k] - pose[bi, 2]))
                s_lead[bi], v_lead[bi], l_rear[bi] = s[bi] + dist, speed, 0.0
            bi, oi = np.nonzero(obs_in & (obs_s > s[:, None]))  # (B, O)
            if len(bi):
                dist = shapely.distance(shapely.polygons(ego_box[bi]), np.array(obs_geoms, dtype=object)[oi])
                for j in np.argsort(-dist):  # nearest written last
                    if dist[j] < best[bi[j]]:
                        best[bi[j]] = dist[j]
                        s_lead[bi[j]], v_lead[bi[j]], l_rear[bi[j]] = s[bi[j]] + dist[j], 0.0, 0.0
        acc = idm_accel(v, v_target, s_lead - s - l_rear, v_lead, cfg)
        s = s + DT * v  # forward Euler, no v >= 0 clamp (spec §1.2)
        v = v + DT * acc
        s_all[k + 1] = s
    return s_all
