"""Route paths: reference polylines through the route's lanes, the lane under a point, and ``Path``.

A route is a list of lane ids in driving order. ``route_path``: consecutive lanes are either
successors (concatenate their centerlines) or lateral neighbours (a lane change: blend from one
centerline to the other over ``change_length_m`` with a smoothstep weight). ``route_centerline``:
PDM-Closed's chain of centerlines from the lane under the ego, which never changes lane.
``Path``: a discretised path (poses, arc length) that IDM proposals are unrolled along.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numba
import numpy as np
import shapely

from .datatypes import EgoSpec, Lane, MapData, StateIndex
from .geometry import arc_length, project_to_polyline, resample_polyline


@dataclass(frozen=True)
class RoutePathConfig:
    spacing_m: float = 1.0  # [m] resampling of the output polyline
    change_length_m: float = 40.0  # [m] length of the blend of a lane change
    extension_m: float = 150.0  # [m] follow successors past the route end by this much


MAX_CHAIN_LANES = 1000  # a chain of lanes followed through successors stops here: bounded work on hostile maps


def _chains(map_data: MapData, route: tuple[str, ...]) -> list[list[str]]:
    chains: list[list[str]] = [[route[0]]]
    for a, b in zip(route[:-1], route[1:]):
        if b in map_data.lanes[a].successors:
            chains[-1].append(b)
        else:
            chains.append([b])
    return chains


def _concat(map_data: MapData, lanes: list[str]) -> np.ndarray:
    pts = [map_data.lanes[lanes[0]].centerline]
    for lane_id in lanes[1:]:
        c = map_data.lanes[lane_id].centerline
        skip = 1 if np.linalg.norm(c[0] - pts[-1][-1]) < 0.5 else 0
        pts.append(c[skip:])
    return np.concatenate(pts)


def extend_lanes(
    lanes: Mapping[str, Lane], chain: Sequence[str], length: float, prefer: Callable[[str], Any] | None = None
) -> list[str]:
    """chain followed on through successors until ``length`` metres are added or the map ends; the
    successor taken is the first listed (straight on), or the one with the smallest ``prefer(id)``."""
    out = list(chain)
    added = 0.0
    while added < length and out and out[-1] in lanes and len(out) < MAX_CHAIN_LANES:
        succ = [s for s in lanes[out[-1]].successors if s in lanes and s not in out]
        if not succ:
            break
        pick = succ[0] if prefer is None else min(succ, key=prefer)
        out.append(pick)
        added += arc_length(lanes[pick].centerline)[-1]
    return out


def _dedupe(points: np.ndarray) -> np.ndarray:
    keep = np.r_[True, np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-3]
    return points[keep]


def route_path(map_data: MapData, route: tuple[str, ...], cfg: RoutePathConfig = RoutePathConfig()) -> np.ndarray:
    """Reference polyline (P, 2) through the route, lane changes blended, resampled at cfg.spacing_m."""
    chains = _chains(map_data, tuple(route))
    chains[-1] = extend_lanes(map_data.lanes, chains[-1], cfg.extension_m)
    path = _dedupe(_concat(map_data, chains[0]))
    for chain in chains[1:]:
        nxt = _dedupe(_concat(map_data, chain))
        # start the change where the next lane begins alongside the current path
        s_start = float(project_to_polyline(nxt[:1], path)[0][0])
        cum = arc_length(path)
        s_start = float(np.clip(s_start, 0.0, cum[-1]))
        s_end = min(s_start + cfg.change_length_m, cum[-1])
        head = path[cum <= s_start]
        s_blend = np.arange(s_start, s_end, cfg.spacing_m)
        if len(s_blend):
            p1 = np.stack([np.interp(s_blend, cum, path[:, 0]), np.interp(s_blend, cum, path[:, 1])], -1)
            s2, _ = project_to_polyline(p1, nxt)
            cum2 = arc_length(nxt)
            p2 = np.stack([np.interp(s2, cum2, nxt[:, 0]), np.interp(s2, cum2, nxt[:, 1])], -1)
            u = (s_blend - s_start) / max(s_end - s_start, 1e-6)
            w = (u * u * (3 - 2 * u))[:, None]  # smoothstep
            blend = (1 - w) * p1 + w * p2
            s_join = float(project_to_polyline(blend[-1:], nxt)[0][0])
        else:
            blend = np.zeros((0, 2))
            s_join = float(project_to_polyline(head[-1:], nxt)[0][0])
        tail = nxt[arc_length(nxt) > s_join + 0.5]
        path = _dedupe(np.concatenate([head, blend, tail]))
    return resample_polyline(path, cfg.spacing_m)


def lane_at(map_data: MapData, xy: np.ndarray, heading: float | None = None, candidates=None) -> str | None:
    """Id of the lane containing point xy (2,), preferring the smallest heading error; None if off-lane."""
    idx = map_data.lane_tree.query(shapely.Point(xy), predicate="intersects")
    ids = [map_data.lane_ids[i] for i in idx]
    if candidates is not None:
        ids = [i for i in ids if i in candidates] or ids
    if not ids:
        return None
    if heading is None or len(ids) == 1:
        return ids[0]

    def err(lane_id: str) -> float:
        c = map_data.lanes[lane_id].centerline
        s, _ = project_to_polyline(np.asarray(xy)[None], c)
        k = int(np.clip(np.searchsorted(arc_length(c), s[0]) - 1, 0, len(c) - 2))
        d = c[k + 1] - c[k]
        return abs(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - heading))))

    return min(ids, key=err)


def lane_under(map: MapData, xy: np.ndarray, heading: float, prefer: Sequence[str] = ()) -> str | None:
    """Lane containing xy (2,) with the smallest heading error, preferring ids in ``prefer``; else the nearest."""
    lane = lane_at(map, xy, heading, prefer)
    if lane is not None:
        return lane
    d = shapely.distance(shapely.Point(xy), [map.lanes[i].polygon for i in map.lane_ids])
    return map.lane_ids[int(np.argmin(d))] if len(d) else None


def speed_limit_at(map: MapData, lane_id: str | None, fallback: float) -> float:
    lane = map.lanes.get(lane_id) if lane_id else None
    return float(lane.speed_limit) if lane is not None and lane.speed_limit else fallback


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
        from scipy.spatial import cKDTree  # lazy: scipy (~0.3 s of a start-up that may not need it)

        return cKDTree(self.poses[:, :2])

    def project(self, xy: np.ndarray) -> np.ndarray:
        """(M,) arc length of the nearest path point to points (M, 2), in [0, length].

        Nearest vertex by KD-tree, then the better of its two adjacent segments (the path is densely
        resampled, so this equals shapely's ``project`` up to points near sharp kinks)."""
        xy = np.ascontiguousarray(np.asarray(xy, float).reshape(-1, 2))
        return _project_near(xy, self._tree.query(xy)[1], self._xy, self.s)

    @cached_property
    def _xy(self) -> np.ndarray:
        return np.ascontiguousarray(self.poses[:, :2])

    def offset(self, lateral: float, spacing: float) -> Path:
        """Parallel copy shifted along the left normal of each pose (heading unchanged, spec §1.1 step 4)."""
        if lateral == 0.0:
            return self
        h = self.poses[:, 2]
        xy = self.poses[:, :2] + lateral * np.stack([-np.sin(h), np.cos(h)], -1)
        return Path.from_polyline(xy, spacing)


@numba.njit(cache=True)
def _project_near(xy, nearest, pts, s):
    """``Path.project`` after the KD-tree: per point the better of the two segments at its nearest vertex, in
    the numpy formulation's operations and order (bitwise equal, tested; a tick projects a few hundred points
    in ~10 calls, which numpy's small-array overhead made ~1 ms)."""
    out = np.empty(len(xy))
    last = len(pts) - 2
    for m in range(len(xy)):
        x, y = xy[m, 0], xy[m, 1]
        best_s, best_d = s[nearest[m]], np.inf
        for lo in (nearest[m] - 1, nearest[m]):
            lo = min(max(lo, 0), last)
            ax, ay = pts[lo, 0], pts[lo, 1]
            bx, by = pts[lo + 1, 0] - ax, pts[lo + 1, 1] - ay
            u = ((x - ax) * bx + (y - ay) * by) / max(bx * bx + by * by, 1e-12)
            u = u if u > 0.0 else 0.0  # np.clip's order of tests (a -0.0 becomes 0.0)
            u = u if u < 1.0 else 1.0
            d = math.hypot(ax + u * bx - x, ay + u * by - y)
            if d < best_d:
                best_d, best_s = d, s[lo] + u * (s[lo + 1] - s[lo])
        out[m] = best_s
    return out


def extend_straight(xy: np.ndarray, heading: float, length: float) -> np.ndarray:
    """Append a straight segment of ``length`` [m] along the last direction (or ``heading`` if degenerate)."""
    xy = np.asarray(xy, float)
    d = np.diff(xy, axis=0)
    moving = np.flatnonzero(np.linalg.norm(d, axis=-1) > 1e-3)
    h = np.arctan2(d[moving[-1], 1], d[moving[-1], 0]) if len(moving) else heading
    keep = np.concatenate([[True], np.linalg.norm(d, axis=-1) > 1e-3])
    return np.concatenate([xy[keep], xy[-1] + length * np.array([[np.cos(h), np.sin(h)]])])
