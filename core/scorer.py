"""PDM scorer (docs/spec/pdm-and-cls.md §2): every sub-score of C ego candidates against a forecast, over any horizon window.

Pure functions. Candidates are simulated rear-axle states (C, F, STATE_DIM) at DT from now (the
output of ``tracking.simulate_plans``); a window ``w`` scores frames [0, w] only (PDM_tb: w = t_b / DT,
PDM_T: w = 80). Everything (collisions, TTC, area masks, DDC, progress end point, comfort) is
evaluated on the window's ego frames only. Multiplicative metrics NC x DAC x DDC, weighted EP (5), TTC (5), C (2),
progress normalised jointly over the candidate set (spec §2.4): scores are only comparable within
one call; ``score_groups`` scores anchor groups with their own futures as one set (one progress scale).

    ctx = ScoringContext.from_observation(obs, centerline)
    res = score_candidates(states, Forecast.constant_velocity(obs, 81), ctx, window=40)   # (C,)
    res = score_against_futures(states, [f1, f2, ...], ctx, window=80)                   # (C, E)

Window and TTC: the ego is scored on frames [0, w] only; TTC's constant-velocity look-ahead from frame t
compares with the forecast at t + d (d <= 0.9 s) and, like PDM (4 s proposals, 8 s forecast), uses forecast
frames past w when the forecast has them (``ScorerConfig.ttc_past_window``; offsets past the forecast are
skipped). Other documented choices: TTC extrapolates along the heading with the signed speed vx;
the comfort accel/jerk window is min(n, 41) made odd (41 = PDM's n at 4 s); ignore lists are per
candidate and seeded with ``collided_ids``; progress projections are clipped to the centerline.

Speed: every call is one pass. The ego part runs once over all candidates; the contacts of every (group,
future) pair and every ego shift (NC's and TTC's) come from one compiled search (``collision.box_contacts``)
that makes the same floating-point tests as the per-pair numpy code, so the scores are bitwise the same.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numba
import numpy as np
import shapely

from .collision import COLLISION_TYPES, FRONT_ANGLE, REAR_ANGLE, bearing, box_contacts, classify, is_at_fault
from .comfort import PDM_COMFORT, ComfortConfig, comfort_checks, is_comfortable
from .datatypes import DT, STATE_DIM, EgoSpec, LightState, MapData, Observation, StateIndex
from .forecast import Forecast
from .geometry import arc_length, box_corners, project_to_polyline
from .inside import IN, UNSURE, BoxGrid, PolygonIndex, box_grid, grid_cell, locate, polygon_index

NAMES: dict[str, str] = {
    "no_collision": "no at-fault collision: 1, 0.5 (static object), 0 (agent) (multiplier)",
    "drivable": "drivable area compliance: 0 if a corner leaves every drivable polygon (multiplier)",
    "direction": "driving direction compliance: 1 / 0.5 / 0 by longest off-route run <2 m / <6 m (multiplier)",
    "progress_raw": "[m] centre progress along the centerline over the window",
    "progress": "progress normalised by the best multiplied progress of the candidate set (weight 5)",
    "ttc": "time to collision: 0 if a CV-extrapolated contact within 0.9 s ahead (weight 5)",
    "comfort": "all six Savitzky-Golay comfort checks pass (weight 2)",
    "multiplier": "no_collision * drivable * direction",
    "total": "multiplier * (5 progress + 5 ttc + 2 comfort) / 12",
    "collision_step": "first at-fault collision frame (-1 if none)",
    "collision_agent": "agent of the first at-fault collision",
    "collision_type": "type of the first at-fault collision",
    "contact_step": "first contact frame of any kind, at fault or not (-1 if none)",
    "contact_agent": "agent of the first contact",
    "contact_type": "type of the first contact (e.g. ACTIVE_REAR when hit from behind)",
    "ttc_step": "first frame whose TTC check failed (-1 if none)",
    "ttc_agent": "agent of the first TTC failure",
    "multiple_lanes": "(C, n) ego corners in >= 2 polygons and no polygon holds all four",
    "non_drivable": "(C, n) some corner in no drivable polygon",
    "oncoming": "(C, n) box centre in no on-route lane",
    "intersection": "(C, n) rear axle in a lane connector",
}


@dataclass(frozen=True)
class ScorerConfig:
    weight_progress: float = 5.0
    weight_ttc: float = 5.0
    weight_comfort: float = 2.0
    progress_threshold: float = 0.1  # [m] below this best progress, EP = 1 (spec §2.4)
    direction_full: float = 2.0  # [m] longest off-route run below this: DDC 1 (spec §2.2)
    direction_half: float = 6.0  # [m] below this: DDC 0.5, else 0
    static_penalty: float = 0.5  # NC for an at-fault hit of a static object
    ttc_offsets: tuple[int, ...] = (0, 3, 6, 9)  # [frames] CV ego extrapolation offsets (spec §2.3)
    ttc_min_speed: float = 5e-3  # [m/s] no TTC check below this ego speed
    ttc_past_window: bool = True  # TTC at the window's last frames may look into forecast frames past it
    comfort: ComfortConfig = PDM_COMFORT

    def __post_init__(self):
        if any(int(d) != d or d < 0 for d in self.ttc_offsets):
            raise ValueError(f"ScorerConfig: ttc_offsets must be frame counts >= 0, got {self.ttc_offsets}")


@dataclass(frozen=True)
class ScoringContext:
    """Map-side inputs of the scorer, prepared once per tick.

    polygons: drivable polygons (lanes, connectors, drivable areas); bounds (L, 4); on_route (L,) bool
    lanes of the route's roadblocks (spec §2.1); connector (L,) bool (the INTERSECTION layer);
    centerline (P, 2) for progress; red_lights: on-route RED connector polygons by token
    ``red_light_<lane>`` (IDM obstacles for proposals, ignored by NC/TTC, spec §1.3).
    """

    polygons: tuple
    bounds: np.ndarray
    on_route: np.ndarray
    connector: np.ndarray
    centerline: np.ndarray
    ego_spec: EgoSpec
    red_lights: dict = field(default_factory=dict)

    @staticmethod
    def build(
        map: MapData,
        route: Sequence[str],
        ego_spec: EgoSpec,
        centerline: np.ndarray,
        traffic_lights: dict[str, LightState] | None = None,
    ) -> ScoringContext:
        centerline = np.asarray(centerline, float)
        if centerline.ndim != 2 or centerline.shape[1] != 2 or len(centerline) < 2:
            raise ValueError(f"ScoringContext: centerline must be (P >= 2, 2), got {centerline.shape}")
        if not np.isfinite(centerline).all():
            raise ValueError("ScoringContext: centerline contains NaN or infinite points")
        route = set(route)
        blocks = {map.lanes[i].roadblock for i in route if i in map.lanes and map.lanes[i].roadblock is not None}
        lanes = list(map.lanes.values())
        on_route = [ln.id in route or (ln.roadblock is not None and ln.roadblock in blocks) for ln in lanes]
        polys = list(map.drivable_polygons)  # lanes first, in map.lanes order
        n_extra = len(polys) - len(lanes)
        lights = traffic_lights or {}
        red = {
            f"red_light_{i}": map.lanes[i].polygon
            for i in route
            if i in map.lanes and map.lanes[i].is_connector and lights.get(i) == LightState.RED
        }
        return ScoringContext(
            polygons=tuple(polys),
            bounds=shapely.bounds(np.array(polys, dtype=object)).reshape(-1, 4),
            on_route=np.array(on_route + [False] * n_extra, bool),
            connector=np.array([ln.is_connector for ln in lanes] + [False] * n_extra, bool),
            centerline=centerline,
            ego_spec=ego_spec,
            red_lights=red,
        )

    @staticmethod
    def from_observation(obs: Observation, centerline: np.ndarray) -> ScoringContext:
        return ScoringContext.build(obs.map, obs.route, obs.ego_spec, centerline, obs.traffic_lights)

    @property
    def polygon_index(self) -> PolygonIndex:
        """``polygons`` indexed for the compiled point-in-polygon test (core.inside), shared by contexts on one map."""
        return polygon_index(self.polygons)

    @property
    def bounds_grid(self) -> BoxGrid:
        """``bounds`` on a grid (core.inside.BoxGrid): a point's candidate polygons, shared by contexts on one map."""
        return box_grid(self.polygons, self.bounds)


@dataclass(frozen=True)
class ScoreResult:
    """Sub-scores with one row per candidate: shape (C,) from ``score_candidates``, (C, E) from
    ``score_against_futures``; masks are (C, n) with n = window + 1 frames (forecast-independent).
    Names and meanings: ``NAMES``."""

    no_collision: np.ndarray
    drivable: np.ndarray
    direction: np.ndarray
    progress_raw: np.ndarray
    progress: np.ndarray
    ttc: np.ndarray
    comfort: np.ndarray
    multiplier: np.ndarray
    total: np.ndarray
    collision_step: np.ndarray
    collision_agent: np.ndarray
    collision_type: np.ndarray
    contact_step: np.ndarray
    contact_agent: np.ndarray
    contact_type: np.ndarray
    ttc_step: np.ndarray
    ttc_agent: np.ndarray
    multiple_lanes: np.ndarray
    non_drivable: np.ndarray
    oncoming: np.ndarray
    intersection: np.ndarray
    comfort_checks: dict = field(default_factory=dict)  # check name -> (C,) bool
    window: int = 0  # last scored frame

    names = NAMES

    @property
    def best(self) -> int:
        """Index of the highest total (ties: lowest index, as PDM's argmax); (C,) results only."""
        return int(np.argmax(self.total))

    def as_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "comfort_checks"}
        out.update({f"comfort_{k}": v for k, v in self.comfort_checks.items()})
        return out


# --------------------------------------------------------------------------------------------------
# forecast-independent part: ego geometry, area masks, DAC, DDC, progress, comfort


@dataclass(frozen=True)
class _Ego:
    n: int
    corners: np.ndarray  # (C, n, 4, 2)
    centre: np.ndarray  # (C, n, 2)
    rear: np.ndarray  # (C, n, 2)
    heading: np.ndarray  # (C, n)
    speed: np.ndarray  # (C, n) [m/s] signed longitudinal
    radius: float  # [m] half diagonal
    half: tuple  # [m] (half length, half width)
    masks: dict  # name -> (C, n) bool
    drivable: np.ndarray  # (C,)
    direction: np.ndarray  # (C,)
    progress_raw: np.ndarray  # (C,)
    checks: dict  # name -> (C,) bool


def _check_states(states: np.ndarray, window: int | None) -> tuple[np.ndarray, int]:
    states = np.asarray(states, float)
    if states.ndim != 3 or states.shape[-1] != STATE_DIM:
        raise ValueError(f"scorer: candidates must be (C, F, {STATE_DIM}) simulated states, got {states.shape}")
    c, f, _ = states.shape
    if c == 0 or f < 2:
        raise ValueError(f"scorer: need at least one candidate with >= 2 frames, got (C={c}, F={f})")
    if not np.isfinite(states).all():
        raise ValueError("scorer: candidate states contain NaN or infinite values")
    window = f - 1 if window is None else int(window)
    if not 1 <= window <= f - 1:
        raise ValueError(f"scorer: window must be a frame index in [1, {f - 1}], got {window}")
    return states[:, : window + 1], window


def area_masks(corners: np.ndarray, centre: np.ndarray, rear: np.ndarray, ctx: ScoringContext) -> dict:
    """Ego-area masks (C, n) bool (spec §2.1) from corners (C, n, 4, 2), centres and rear axles (C, n, 2)."""
    c, n = corners.shape[:2]
    pts = np.concatenate([corners, centre[..., None, :], rear[..., None, :]], -2).reshape(-1, 2)  # (M, 2)
    index, grid = ctx.polygon_index, ctx.bounds_grid
    masks, decided = _masks_one_pass(
        pts, ctx.bounds, ctx.on_route, ctx.connector, *grid.arrays, *index.arrays
    )  # (4, C x n)
    if not decided:  # a pair the compiled test could not decide: the pair path, where shapely decides it
        k, idx = _bbox_pairs(pts, ctx.bounds, ctx.on_route, ctx.connector)  # (polygon, point) pairs to test
        inside = index.contains(k, pts[idx, 0], pts[idx, 1])  # shapely.contains_xy's answers
        masks = _masks_from_pairs(k, idx, inside, len(ctx.polygons), c * n)
    return dict(zip(("multiple_lanes", "non_drivable", "oncoming", "intersection"), masks.reshape(4, c, n)))


@numba.njit(cache=True)
def _masks_one_pass(
    pts, bounds, on_route, connector, gx0, gy0, gcell, gnx, gny, gstart, gitems, flip, verts, y0, h, bin_offset,
    bin_start, edges,
):  # fmt: skip
    """``_masks_from_pairs`` of ``_bbox_pairs``' pairs tested by ``core.inside.locate``, frame by frame without the
    pair arrays (the pairs' order does not matter: counts and ors); (masks, False) at the first undecided pair.
    A point's candidate polygons are its cell's in the bounds' grid (g*: ``BoxGrid.arrays``), ascending: the same
    pairs as a scan of every polygon's bounds."""
    num_frames, num_polys = len(pts) // 6, len(bounds)
    out = np.zeros((4, num_frames), np.bool_)
    held = np.zeros(num_polys, np.int64)  # corners of the frame inside polygon k
    touched = np.empty(num_polys, np.int64)  # the frame's polygons with held > 0 (a real map has hundreds)
    corner_in = np.zeros(4, np.bool_)
    for p in range(num_frames):
        n_touched = 0
        corner_in[:] = False
        centre_in, rear_in = False, False
        for kind in range(6):
            x, y = pts[6 * p + kind, 0], pts[6 * p + kind, 1]
            c = grid_cell(x, y, gx0, gy0, gcell, gnx, gny)
            if c < 0:
                continue
            for q in range(gstart[c], gstart[c + 1]):
                k = gitems[q]
                if (kind == 4 and not on_route[k]) or (kind == 5 and not connector[k]):
                    continue
                if not (x >= bounds[k, 0] and x <= bounds[k, 2] and y >= bounds[k, 1] and y <= bounds[k, 3]):
                    continue
                state = locate(k, x, y, flip, verts, y0, h, bin_offset, bin_start, edges)
                if state == UNSURE:
                    return out, False
                if state == IN:
                    if kind < 4:
                        if held[k] == 0:
                            touched[n_touched] = k
                            n_touched += 1
                        held[k] += 1
                        corner_in[kind] = True
                    elif kind == 4:
                        centre_in = True
                    else:
                        rear_in = True
        one_holds_all = False
        for t in range(n_touched):
            one_holds_all |= held[touched[t]] == 4
            held[touched[t]] = 0
        out[0, p] = n_touched >= 2 and not one_holds_all
        out[1, p] = not (corner_in[0] and corner_in[1] and corner_in[2] and corner_in[3])
        out[2, p] = not centre_in
        out[3, p] = rear_in
    return out, True


@numba.njit(cache=True)
def _bbox_pairs(pts, bounds, on_route, connector):
    """(polygon k, point i) pairs whose point lies in the polygon's bounding box, for the points a mask reads:
    corners (i % 6 < 4) everywhere, box centres (4) on route lanes, rear axles (5) in connectors."""
    ks, idx = np.empty(len(bounds) * len(pts), np.int64), np.empty(len(bounds) * len(pts), np.int64)
    m = 0
    for k in range(len(bounds)):
        x0, y0, x1, y1 = bounds[k, 0], bounds[k, 1], bounds[k, 2], bounds[k, 3]
        for i in range(len(pts)):
            kind = i % 6
            if (kind == 4 and not on_route[k]) or (kind == 5 and not connector[k]):
                continue
            if pts[i, 0] >= x0 and pts[i, 0] <= x1 and pts[i, 1] >= y0 and pts[i, 1] <= y1:
                ks[m], idx[m] = k, i
                m += 1
    return ks[:m], idx[:m]


@numba.njit(cache=True)
def _masks_from_pairs(ks, idx, inside, num_polys, num_frames):
    """(4, P) masks multiple_lanes, non_drivable, oncoming, intersection of P ego frames from the pairs' tests:
    corners held per polygon, corners held by any polygon, centre on a route lane, rear axle in a connector."""
    held = np.zeros((num_frames, num_polys), np.int64)  # corners of frame p inside polygon k
    corner_in = np.zeros((num_frames, 4), np.bool_)
    centre_in, rear_in = np.zeros(num_frames, np.bool_), np.zeros(num_frames, np.bool_)
    for q in range(len(ks)):
        if inside[q]:
            p, kind = idx[q] // 6, idx[q] % 6
            if kind < 4:
                held[p, ks[q]] += 1
                corner_in[p, kind] = True
            elif kind == 4:
                centre_in[p] = True
            else:
                rear_in[p] = True
    out = np.zeros((4, num_frames), np.bool_)
    for p in range(num_frames):
        polys, one_holds_all = 0, False
        for k in range(num_polys):
            polys += held[p, k] > 0
            one_holds_all |= held[p, k] == 4
        out[0, p] = polys >= 2 and not one_holds_all
        out[1, p] = not (corner_in[p, 0] and corner_in[p, 1] and corner_in[p, 2] and corner_in[p, 3])
        out[2, p] = not centre_in[p]
        out[3, p] = rear_in[p]
    return out


def _direction(centre: np.ndarray, oncoming: np.ndarray, cfg: ScorerConfig) -> np.ndarray:
    """DDC (C,): longest contiguous run of centre travel off the route lanes (spec §2.2)."""
    c, n = oncoming.shape
    disp = np.zeros((c, n))
    disp[:, 1:] = np.linalg.norm(np.diff(centre, axis=1), axis=-1)
    disp *= oncoming
    run = np.concatenate([np.zeros((c, 1), int), np.cumsum(oncoming[:, 1:] != oncoming[:, :-1], axis=1)], 1)
    sums = np.zeros((c, n))
    np.add.at(sums, (np.repeat(np.arange(c), n), run.ravel()), disp.ravel())
    m = sums.max(1)
    return np.where(m < cfg.direction_full, 1.0, np.where(m < cfg.direction_half, 0.5, 0.0))


@dataclass(frozen=True, eq=False)
class EgoGeometry:
    """The window-independent part of scoring one states array (C, F, STATE_DIM): the ego box's corners, centres,
    rear axles and headings and the area masks at every frame (the costly part: point-in-polygon tests).
    ``score_candidates`` / ``score_against_futures`` given it slice it to their window instead of computing it
    again: the refine scores its candidates over two windows (the futures' and the observed world's 4 s)."""

    states: np.ndarray  # the array it was computed from (the scorers check that they are given that one)
    ctx: ScoringContext
    corners: np.ndarray  # (C, F, 4, 2)
    centre: np.ndarray  # (C, F, 2)
    masks: dict  # name -> (C, F) bool


def ego_geometry(states: np.ndarray, ctx: ScoringContext) -> EgoGeometry:
    """``EgoGeometry`` of candidates (C, F, STATE_DIM) on ``ctx``'s map."""
    checked, _ = _check_states(states, None)
    centre, corners = _box(checked, ctx.ego_spec)
    return EgoGeometry(states, ctx, corners, centre, area_masks(corners, centre, checked[..., :2], ctx))


def _box(states: np.ndarray, spec: EgoSpec) -> tuple[np.ndarray, np.ndarray]:
    """Ego box centres (C, n, 2) and corners (C, n, 4, 2) of rear-axle states (C, n, STATE_DIM)."""
    heading = states[..., StateIndex.HEADING]
    centre = states[..., :2] + spec.rear_axle_to_center * np.stack([np.cos(heading), np.sin(heading)], -1)
    return centre, box_corners(centre, heading, spec.length, spec.width)


def _use_geometry(geometry: EgoGeometry | None, states, ctx: ScoringContext) -> None:
    if geometry is not None and (geometry.states is not states or geometry.ctx is not ctx):
        raise ValueError("scorer: geometry was computed from other states or another scoring context")


def _ego(states: np.ndarray, ctx: ScoringContext, cfg: ScorerConfig, geometry: EgoGeometry | None = None) -> _Ego:
    """The forecast-independent part over the window's frames (C, n, STATE_DIM), from ``geometry`` where given."""
    spec = ctx.ego_spec
    c, n, _ = states.shape
    rear = states[..., :2]
    heading = states[..., StateIndex.HEADING]
    if geometry is None:
        centre, corners = _box(states, spec)  # (C, n, 2), (C, n, 4, 2)
        masks = area_masks(corners, centre, rear, ctx)
    else:  # every frame's box and masks depend on that frame alone: the window's are the first n
        centre, corners = geometry.centre[:, :n], geometry.corners[:, :n]
        masks = {k: v[:, :n] for k, v in geometry.masks.items()}
    # spec §2.3 progress: centre projected on the centerline at t = 0 and at the window end.
    s, _ = project_to_polyline(np.concatenate([centre[:, 0], centre[:, -1]]), ctx.centerline)
    s = np.clip(s, 0.0, arc_length(ctx.centerline)[-1])
    checks = comfort_checks(states[..., StateIndex.AX], states[..., StateIndex.AY], heading, cfg=cfg.comfort)
    return _Ego(
        n=n,
        corners=corners,
        centre=centre,
        rear=rear,
        heading=heading,
        speed=states[..., StateIndex.VX],
        radius=0.5 * float(np.hypot(spec.length, spec.width)),
        half=(0.5 * spec.length, 0.5 * spec.width),
        masks=masks,
        drivable=np.where(masks["non_drivable"].any(1), 0.0, 1.0),
        direction=_direction(centre, masks["oncoming"], cfg),
        progress_raw=np.maximum(0.0, s[c:] - s[:c]),
        checks=checks,
    )


# --------------------------------------------------------------------------------------------------
# forecast-dependent part: NC and TTC of every (group, future) pair in one pass


def _check_forecast(forecast: Forecast, n: int) -> None:
    if not isinstance(forecast, Forecast):
        raise ValueError(f"scorer: forecast must be a Forecast, got {type(forecast).__name__}")
    if abs(forecast.dt - DT) > 1e-9:
        raise ValueError(f"scorer: forecast time step {forecast.dt} s differs from the candidates' {DT} s")
    if forecast.num_frames < n:
        raise ValueError(f"scorer: forecast has {forecast.num_frames} frames, the window needs {n}")


@dataclass(frozen=True)
class _Agents:
    """The agents of P = G x E (group, future) pairs, laid out per group: group g's pairs p = g * E + e
    (future e; a group with fewer futures leaves its last pairs empty) fill slots [0, J_g) of row g, and the
    rows are padded to J = max J_g with agents that are never valid. Over NF frames; the frames a pair's
    forecast does not provide (or that the scorer must not read) are invalid. Flat index j = g * J + slot."""

    ids: np.ndarray  # (G * J,) object
    pair: np.ndarray  # (G * J,) int
    is_agent: np.ndarray  # (G * J,) bool
    poses: np.ndarray  # (G, J, NF, 3) box centres
    valid: np.ndarray  # (G, J, NF) bool
    speeds: np.ndarray  # (G * J, NF) [m/s]
    half: np.ndarray  # (G * J, 2) [m] half length, half width
    radius: np.ndarray  # (G, J) [m] half diagonal

    @property
    def flat_poses(self) -> np.ndarray:
        return self.poses.reshape(-1, *self.poses.shape[2:])  # (G * J, NF, 3), row j


def _stack_agents(forecasts: Sequence[Sequence[Forecast]], e: int, collided: set, nf: int, frames: int) -> _Agents:
    """Every pair's agents not in ``collided``, each pair read on its first min(F, nf) frames, padded to ``frames``."""
    parts = []  # (group, slot, pair, forecast, agent indices, frames read)
    for g, group in enumerate(forecasts):
        slot = 0
        for k, fc in enumerate(group):
            idx = np.flatnonzero([i not in collided for i in fc.ids]) if collided else np.arange(fc.num_agents)
            if len(idx):
                parts.append((g, slot, g * e + k, fc, idx, min(fc.num_frames, nf)))
                slot += len(idx)
    width = max([slot + len(idx) for _, slot, _, _, idx, _ in parts], default=0)
    num_g = len(forecasts)
    poses, valid = np.zeros((num_g, width, frames, 3)), np.zeros((num_g, width, frames), bool)
    speeds, sizes = np.zeros((num_g, width, frames)), np.zeros((num_g, width, 2))
    ids, pair = np.full((num_g, width), "", dtype=object), np.full((num_g, width), -1)
    is_agent = np.zeros((num_g, width), bool)
    for g, slot, p, fc, idx, f in parts:
        j = slice(slot, slot + len(idx))
        poses[g, j, :f], speeds[g, j, :f] = fc.poses[idx, :f], fc.speeds[idx, :f]
        valid[g, j, :f] = fc.valid_mask[idx, :f]
        sizes[g, j], is_agent[g, j], pair[g, j] = fc.sizes[idx], fc.is_agent[idx], p
        ids[g, j] = np.array(fc.ids, object)[idx]
    half = 0.5 * sizes
    return _Agents(
        ids.ravel(), pair.ravel(), is_agent.ravel(), poses, valid, speeds.reshape(-1, frames), half.reshape(-1, 2),
        np.hypot(half[..., 0], half[..., 1]),
    )  # fmt: skip


def _first_counted(c, a, key, counts, ignore_if, num_c, num_a):
    """Per-candidate ignore lists (spec §2.2): a hit counts only before the first non-counting hit of its agent."""
    first_ignored = np.full((num_c, num_a), np.iinfo(np.int64).max)
    np.minimum.at(first_ignored, (c[ignore_if], a[ignore_if]), key[ignore_if])
    return counts & (key < first_ignored[c, a])


def _first_per_cell(cell: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Hit indices (one per output cell) of the first entry of each cell in a cell-sorted order."""
    if len(order) == 0:
        return order
    _, first = np.unique(cell[order], return_index=True)
    return order[first]


def _hits(ego: _Ego, ag: _Agents, c: int, sx: np.ndarray, sy: np.ndarray, d: np.ndarray):
    """Box contacts of the ego at t shifted by (sx, sy) (S, R, n) with the agents at t + d[s], for every shift s,
    candidate row r = g * c + i of group g and agent j of group g. Returns (j, s, t, i, r) (K,) in the order
    j, s, t, i: within a pair and a shift by agent, then step, then candidate (the per-pair order, which
    breaks ties between agents when the first event of a candidate is picked)."""
    num_s, rows, n = sx.shape
    ex, ey = ego.centre[None, ..., 0] + sx, ego.centre[None, ..., 1] + sy  # (S, R, n)
    gx, gy = ex.reshape(num_s, -1, c, n), ey.reshape(num_s, -1, c, n)  # (S, G, C, n)
    # coarse stage: agents near the circle around all candidates of their group at each step
    mx, my = 0.5 * (gx.max(2) + gx.min(2)), 0.5 * (gy.max(2) + gy.min(2))  # (S, G, n)
    spread = np.sqrt(((gx - mx[:, :, None]) ** 2 + (gy - my[:, :, None]) ** 2).max(2)) + ego.radius
    heading = ag.poses[..., 2]  # (G, J, NF)
    hits = box_contacts(
        ex, ey, np.cos(ego.heading), np.sin(ego.heading), np.stack([mx, my, spread]),
        np.ascontiguousarray(ag.poses[..., 0]), np.ascontiguousarray(ag.poses[..., 1]), np.cos(heading),
        np.sin(heading), ag.valid, ag.radius, ag.half.reshape(*ag.radius.shape, 2), d, c, ego.radius,
        np.array(ego.half),
    )  # fmt: skip
    return tuple(hits.T)


def _collisions(ego: _Ego, forecasts: Sequence[Sequence[Forecast]], collided: set, cfg: ScorerConfig) -> dict:
    """NC and TTC plus first-event details of every candidate of group g against every future of g:
    arrays (G, E, C) (E = the most futures of a group; missing futures keep the defaults).

    One pass over all pairs and all ego shifts (NC's, then TTC's constant-velocity offsets): the
    predicates are the per-pair ones evaluated elementwise, so the results equal one call per pair."""
    num_g, e = len(forecasts), max(len(x) for x in forecasts)
    rows, n = ego.corners.shape[:2]
    c = rows // num_g
    shape = (num_g, e, c)
    out = {
        "no_collision": np.ones(shape),
        "collision_step": np.full(shape, -1),
        "collision_agent": np.full(shape, "", dtype=object),
        "collision_type": np.full(shape, "", dtype=object),
        "contact_step": np.full(shape, -1),
        "contact_agent": np.full(shape, "", dtype=object),
        "contact_type": np.full(shape, "", dtype=object),
        "ttc": np.ones(shape),
        "ttc_step": np.full(shape, -1),
        "ttc_agent": np.full(shape, "", dtype=object),
    }
    # TTC looks up to max(offsets) frames past the window's last ego frame when the forecast has them
    # (PDM scores 4 s proposals against 8 s of forecast, spec §2.3); NC uses frames [0, n) only.
    offsets = np.asarray(cfg.ttc_offsets, int)
    reach = n + int(offsets.max(initial=0))
    ag = _stack_agents(forecasts, e, collided, reach if cfg.ttc_past_window else n, reach)
    if len(ag.ids) == 0:
        return out
    flat = {k: v.reshape(-1) for k, v in out.items()}  # views: cell = pair * C + candidate
    num_a, num_cells, xy = len(ag.ids), num_g * e * c, ag.flat_poses
    off_lane = ego.masks["multiple_lanes"] | ego.masks["non_drivable"]  # (R, n)
    types = np.array([x.value for x in COLLISION_TYPES], dtype=object)
    # shift 0: NC (spec §2.2), the ego at t against the forecast at t; TTC (spec §2.3): the ego at t
    # extrapolated by d frames at constant velocity against the forecast at t + d, one shift per offset d != 0
    # (d = 0 is NC's shift: the same contacts)
    shift_d = np.array([0] + [d for d in offsets if d != 0], int)  # (S,) frames
    of_shift = np.where(offsets == 0, 0, np.cumsum(offsets != 0))  # (O,) the shift of each offset
    dist = ego.speed[None] * shift_d[1:, None, None] * DT  # (S - 1, R, n)
    cos_h, sin_h = np.cos(ego.heading), np.sin(ego.heading)
    zero = np.zeros((1, rows, n))
    sx, sy = np.concatenate([zero, dist * cos_h]), np.concatenate([zero, dist * sin_h])  # (S, R, n)
    j, s, t, i, r = _hits(ego, ag, c, sx, sy, shift_d)
    cell = ag.pair[j] * c + i

    # --- NC
    m = s == 0
    jn, tn, cn, rn = j[m], t[m], cell[m], r[m]
    if len(jn):
        code = classify(
            np.abs(ego.speed[rn, tn]), ego.rear[rn, tn], ego.heading[rn, tn], ego.centre[rn, tn], ego.half,
            ag.is_agent[jn], ag.speeds[jn, tn], xy[jn, tn, :2], xy[jn, tn, 2], ag.half[jn],
        )  # fmt: skip
        fault = is_at_fault(code, off_lane[rn, tn])
        counted = _first_counted(i[m], jn, tn, fault, ~fault, c, num_a)
        penalty = np.where(ag.is_agent[jn], 0.0, cfg.static_penalty)
        order = np.lexsort((penalty, tn, cn))  # by cell, then step, then worst penalty
        k = _first_per_cell(cn, order)
        flat["contact_step"][cn[k]], flat["contact_agent"][cn[k]] = tn[k], ag.ids[jn[k]]
        flat["contact_type"][cn[k]] = types[code[k]]
        nc = np.ones(num_cells)
        np.minimum.at(nc, cn[counted], penalty[counted])
        flat["no_collision"][:] = nc
        k = _first_per_cell(cn, order[counted[order]])
        flat["collision_step"][cn[k]], flat["collision_agent"][cn[k]] = tn[k], ag.ids[jn[k]]
        flat["collision_type"][cn[k]] = types[code[k]]

    # --- TTC: each contact of a shift once per offset of that shift, none for a standing ego
    h, o = np.nonzero(of_shift[None] == s[:, None])  # (hit, offset)
    moving = np.abs(ego.speed[r[h], t[h]]) >= cfg.ttc_min_speed
    h, o = h[moving], o[moving]
    if len(h):
        j, s, t, i, r, cell = j[h], s[h], t[h], i[h], r[h], cell[h]
        risky = off_lane | ego.masks["intersection"]
        rear = ego.rear[r, t] + np.stack([sx[s, r, t], sy[s, r, t]], -1)
        ang = bearing(rear, ego.heading[r, t], xy[j, t + offsets[o], :2])
        q = (ang < FRONT_ANGLE) | (risky[r, t] & (ang <= REAR_ANGLE))
        key = t * len(offsets) + o
        counted = _first_counted(i, j, key, q, ~q, c, num_a)
        order = np.lexsort((key, cell))
        k = _first_per_cell(cell, order[counted[order]])
        flat["ttc"][cell[k]], flat["ttc_step"][cell[k]], flat["ttc_agent"][cell[k]] = 0.0, t[k], ag.ids[j[k]]
    return out


# --------------------------------------------------------------------------------------------------
# aggregation (spec §2.4)

_MASKS = ("multiple_lanes", "non_drivable", "oncoming", "intersection")  # (C, n) fields, the rest (C, E)
_PER_FUTURE = tuple(f.name for f in fields(ScoreResult) if f.name not in (*_MASKS, "comfort_checks", "window"))


def _assemble(ego: _Ego, cols: dict, real: np.ndarray, window: int, cfg: ScorerConfig, one_scale: bool) -> ScoreResult:
    """Aggregate the (R, E) columns of R candidate rows; real (R, E): the columns that are futures of the row's
    group. one_scale: the progress normaliser P is the best multiplied progress of the whole set (every real
    column, ``score_groups``); else P per future over the rows (PDM, spec §2.4)."""
    r, e = cols["no_collision"].shape
    dac = np.broadcast_to(ego.drivable[:, None], (r, e))
    ddc = np.broadcast_to(ego.direction[:, None], (r, e))
    raw = np.broadcast_to(ego.progress_raw[:, None], (r, e))
    comfort = np.broadcast_to(is_comfortable(ego.checks).astype(float)[:, None], (r, e))
    multi = cols["no_collision"] * (ego.drivable * ego.direction)[:, None]
    p = ego.progress_raw[:, None] * multi  # multiplied progress (spec §2.4)
    best = np.full((1, e), p[real].max()) if one_scale else p.max(0, keepdims=True)  # (1, E)
    progress = np.where(best > cfg.progress_threshold, p / np.maximum(best, 1e-12), np.where(multi == 0, 0.0, 1.0))
    wsum = cfg.weight_progress + cfg.weight_ttc + cfg.weight_comfort
    total = multi * (cfg.weight_progress * progress + cfg.weight_ttc * cols["ttc"] + cfg.weight_comfort * comfort)
    total = total / wsum
    return ScoreResult(
        drivable=dac, direction=ddc, progress_raw=raw, progress=progress, comfort=comfort, multiplier=multi,
        total=total, **cols, **ego.masks, comfort_checks=dict(ego.checks), window=window,
    )  # fmt: skip


def _part(res: ScoreResult, rows: slice, cols) -> ScoreResult:
    """Candidates ``rows`` of a set's result and its futures ``cols`` (a slice; an int squeezes to (C,))."""
    kw = {name: np.ascontiguousarray(getattr(res, name)[rows, cols]) for name in _PER_FUTURE}
    kw.update({name: getattr(res, name)[rows] for name in _MASKS})
    checks = {k: x[rows] for k, x in res.comfort_checks.items()}
    return ScoreResult(**kw, comfort_checks=checks, window=res.window)


def score_candidates(
    states: np.ndarray,
    forecast: Forecast,
    ctx: ScoringContext,
    window: int | None = None,
    collided_ids: Sequence[str] = (),
    cfg: ScorerConfig = ScorerConfig(),
    geometry: EgoGeometry | None = None,
) -> ScoreResult:
    """Score candidates (C, F, STATE_DIM) jointly against one forecast over frames [0, window].

    window: last scored frame (default F - 1); the forecast needs >= window + 1 frames at DT.
    collided_ids: agents already in contact with the real ego (ignored by NC and TTC, spec §1.3).
    geometry: ``ego_geometry(states, ctx)`` where the caller scores these states more than once.
    Returns a ScoreResult of (C,) arrays. Raises ValueError on malformed or non-finite input.
    """
    _use_geometry(geometry, states, ctx)
    states, window = _check_states(states, window)
    _check_forecast(forecast, window + 1)
    res = _score_set(states, [[forecast]], ctx, window, collided_ids, cfg, one_scale=False, geometry=geometry)
    return _part(res, slice(None), 0)


def score_against_futures(
    states: np.ndarray,
    forecasts: Sequence[Forecast],
    ctx: ScoringContext,
    window: int | None = None,
    collided_ids: Sequence[str] = (),
    cfg: ScorerConfig = ScorerConfig(),
    geometry: EgoGeometry | None = None,
) -> ScoreResult:
    """Score every candidate (C, F, STATE_DIM) against each of E forecasts: a ScoreResult of (C, E) arrays.

    The forecast-independent parts (area masks, DAC, DDC, raw progress, comfort) are computed once;
    progress is normalised per future over the candidate set (spec §2.4), so column e equals
    ``score_candidates(states, forecasts[e], ...)``. geometry: as ``score_candidates``'.
    """
    if len(forecasts) == 0:
        raise ValueError("score_against_futures: need at least one forecast")
    _use_geometry(geometry, states, ctx)
    states, window = _check_states(states, window)  # the one-candidate-set messages
    for f in forecasts:
        _check_forecast(f, window + 1)
    res = _score_set(states, [forecasts], ctx, window, collided_ids, cfg, one_scale=False, geometry=geometry)
    return _part(res, slice(None), slice(None))


def score_groups(
    states: np.ndarray,
    forecasts: Sequence[Sequence[Forecast]],
    ctx: ScoringContext,
    window: int | None = None,
    collided_ids: Sequence[str] = (),
    cfg: ScorerConfig = ScorerConfig(),
) -> list[ScoreResult]:
    """Score G groups of candidates (G, C, F, STATE_DIM), group g against its own futures ``forecasts[g]``,
    as ONE candidate set (spec §2.4): result g is (C, E_g), and totals compare across groups.

    Progress with per-group futures: future e of group g and future e of group h are different worlds, so
    PDM's per-future normaliser has no counterpart across groups. One scale serves the whole set instead:
    P = the largest multiplied progress (raw x NC x DAC x DDC) of any candidate against any future of its
    own group, and EP = p / P everywhere (EP = 1, or 0 where the multiplier is 0, when P <= 0.1 m). With
    one group and one future this is PDM's P; a group whose plans go twice as far (equally safe) gets twice
    the EP. All G x C candidates and all their futures are scored in one vectorised pass.
    """
    states = np.asarray(states, float)
    if states.ndim != 4 or len(forecasts) != states.shape[0]:
        raise ValueError(
            f"score_groups: states (G, C, F, D) and G forecast lists, got {states.shape}, {len(forecasts)}"
        )
    g, c = states.shape[:2]
    flat, window = _check_states(states.reshape(g * c, *states.shape[2:]), window)
    for group in forecasts:
        if len(group) == 0:
            raise ValueError("score_groups: every group needs at least one forecast")
        for f in group:
            _check_forecast(f, window + 1)
    res = _score_set(flat, forecasts, ctx, window, collided_ids, cfg, one_scale=True)
    return [_part(res, slice(k * c, (k + 1) * c), slice(len(group))) for k, group in enumerate(forecasts)]


def _score_set(states, forecasts, ctx, window, collided_ids, cfg, one_scale: bool, geometry=None) -> ScoreResult:
    """Checked rows (G x C, n, STATE_DIM), group g = rows [g C, (g + 1) C), against futures ``forecasts[g]``:
    a ScoreResult of (G x C, E) arrays, E the most futures of a group (a group's missing futures are
    padding that P never reads and ``_part`` cuts off)."""
    ego = _ego(states, ctx, cfg, geometry)
    out = _collisions(ego, forecasts, set(collided_ids), cfg)  # (G, E, C)
    g, e, c = out["ttc"].shape
    cols = {k: v.transpose(0, 2, 1).reshape(g * c, e) for k, v in out.items()}  # (G x C, E)
    real = np.repeat(np.arange(e)[None] < np.array([len(x) for x in forecasts])[:, None], c, axis=0)  # (G x C, E)
    return _assemble(ego, cols, real, window, cfg, one_scale)


def window_frames(horizon_s: float) -> int:
    """Window index for a horizon in seconds (e.g. t_b = 4 s -> 40)."""
    return int(round(horizon_s / DT))
