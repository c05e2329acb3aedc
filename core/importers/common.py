"""Helpers shared by the log importers: defaults, 10 Hz grids, lane geometry, routes, reports.

Everything here is source-agnostic: the AV2 and ScenarioNet readers turn their files into plain
arrays and call these to build the ``Scene``. Shapes follow ``core/datatypes.py`` (F frames,
P points); all poses are world-frame box centres in metres / radians.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType

import numpy as np
import shapely

from ..datatypes import DT, HISTORY_FRAMES, Agent, AgentType, EgoSpec, Lane, MapData, Scene, Track
from ..geometry import arc_length, box_corners, offset_polyline, polyline_headings, project_to_polyline, wrap_angle
from ..scenario import MIN_FUTURE_FRAMES
from .stops import infer_stops
from .validate import assumptions, corners_inside, ego_corners, import_warnings, raise_missing_speed_limits

START_FRAME = HISTORY_FRAMES - 1  # 20: exactly 2 s of history before simulation time 0


class ImporterError(ValueError):
    """A driving log cannot be imported; str(err) is one line ``<file>: <problem>``."""

    def __init__(self, path: str | Path, problem: str):
        super().__init__(f"{path}: {' '.join(str(problem).split())}")


@dataclass(frozen=True)
class ImportConfig:
    """Defaults for what the logs do not say.

    Speed limits: none of the fixtures carry real ones, so lanes get an urban default (the US
    30 mph / 50 km/h class, with a margin so replayed logs are not flagged), connectors less.
    Sizes: typical boxes (length, width) per our agent type and per source category.
    """

    point_spacing: float = 1.0  # [m] lane polylines are resampled to about this spacing
    lane_speed_limit: float = 15.0  # [m/s] default for lanes (54 km/h)
    connector_speed_limit: float = 11.0  # [m/s] default for intersection connectors (40 km/h)
    default_lane_width: float = 3.6  # [m] where a lane has no boundaries and no polygon
    min_lane_width: float = 2.5  # [m] clip for widths estimated from lane polygons
    max_lane_width: float = 5.0  # [m]
    velocity_smoothing_frames: int = 5  # centred moving average over finite differences
    ego_despike_frames: int = 7  # running median of the ego's finite differences before the mean (0: none)
    snap_tolerance: float = 0.05  # [s] a sample farther than this from a grid time is dropped
    connect_distance: float = 1.0  # [m] end->start gap that still makes two lanes connected
    connect_heading: float = 0.8  # [rad] heading jump that still makes two lanes connected
    route_heading: float = 1.2  # [rad] a lane counts for the route only if roughly aligned
    route_search_depth: int = 4  # lanes inserted at most to connect two route lanes
    # the route goes on past the logged path (a stationary or short log would end it under the ego): along
    # the straightest successors until this much road lies ahead of the last logged pose, as a mission would
    route_ahead_m: float = 120.0
    route_extension_lanes: int = 30  # at most this many lanes are added
    type_sizes: Mapping[str, tuple[float, float]] = field(
        default_factory=lambda: MappingProxyType(
            {
                "vehicle": (4.6, 1.9),  # [m] (length, width)
                "bus": (12.0, 2.6),
                "pedestrian": (0.7, 0.7),
                "cyclist": (1.9, 0.7),
                "motorcyclist": (2.1, 0.8),
                "riderless_bicycle": (1.8, 0.6),
                "static": (1.0, 1.0),
            }
        )
    )

    def size_for(self, category: str) -> tuple[float, float]:
        return self.type_sizes.get(category, self.type_sizes["static"])


DEFAULT_CONFIG = ImportConfig()

# ------------------------------------------------------------------- grids and tracks


def grid_index(times: np.ndarray, t0: float, tolerance: float) -> np.ndarray:
    """Nearest 10 Hz frame of each sample time (M,) [s]; -1 where it is off the grid."""
    k = np.rint((np.asarray(times, float) - t0) / DT).astype(int)
    off = np.abs(np.asarray(times, float) - (t0 + k * DT)) > tolerance
    return np.where(off, -1, k)


def interpolate_poses(times: np.ndarray, xy: np.ndarray, heading: np.ndarray, grid: np.ndarray):
    """Linear interpolation of poses sampled at times (M,) onto grid times (F,).

    Headings are unwrapped first so a turn through +-pi does not spin the box.
    Returns xy (F, 2), heading (F,).
    """
    h = np.unwrap(heading)
    out_xy = np.stack([np.interp(grid, times, xy[:, 0]), np.interp(grid, times, xy[:, 1])], -1)
    return out_xy, wrap_angle(np.interp(grid, times, h))


def _runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous [start, stop) runs of True."""
    edges = np.diff(np.concatenate([[0], valid.astype(int), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def _median_filter(v: np.ndarray, window: int) -> np.ndarray:
    """Running median (n, 2) over ``window`` frames (edges padded with their value): removes spikes up to
    window // 2 frames wide and leaves a locally monotone signal unchanged."""
    if window < 3 or len(v) < window:
        return v
    pad = np.pad(v, ((window // 2, window // 2), (0, 0)), mode="edge")
    return np.median(np.lib.stride_tricks.sliding_window_view(pad, window, axis=0), axis=-1)


def smoothed_velocity(xy: np.ndarray, valid: np.ndarray, window: int, despike: int = 0) -> np.ndarray:
    """World velocity (F, 2) [m/s] by central differences per valid run, then a moving average.

    Differences never cross an invalid frame; single-frame runs get zero velocity. ``despike`` >= 3: a
    running median of that width first. nuScenes ego poses jump: scene-0061 moves 0.33 m too far in two
    frames (finite-difference speed 9.8 m/s amid 8.2), which the 5-frame mean turns into -3.5 m/s^2 at the
    simulation start and a failed jerk check for every planner; a 7-frame median leaves -0.9 m/s^2.
    """
    vel = np.zeros_like(xy, dtype=float)
    for a, b in _runs(valid):
        if b - a < 2:
            continue
        v = _median_filter(np.gradient(xy[a:b], DT, axis=0), despike)  # (n, 2)
        w = min(window, b - a)
        if w > 1:
            # normalised box filter: edges average over the frames that exist
            kernel = np.ones(w)
            norm = np.convolve(np.ones(b - a), kernel, mode="same")
            v = np.stack([np.convolve(v[:, i], kernel, mode="same") / norm for i in range(2)], -1)
        vel[a:b] = v
    return vel


def make_track(xy, heading, valid, velocity=None, window: int = 5, despike: int = 0) -> Track:
    """Track with invalid frames zeroed; velocity by smoothed finite differences when not given."""
    valid = np.asarray(valid, bool)
    xy = np.where(valid[:, None], np.asarray(xy, float), 0.0)
    heading = np.where(valid, wrap_angle(np.asarray(heading, float)), 0.0)
    if velocity is None:
        velocity = smoothed_velocity(xy, valid, window, despike)
    velocity = np.where(valid[:, None], np.asarray(velocity, float), 0.0)
    return Track(xy=xy, heading=heading, velocity=velocity, valid=valid)


def ego_agent(center_xy: np.ndarray, heading: np.ndarray, spec: EgoSpec, cfg: ImportConfig, velocity=None) -> Agent:
    """The ego as an always-valid agent at its box centre (velocity from its poses: despiked, then smoothed)."""
    valid = np.ones(len(heading), bool)
    track = make_track(center_xy, heading, valid, velocity, cfg.velocity_smoothing_frames, cfg.ego_despike_frames)
    return Agent("ego", AgentType.VEHICLE, spec.length, spec.width, track)


def check_length(num_frames: int, source: str | Path) -> None:
    if num_frames - 1 - START_FRAME < MIN_FUTURE_FRAMES:
        raise ImporterError(
            source,
            f"log too short: {num_frames} frames at 10 Hz leave fewer than {MIN_FUTURE_FRAMES} after "
            f"{START_FRAME} history frames",
        )


# ------------------------------------------------------------------- lane geometry


def resample_n(polyline: np.ndarray, n: int) -> np.ndarray:
    """(n, 2) points equally spaced by arc length along polyline (P, 2)."""
    cum = arc_length(polyline)
    if cum[-1] <= 0:
        return np.repeat(polyline[:1], n, axis=0)
    s = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(s, cum, polyline[:, 0]), np.interp(s, cum, polyline[:, 1])], -1)


def lane_point_count(spacing: float, *polylines: np.ndarray) -> int:
    """Points per lane so the longest of its polylines is sampled at about ``spacing``."""
    longest = max(arc_length(p)[-1] for p in polylines)
    return max(int(np.ceil(longest / spacing)) + 1, 2)


def midline(left: np.ndarray, right: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centreline as the midpoint of the two boundaries resampled to the same count.

    As av2-api's ``compute_midpoint_line``: both boundaries (P, 2) in driving direction are
    resampled to n points by arc length and averaged. Returns (centre, left, right), each (n, 2).
    """
    n = lane_point_count(spacing, left, right)
    left_n, right_n = resample_n(left, n), resample_n(right, n)
    return 0.5 * (left_n + right_n), left_n, right_n


def boundaries_from_centerline(centerline: np.ndarray, width: float, spacing: float):
    """Left and right boundaries by offsetting a resampled centreline by +-width / 2.

    Returns (centre, left, right), each (n, 2).
    """
    n = lane_point_count(spacing, centerline)
    centre = resample_n(centerline, n)
    return centre, offset_polyline(centre, width / 2.0), offset_polyline(centre, -width / 2.0)


def width_from_polygon(polygon: np.ndarray, centerline: np.ndarray, cfg: ImportConfig) -> float:
    """Mean width of a lane strip: its area over its centreline length, clipped to sane widths."""
    length = arc_length(centerline)[-1]
    poly = shapely.Polygon(polygon).buffer(0)
    if length < 1e-3 or poly.is_empty:
        return cfg.default_lane_width
    return float(np.clip(poly.area / length, cfg.min_lane_width, cfg.max_lane_width))


def derive_connectivity(lanes: dict[str, Lane], cfg: ImportConfig) -> dict[str, Lane]:
    """Successors / predecessors where the source has none: an end meets a start, headings agree."""
    ids = list(lanes)
    ends = np.array([lanes[i].centerline[-1] for i in ids])  # (L, 2)
    starts = np.array([lanes[i].centerline[0] for i in ids])  # (L, 2)
    end_h = np.array([polyline_headings(lanes[i].centerline)[-2 if len(lanes[i].centerline) > 1 else 0] for i in ids])
    start_h = np.array([polyline_headings(lanes[i].centerline)[0] for i in ids])
    gap = np.linalg.norm(ends[:, None] - starts[None], axis=-1)  # (L, L)
    turn = np.abs(wrap_angle(start_h[None] - end_h[:, None]))  # (L, L)
    link = (gap < cfg.connect_distance) & (turn < cfg.connect_heading)
    np.fill_diagonal(link, False)
    out = {}
    for a, lane_id in enumerate(ids):
        succ = tuple(ids[b] for b in np.flatnonzero(link[a]))
        pred = tuple(ids[b] for b in np.flatnonzero(link[:, a]))
        out[lane_id] = replace(lanes[lane_id], successors=succ, predecessors=pred)
    return out


# ------------------------------------------------------------------- route


def _aligned_lanes(map_data: MapData, xy: np.ndarray, heading: float, cfg: ImportConfig) -> list[tuple[float, str]]:
    """(cost, lane id) of lanes whose polygon holds xy and whose direction matches; cost = |lateral
    offset| [m] + 2 m per radian of heading error, so that of overlapping connectors the one the car
    follows is cheapest."""
    ids = map_data.lane_ids
    hits = map_data.lane_tree.query(shapely.Point(xy), predicate="intersects")
    out = []
    for k in hits:
        lane = map_data.lanes[ids[k]]
        s, d = project_to_polyline(xy[None], lane.centerline)
        cum = arc_length(lane.centerline)
        seg = int(np.clip(np.searchsorted(cum, s[0]) - 1, 0, len(cum) - 2))
        lane_h = polyline_headings(lane.centerline)[seg]
        dh = abs(wrap_angle(heading - lane_h))
        if dh < cfg.route_heading:
            out.append((abs(float(d[0])) + 2.0 * dh, lane.id))
    return sorted(out)


def _path(map_data: MapData, a: str, b: str, depth: int) -> list[str] | None:
    """Shortest successor chain a -> ... -> b (exclusive of a), at most depth lanes long."""
    queue = deque([(a, [])])
    seen = {a}
    while queue:
        lane, path = queue.popleft()
        if len(path) >= depth:
            continue
        for nxt in map_data.lanes[lane].successors:
            if nxt == b:
                return path + [b]
            if nxt not in seen:
                seen.add(nxt)
                queue.append((nxt, path + [nxt]))
    return None


def route_from_path(map_data: MapData, xy: np.ndarray, heading: np.ndarray, cfg: ImportConfig) -> tuple[str, ...]:
    """Lanes the ego centre passes through (xy (F, 2), heading (F,)), in order and connected.

    The lane sequence is the cheapest over the whole path (Viterbi): per frame the candidates' cost
    (``_aligned_lanes``), per step 0 to stay, 0.5 to a successor, 10 to any other lane (a lane change,
    or a connector that crosses ours). Judging one frame at a time picked crossing connectors inside
    intersections (scene-0103: two 17-25 m jumps). Gaps left between consecutive lanes are filled with
    the shortest successor chain; lane changes (no chain) stay as a direct step.
    """
    per_frame = [c for c in (_aligned_lanes(map_data, p, float(h), cfg) for p, h in zip(xy, heading)) if c]
    cands = [[name for _, name in c] for c in per_frame]
    costs = [np.array([cost for cost, _ in c]) for c in per_frame]
    seq: list[str] = []
    if cands:
        total, back = costs[0], []
        for t in range(1, len(cands)):
            prev, cur = cands[t - 1], cands[t]
            step = np.array(
                [[0.0 if p == q else 0.5 if q in map_data.lanes[p].successors else 10.0 for q in cur] for p in prev]
            )  # (P, Q)
            acc = total[:, None] + step
            back.append(acc.argmin(0))
            total = acc.min(0) + costs[t]
        k = int(total.argmin())
        picks = [cands[-1][k]]
        for t in range(len(cands) - 2, -1, -1):
            k = int(back[t][k])
            picks.append(cands[t][k])
        picks = picks[::-1]
        # an unlinked step a -> b where b also holds every pose a was picked for is overlap, not a lane
        # change (crossing connectors under a stopped car): those poses go to b
        changed = True
        while changed:
            changed = False
            runs = list(dict.fromkeys(picks))
            for a, b in zip(runs, runs[1:]):
                at = [t for t, name in enumerate(picks) if name == a]
                if b not in map_data.lanes[a].successors and all(b in cands[t] for t in at):
                    picks = [b if name == a else name for name in picks]
                    changed = True
                    break
        seq = list(dict.fromkeys(picks))
    if not seq:  # the ego is off every lane: take the lane nearest to its first pose
        k = map_data.lane_tree.nearest(shapely.Point(xy[0]))
        return (map_data.lane_ids[int(k)],)
    route = [seq[0]]
    for b in seq[1:]:
        path = _path(map_data, route[-1], b, cfg.route_search_depth)
        route.extend(path if path else [b])
    # a lane can appear twice only through noise; keep first occurrences to stay a simple path
    return extend_route(map_data, tuple(dict.fromkeys(route)), xy[-1], cfg)


def extend_route(map_data: MapData, route: tuple[str, ...], last_xy: np.ndarray, cfg: ImportConfig):
    """Route lanes plus the straightest successors until ``route_ahead_m`` of road lies past ``last_xy``."""
    lanes = map_data.lanes
    last = lanes[route[-1]].centerline
    s, _ = project_to_polyline(np.asarray(last_xy, float)[None], last)
    ahead = float(arc_length(last)[-1] - s[0])
    out = list(route)
    while ahead < cfg.route_ahead_m and len(out) - len(route) < cfg.route_extension_lanes:
        cur = lanes[out[-1]].centerline
        h_end = polyline_headings(cur)[-2 if len(cur) > 1 else 0]
        nxt = [n for n in lanes[out[-1]].successors if n not in out]
        if not nxt:
            break
        best = min(nxt, key=lambda n: abs(wrap_angle(polyline_headings(lanes[n].centerline)[0] - h_end)))
        out.append(best)
        ahead += float(arc_length(lanes[best].centerline)[-1])
    return tuple(out)


# ------------------------------------------------------------------- reports


def ego_inside_fraction(map_data: MapData, ego: Agent, frames: slice | None = None) -> float:
    """Fraction of frames whose four ego corners all lie in the union of lanes and drivable areas."""

    corners = ego_corners(ego)[frames or slice(None)]
    return float(corners_inside(map_data.drivable_union, corners, 0.01).all(-1).mean())


def route_coverage(map_data: MapData, route: tuple[str, ...], ego: Agent, frames: slice | None = None) -> float:
    """Fraction of frames whose ego centre lies inside one of the route's lanes."""
    union = shapely.union_all([map_data.lanes[i].polygon for i in route]).buffer(0.01)
    xy = ego.track.xy[frames or slice(None)]
    return float(shapely.contains_xy(union, xy[:, 0], xy[:, 1]).mean())


def overlaps_at(ego: Agent, agents: tuple[Agent, ...], frame: int) -> list[dict]:
    """Agents whose box overlaps the ego box at ``frame``: [{"id", "type", "area_m2"}]."""
    ego_poly = shapely.Polygon(box_corners(ego.track.xy[frame], ego.track.heading[frame], ego.length, ego.width))
    out = []
    for a in agents:
        if not a.track.valid[frame]:
            continue
        poly = shapely.Polygon(box_corners(a.track.xy[frame], a.track.heading[frame], a.length, a.width))
        area = ego_poly.intersection(poly).area
        if area > 0:
            out.append({"id": a.id, "type": a.type.value, "area_m2": round(float(area), 3)})
    return out


def overlaps_in_log(ego: Agent, agents: tuple[Agent, ...], frames: slice) -> list[dict]:
    """Agents whose box overlaps the logged ego box in any of ``frames``: [{"id", "first_frame", "frames"}].

    Replaying the log would collide there whatever the planner does: worth knowing before scoring.
    """
    idx = np.arange(ego.track.num_frames)[frames]
    ego_polys = shapely.polygons(ego_corners(ego)[idx])  # (F',)
    out = []
    for a in agents:
        ok = a.track.valid[idx]
        if not ok.any():
            continue
        corners = box_corners(a.track.xy[idx][ok], a.track.heading[idx][ok], a.length, a.width)  # (n, 4, 2)
        hit = shapely.intersects(ego_polys[ok], shapely.polygons(corners))
        if hit.any():
            hit_frames = idx[ok][hit]
            out.append({"id": a.id, "first_frame": int(hit_frames[0]), "frames": int(hit.sum())})
    return out


# ------------------------------------------------------------------- assembly


def assemble_scene(
    source: str | Path,
    map_data: MapData,
    ego_center: np.ndarray,
    ego_heading: np.ndarray,
    agents: list[Agent],
    metadata: dict,
    traffic_lights: dict | None = None,
    ego_velocity: np.ndarray | None = None,
    spec: EgoSpec = EgoSpec(),
    cfg: ImportConfig = DEFAULT_CONFIG,
):
    """Build the ``Scene`` (start_frame 20) with the derived route and the import report.

    ego_center (F, 2) box centres, ego_heading (F,); metadata must hold name, description,
    source, license. Adds to metadata: route_coverage, ego_inside_drivable_fraction (both over
    the simulated frames), overlaps_at_start (agents whose box touches the ego at t = 0) and
    overlaps_in_log (agents the logged ego box touches at any simulated frame).
    """
    if not map_data.lanes:
        raise ImporterError(source, "the map has no lanes")
    check_length(len(ego_heading), source)
    ego = ego_agent(ego_center, ego_heading, spec, cfg, ego_velocity)
    sim = slice(START_FRAME, None)
    limit = None
    if "speed_limits" in metadata.get("missing", []):
        lanes, limit = raise_missing_speed_limits(map_data.lanes, ego.track.speed[sim], cfg.connector_speed_limit)
        map_data = replace(map_data, lanes=lanes)
    route = route_from_path(map_data, ego.track.xy[sim], ego.track.heading[sim], cfg)
    agents_t = tuple(agents)
    meta = dict(metadata)
    if not traffic_lights:  # no light in the source: red where the logged ego waited at a junction
        traffic_lights, stops = infer_stops(map_data, route, ego, START_FRAME, DT)
        meta["inferred_stops"] = stops
        if stops:
            meta["derived"] = list(meta.get("derived", [])) + [
                f"red lights at {len(stops)} wait(s) of the logged ego at a junction entry (inferred_stops)"
            ]
    meta["route_coverage"] = round(route_coverage(map_data, route, ego, sim), 4)
    meta["ego_inside_drivable_fraction"] = round(ego_inside_fraction(map_data, ego, sim), 4)
    meta["overlaps_at_start"] = overlaps_at(ego, agents_t, START_FRAME)
    meta["overlaps_in_log"] = overlaps_in_log(ego, agents_t, sim)
    meta["assumed"] = assumptions(meta, limit)
    scene = Scene(
        name=meta["name"],
        dt=DT,
        start_frame=START_FRAME,
        map=map_data,
        route=route,
        ego=ego,
        agents=agents_t,
        traffic_lights=traffic_lights or {},
        ego_spec=spec,
        metadata=meta,
    )
    meta["import_warnings"] = import_warnings(scene)  # the dict is the scene's own: filled in place
    return scene
