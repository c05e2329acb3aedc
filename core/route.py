"""Route paths: one smooth reference polyline through the route's lanes.

A route is a list of lane ids in driving order. Consecutive lanes are either successors
(concatenate their centerlines) or lateral neighbours (a lane change: blend from one centerline
to the other over ``change_length_m`` with a smoothstep weight).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .datatypes import Lane, MapData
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
    import shapely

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
