"""PDM-Closed (docs/spec/pdm-and-cls.md §1): IDM proposals along the route centerline, tracked, scored, best one executed.

One tick, as in tuplan_garage's planner (numbered like the spec):

  1. centerline   chain the route lanes' centerlines from the lane under the ego (iteration 0 only)
  2. context      drivable polygons, on-route lanes, red-light connectors (ScoringContext)
  3. forecast     constant-velocity boxes of the other agents, minus the ones already touched
  4. paths        centerline and copies offset by -1 / +1 m (iteration 0 only)
  5. IDM unroll   3 paths x 5 target-speed fractions = 15 proposals, leading agent every 2 steps
  6. simulate     LQR + kinematic bicycle over 4 s (tracking.simulate_plans)
  7. score        PDM scorer over [0, 4 s]; argmax, ties to the lowest index
  8. brake        emergency brake if the best proposal's at-fault collision is <= 2 s away at <= 5 m/s
  9. output       the chosen proposal's IDM unroll continued to 8 s (81 poses)

``refine`` reuses steps 4-7 around any plan's path: other planners (CoPlanner "w/ refine") let their
plan compete with IDM speed variants and lateral offsets of itself under their own (multi-future) score.

Deviations from PDM (documented): the route is a lane-id list, so the centerline is a chain of
route-lane successors instead of a Dijkstra over roadblocks; the step-1 leading-agent zero quirk
(spec §1.2) is not reproduced; the forecast hold is ``ForecastConfig.hold_steps`` (1 = none);
the IDM unroll runs to 8 s for all proposals at once (steps 5 and 9 share one loop).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numba
import numpy as np
import shapely
from scipy.spatial import cKDTree

from .collision import boxes_intersect
from .datatypes import DT, FUTURE_FRAMES, EgoSpec, MapData, Observation, PlanResult, Scene, StateIndex
from .forecast import Forecast, ForecastConfig
from .geometry import arc_length, box_corners, project_to_polyline, resample_polyline
from .idm import PDM_IDM, IDMConfig, idm_accel, idm_accel_compiled
from .route import MAX_CHAIN_LANES
from .scorer import ScorerConfig, ScoreResult, ScoringContext, score_against_futures, score_candidates
from .tracking import simulate_plans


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


@dataclass(frozen=True)
class PDMClosedConfig:
    proposals: ProposalConfig = ProposalConfig()
    scorer: ScorerConfig = ScorerConfig()
    forecast: ForecastConfig = ForecastConfig()
    score_steps: int = 40  # [steps] 4 s proposals, simulated and scored
    output_steps: int = FUTURE_FRAMES  # [steps] 8 s output trajectory
    centerline_length: float = 400.0  # [m] max centerline length chained along the route
    brake_time: float = 2.0  # [s] emergency brake if the best at-fault collision is this close ...
    brake_max_speed: float = 5.0  # [m/s] ... and the ego is not faster than this (spec §1.1 step 8)
    brake_min_accel: float = -4.05  # [m/s^2] brake speed clip (the comfort bounds)
    brake_max_accel: float = 2.40  # [m/s^2]
    recompute_paths: bool = False  # PDM builds centerline and paths at iteration 0 only


# --------------------------------------------------------------------------------------------------
# 1. centerline and 4. paths


def lane_under(map: MapData, xy: np.ndarray, heading: float, prefer: Sequence[str] = ()) -> str | None:
    """Lane containing xy (2,) with the smallest heading error, preferring ids in ``prefer``; else the nearest."""
    idx = map.lane_tree.query(shapely.Point(xy), predicate="intersects")
    ids = [map.lane_ids[i] for i in idx]
    ids = [i for i in ids if i in set(prefer)] or ids
    if not ids:
        d = shapely.distance(shapely.Point(xy), [map.lanes[i].polygon for i in map.lane_ids])
        return map.lane_ids[int(np.argmin(d))] if len(d) else None

    def heading_error(lane_id: str) -> float:
        c = map.lanes[lane_id].centerline
        s, _ = project_to_polyline(np.asarray(xy)[None], c)
        k = int(np.clip(np.searchsorted(arc_length(c), s[0]) - 1, 0, len(c) - 2))
        d = c[k + 1] - c[k]
        return abs(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - heading))))

    return min(ids, key=heading_error)


def route_centerline(map: MapData, route: Sequence[str], state: np.ndarray, spec: EgoSpec, max_length: float = 400.0):
    """(centerline (P, 2), lane ids): chained centerlines from the lane under the ego's rear axle.

    Successors on the route are preferred, then successors in a route roadblock, then the first one;
    the chain never changes lane (spec §1.1 step 4) and stops at max_length [m] or a dead end.
    """
    start = lane_under(map, state[:2], state[StateIndex.HEADING], route)
    if start is None:
        raise ValueError("pdm_closed: the map has no lanes to build a centerline from")
    blocks = {map.lanes[i].roadblock for i in route if i in map.lanes}
    chain, pts, length = [start], [map.lanes[start].centerline], float(arc_length(map.lanes[start].centerline)[-1])
    while length < max_length and len(chain) < MAX_CHAIN_LANES:  # bounded on a map of tiny lanes
        succ = [s for s in map.lanes[chain[-1]].successors if s in map.lanes and s not in chain]
        if not succ:
            break
        nxt = next((s for s in succ if s in route), None) or next(
            (s for s in succ if map.lanes[s].roadblock in blocks), succ[0]
        )
        chain.append(nxt)
        c = map.lanes[nxt].centerline
        pts.append(c[1:] if np.allclose(c[0], pts[-1][-1]) else c)
        length += float(arc_length(c)[-1])
    line = np.concatenate(pts)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(line, axis=0), axis=-1) > 1e-6])
    return line[keep], tuple(chain)


@dataclass(frozen=True)
class Path:
    """A discretised path: poses (P, 3) [x, y, unwrapped heading], arc length (P,), its shapely line."""

    poses: np.ndarray
    s: np.ndarray
    line: object

    @staticmethod
    def from_polyline(xy: np.ndarray, spacing: float) -> Path:
        xy = resample_polyline(np.asarray(xy, float), spacing)
        d = np.gradient(xy, axis=0)
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        return Path(np.concatenate([xy, heading[:, None]], 1), arc_length(xy), shapely.LineString(xy))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def interpolate(self, s: np.ndarray) -> np.ndarray:
        """Poses (..., 3) at arc lengths s (...), clipped to [1e-5, length] (spec §1.2), linear in x, y, heading."""
        s = np.clip(s, 1e-5, self.length)
        return np.stack([np.interp(s, self.s, self.poses[:, k]) for k in range(3)], -1)

    @cached_property
    def _tree(self):
        return cKDTree(self.poses[:, :2])

    def project(self, xy: np.ndarray) -> np.ndarray:
        """(M,) arc length of the nearest path point to points (M, 2), in [0, length].

        Nearest vertex by KD-tree, then the better of its two adjacent segments (the path is densely
        resampled, so this equals shapely's ``project`` up to points near sharp kinks)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        i = self._tree.query(xy)[1]
        pts = self.poses[:, :2]
        best_s, best_d = self.s[i].copy(), np.full(len(xy), np.inf)
        for lo in (i - 1, i):
            lo = np.clip(lo, 0, len(pts) - 2)
            a, ab = pts[lo], pts[lo + 1] - pts[lo]
            u = np.clip(((xy - a) * ab).sum(-1) / np.maximum((ab**2).sum(-1), 1e-12), 0.0, 1.0)
            d = np.hypot(*(a + u[:, None] * ab - xy).T)
            better = d < best_d
            best_d = np.where(better, d, best_d)
            best_s = np.where(better, self.s[lo] + u * (self.s[lo + 1] - self.s[lo]), best_s)
        return best_s

    def offset(self, lateral: float, spacing: float) -> Path:
        """Parallel copy shifted along the left normal of each pose (heading unchanged, spec §1.1 step 4)."""
        if lateral == 0.0:
            return self
        h = self.poses[:, 2]
        xy = self.poses[:, :2] + lateral * np.stack([-np.sin(h), np.cos(h)], -1)
        return Path.from_polyline(xy, spacing)


def extend_straight(xy: np.ndarray, heading: float, length: float) -> np.ndarray:
    """Append a straight segment of ``length`` [m] along the last direction (or ``heading`` if degenerate)."""
    xy = np.asarray(xy, float)
    d = np.diff(xy, axis=0)
    moving = np.flatnonzero(np.linalg.norm(d, axis=-1) > 1e-3)
    h = np.arctan2(d[moving[-1], 1], d[moving[-1], 0]) if len(moving) else heading
    keep = np.concatenate([[True], np.linalg.norm(d, axis=-1) > 1e-3])
    return np.concatenate([xy[keep], xy[-1] + length * np.array([[np.cos(h), np.sin(h)]])])


# --------------------------------------------------------------------------------------------------
# 5. IDM unroll with a leading-agent search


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
    a_polys = shapely.polygons(a_corners[:, upd]) if num_a else None  # (A, U)
    for p, path in enumerate(paths):
        s0 = float(np.min(s[path_index == p])) if (path_index == p).any() else 0.0
        sel = (path.s >= s0) & (path.s <= s0 + reach)
        pts = path.poses[sel, :2] if sel.sum() >= 2 else path.interpolate(np.array([s0, s0 + reach]))[:, :2]
        corridor = shapely.LineString(pts).buffer(spec.width / 2, cap_style="square")
        shapely.prepare(corridor)
        if num_a:
            in_corridor[p][:, upd] = shapely.intersects(corridor, a_polys) & a_valid[:, upd]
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
    best = np.inf
    for r in range(r0, r1):
        for j in range(starts[r], starts[r + 1] - 1):
            x0, y0, x1, y1 = verts[j, 0], verts[j, 1], verts[j + 1, 0], verts[j + 1, 1]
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


# --------------------------------------------------------------------------------------------------
# 8. emergency brake


def emergency_brake_poses(state: np.ndarray, cfg: PDMClosedConfig = PDMClosedConfig()) -> np.ndarray:
    """(output_steps + 1, 3) straight constant-speed poses along the heading (spec §1.1 step 8); speed may be < 0."""
    v, a = float(state[StateIndex.VX]), float(state[StateIndex.AX])
    if v > 0.2:
        speed = 1.1 * (v + np.clip(-10.0 * v, cfg.brake_min_accel, cfg.brake_max_accel))
    else:
        speed = np.clip(-4.0 * v - a, cfg.brake_min_accel, cfg.brake_max_accel)
    t = np.arange(cfg.output_steps + 1) * DT
    h = state[StateIndex.HEADING]
    return np.stack([state[0] + speed * t * np.cos(h), state[1] + speed * t * np.sin(h), np.full_like(t, h)], -1)


# --------------------------------------------------------------------------------------------------
# the planner


def speed_limit_at(map: MapData, lane_id: str | None, fallback: float) -> float:
    lane = map.lanes.get(lane_id) if lane_id else None
    return float(lane.speed_limit) if lane is not None and lane.speed_limit else fallback


def touching_ids(obs: Observation, forecast: Forecast, ctx: ScoringContext) -> set[str]:
    """Agents overlapping the real ego footprint now, and red-light connectors that contain it (spec §1.3)."""
    spec, st = obs.ego_spec, obs.ego_state
    centre = st[:2] + spec.rear_axle_to_center * np.array([np.cos(st[2]), np.sin(st[2])])
    ego = shapely.Polygon(box_corners(centre, st[2], spec.length, spec.width))
    out = set()
    if forecast.num_agents:
        boxes = box_corners(
            forecast.poses[:, 0, :2], forecast.poses[:, 0, 2], forecast.sizes[:, 0], forecast.sizes[:, 1]
        )
        out |= {forecast.ids[i] for i in np.flatnonzero(shapely.intersects(ego, shapely.polygons(boxes)))}
    out |= {k for k, g in ctx.red_lights.items() if shapely.contains(g, ego)}
    return out


class PDMClosedPlanner:
    """PDM-Closed; ``plan(obs).info``: proposals (15, 41, 3), states (15, 41, STATE_DIM), scores
    (ScoreResult of (15,) arrays), chosen (int), labels, centerline (P, 2)."""

    name = "pdm-closed"

    def __init__(self, cfg: PDMClosedConfig = PDMClosedConfig()):
        self.cfg = cfg
        self.reset(None)

    def reset(self, scene: Scene | None) -> None:
        self._centerline: np.ndarray | None = None
        self._paths: list[Path] | None = None
        self._lanes: tuple[str, ...] = ()
        self._collided: set[str] = set()  # persistent for the scenario (spec §1.3)

    def _ensure_paths(self, obs: Observation) -> None:
        cfg, pc = self.cfg, self.cfg.proposals
        if self._paths is None or cfg.recompute_paths:
            self._centerline, self._lanes = route_centerline(
                obs.map, obs.route, obs.ego_state, obs.ego_spec, cfg.centerline_length
            )
            base = Path.from_polyline(self._centerline, pc.path_spacing)
            self._paths = [base.offset(d, pc.path_spacing) for d in pc.lateral_offsets]

    def _unroll(self, obs: Observation, forecast: Forecast, ctx: ScoringContext):
        cfg, pc, state = self.cfg, self.cfg.proposals, obs.ego_state
        limit = speed_limit_at(obs.map, lane_under(obs.map, state[:2], state[2], self._lanes), pc.fallback_speed_limit)
        path_index = np.repeat(np.arange(len(self._paths)), len(pc.speed_fractions))
        v_target = np.tile(np.asarray(pc.speed_fractions) * limit, len(self._paths))
        poses = idm_unroll(
            self._paths,
            path_index,
            v_target,
            state,
            forecast,
            obs.ego_spec,
            cfg.output_steps,
            ctx.red_lights,
            sorted(self._collided),
            pc,
        )  # (P x S, output_steps + 1, 3)  fmt: skip
        labels = tuple(f"offset {d:+.0f} m, {f:.1f} x limit" for d in pc.lateral_offsets for f in pc.speed_fractions)
        return poses, labels, limit

    def refine_paths(self, obs: Observation) -> tuple[list[Path], tuple[str, ...]]:
        """PDM-Closed's route-centreline paths (3 lateral offsets) and their names, for a hybrid planner's
        refine stage (``refine(..., extra_paths=...)``). Updates this planner's state as ``plan`` does
        (paths from the first call; collided ids)."""
        if not np.isfinite(obs.ego_state).all():
            raise ValueError("pdm_closed: ego state is not finite")
        self._ensure_paths(obs)
        ctx = ScoringContext.from_observation(obs, self._centerline)
        forecast = Forecast.constant_velocity(obs, self.cfg.output_steps + 1, self.cfg.forecast)
        self._collided |= touching_ids(obs, forecast, ctx)
        return list(self._paths), tuple(f"centerline {d:+g} m" for d in self.cfg.proposals.lateral_offsets)

    @property
    def collided_ids(self) -> tuple[str, ...]:
        return tuple(sorted(self._collided))

    def plan(self, obs: Observation) -> PlanResult:
        cfg = self.cfg
        state = obs.ego_state
        if not np.isfinite(state).all():
            raise ValueError("pdm_closed: ego state is not finite")
        # 1. centerline and 4. paths (iteration 0 only, spec §1.1)
        self._ensure_paths(obs)
        # 2. context and 3. forecast
        ctx = ScoringContext.from_observation(obs, self._centerline)
        forecast = Forecast.constant_velocity(obs, cfg.output_steps + 1, cfg.forecast)
        self._collided |= touching_ids(obs, forecast, ctx)
        # 5. IDM unroll of 3 paths x 5 speeds (to 8 s; the first 4 s are the scored proposals)
        poses, labels, limit = self._unroll(obs, forecast, ctx)  # (15, 81, 3)
        # 6. simulate and 7. score over 4 s
        proposals = poses[:, : cfg.score_steps + 1]
        states = simulate_plans(state, proposals)
        scores = score_candidates(states, forecast, ctx, cfg.score_steps, sorted(self._collided), cfg.scorer)
        best = scores.best
        info = {
            "proposals": proposals,
            "states": states,
            "scores": scores,
            "chosen": best,
            "labels": labels,
            "centerline": self._centerline,
            "speed_limit": limit,
            "collided_ids": tuple(sorted(self._collided)),
        }
        # 8. emergency brake (spec §1.1 step 8)
        step = int(scores.collision_step[best])
        speed = float(np.hypot(state[StateIndex.VX], state[StateIndex.VY]))
        if step >= 0 and step * DT <= cfg.brake_time and speed <= cfg.brake_max_speed:
            reason = f"at-fault collision with {scores.collision_agent[best]} in {step * DT:.1f} s at {speed:.1f} m/s"
            return PlanResult(emergency_brake_poses(state, cfg), info, emergency_brake=True, reason=reason)
        # 9. the chosen proposal continued to 8 s
        return PlanResult(poses[best], info)


# --------------------------------------------------------------------------------------------------
# refine: a plan competes with IDM variants along its own path


@dataclass(frozen=True)
class RefineConfig:
    proposals: ProposalConfig = ProposalConfig(lateral_offsets=(0.0, -0.5, 0.5))  # [m] gentler than PDM's 1 m
    forecast: ForecastConfig = ForecastConfig()
    scorer: ScorerConfig = ScorerConfig()
    min_gain: float = 0.0  # a variant replaces the plan only if its aggregate beats it by more than this


@dataclass(frozen=True)
class RefineResult:
    """plan (T + 1, 3) the winner; candidates (C, T + 1, 3) with index 0 the original plan; states
    (C, T + 1, STATE_DIM); scores: ScoreResult of (C, E) arrays; aggregate (C,); chosen; labels (C,)."""

    plan: np.ndarray
    candidates: np.ndarray
    states: np.ndarray
    scores: ScoreResult | None
    aggregate: np.ndarray
    chosen: int
    labels: tuple[str, ...] = field(default_factory=tuple)
    observed_scores: ScoreResult | None = None  # (C,) against the observed world (CV forecast), when used

    @property
    def improved(self) -> bool:
        return self.chosen != 0


def refine_candidates(
    obs: Observation,
    plan_poses: np.ndarray,
    forecast: Forecast | None = None,
    cfg: RefineConfig = RefineConfig(),
    extra_paths: Sequence[Path] = (),
    extra_names: Sequence[str] = (),
    ignore: Sequence[str] = (),
) -> tuple[np.ndarray, tuple[str, ...]]:
    """(C, T + 1, 3) rear-axle candidates: the plan itself, then IDM speed variants x lateral offsets along
    its path, then the same speed variants along ``extra_paths`` (e.g. PDM-Closed's centreline paths),
    all unrolled in one batch.

    The path is the plan's xy polyline extended straight by ``path_extension``; IDM targets are the
    speed fractions of the lane's limit and the leading agents come from ``forecast`` (CV by default),
    minus the ``ignore`` ids (PDM's collided tokens).
    """
    plan_poses = np.asarray(plan_poses, float)
    if plan_poses.ndim != 2 or plan_poses.shape[1] != 3 or len(plan_poses) < 2:
        raise ValueError(f"refine: plan must be (T + 1 >= 2, 3) rear-axle poses, got {plan_poses.shape}")
    if not np.isfinite(plan_poses).all():
        raise ValueError("refine: plan contains NaN or infinite poses")
    if len(extra_paths) != len(extra_names):
        raise ValueError(f"refine: {len(extra_paths)} extra paths but {len(extra_names)} names")
    pc, state = cfg.proposals, obs.ego_state
    steps = len(plan_poses) - 1
    if forecast is None:
        forecast = Forecast.constant_velocity(obs, steps + 1, cfg.forecast)
    xy = extend_straight(np.concatenate([state[None, :2], plan_poses[:, :2]]), state[2], pc.path_extension)
    base = Path.from_polyline(xy, pc.path_spacing)
    paths = [base.offset(d, pc.path_spacing) for d in pc.lateral_offsets] + list(extra_paths)
    names = [f"offset {d:+.1f} m" for d in pc.lateral_offsets] + list(extra_names)
    limit = speed_limit_at(obs.map, lane_under(obs.map, state[:2], state[2], obs.route), pc.fallback_speed_limit)
    path_index = np.repeat(np.arange(len(paths)), len(pc.speed_fractions))
    v_target = np.tile(np.asarray(pc.speed_fractions) * limit, len(paths))
    ctx_red = ScoringContext.build(obs.map, obs.route, obs.ego_spec, xy, obs.traffic_lights).red_lights
    variants = idm_unroll(paths, path_index, v_target, state, forecast, obs.ego_spec, steps, ctx_red, ignore, pc)
    labels = ("plan",) + tuple(f"{n}, {f:.1f} x limit" for n in names for f in pc.speed_fractions)
    return np.concatenate([plan_poses[None], variants]), labels


def refine(
    obs: Observation,
    plan_poses: np.ndarray,
    forecasts: Sequence[Forecast],
    ctx: ScoringContext,
    window: int | None = None,
    aggregator: Callable[[np.ndarray], np.ndarray] | None = None,
    cfg: RefineConfig = RefineConfig(),
    collided_ids: Sequence[str] = (),
    extra_paths: Sequence[Path] = (),
    extra_names: Sequence[str] = (),
    observed: Forecast | None = None,
    observed_window: int = 40,
    observed_weight: float | None = None,
    plan_label: str = "plan",
) -> RefineResult:
    """Let a plan (T + 1, 3) compete with IDM variants of itself (and ``extra`` candidates) under the caller's score.

    Every candidate is tracked (LQR + bicycle) and scored against each of the E ``forecasts``
    (score_against_futures, (C, E)). ``observed`` (a CV forecast of the observation) adds one more
    column: the PDM score over ``observed_window`` steps against the world as it is observed now, as
    PDM-Closed scores. ``aggregator`` maps the (C, E [+ 1]) totals to (C,) (default: mean, CoPlanner
    passes its mean / min / CVaR); with ``observed_weight`` w the aggregate is instead
    w * observed + (1 - w) * aggregator(the E forecasts' totals). ``extra_paths`` (named ``extra_names``) add the same IDM speed
    variants along more paths, e.g. PDM-Closed's centreline paths (a hybrid refine); ``collided_ids``
    are ignored as leaders and in the collision score, as PDM does. The argmax wins; ties and gains
    <= ``cfg.min_gain`` keep the original plan (index 0). Variants' IDM sees the CV forecast of ``obs``.
    """
    if len(forecasts) == 0 and observed is None:
        raise ValueError("refine: need at least one forecast to score against")
    if observed_weight is not None and not 0.0 <= observed_weight <= 1.0:
        raise ValueError(f"refine: observed_weight must be in [0, 1], got {observed_weight}")
    candidates, labels = refine_candidates(obs, plan_poses, None, cfg, extra_paths, extra_names, collided_ids)
    labels = (plan_label,) + labels[1:]
    states = simulate_plans(obs.ego_state, candidates)
    columns, scores, seen = [], None, None
    if len(forecasts):
        scores = score_against_futures(states, forecasts, ctx, window, collided_ids, cfg.scorer)
        columns.append(scores.total)  # (C, E)
    if observed is not None:
        w = min(observed_window, states.shape[1] - 1)
        seen = score_candidates(states, observed, ctx, w, collided_ids, cfg.scorer)
        columns.append(seen.total[:, None])  # (C, 1)
    reduce = (lambda s: s.mean(-1)) if aggregator is None else aggregator
    if observed_weight is not None and observed is not None and scores is not None:
        agg = observed_weight * seen.total + (1.0 - observed_weight) * np.asarray(reduce(scores.total), float)
    else:
        agg = np.asarray(reduce(np.concatenate(columns, 1)), float)  # over the (C, E [+ 1]) totals
    best = int(np.argmax(agg))
    if agg[best] <= agg[0] + cfg.min_gain:
        best = 0
    return RefineResult(candidates[best], candidates, states, scores, agg, best, labels, seen)
