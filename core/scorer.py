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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np
import shapely

from .collision import (
    COLLISION_TYPES,
    FRONT_ANGLE,
    REAR_ANGLE,
    bearing,
    classify,
    close_pairs,
    is_at_fault,
    obb_intersect,
)
from .comfort import PDM_COMFORT, ComfortConfig, comfort_checks, is_comfortable
from .datatypes import DT, STATE_DIM, EgoSpec, LightState, MapData, Observation, StateIndex
from .forecast import Forecast
from .geometry import arc_length, box_corners, project_to_polyline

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
    pts = np.concatenate([corners, centre[..., None, :], rear[..., None, :]], -2).reshape(-1, 2)  # (M, 2)
    inside = np.zeros((len(ctx.polygons), len(pts)), bool)  # (L, M)
    b = ctx.bounds
    near = (
        (pts[None, :, 0] >= b[:, None, 0])
        & (pts[None, :, 0] <= b[:, None, 2])
        & (pts[None, :, 1] >= b[:, None, 1])
        & (pts[None, :, 1] <= b[:, None, 3])
    )  # (L, M) bounding-box prefilter
    # only the points a mask reads: corners everywhere, centres on route lanes, rear axles in connectors
    kind = np.arange(len(pts)) % 6  # 0-3 corners, 4 centre, 5 rear axle
    near &= (kind < 4) | ((kind == 4) & ctx.on_route[:, None]) | ((kind == 5) & ctx.connector[:, None])
    for k, poly in enumerate(ctx.polygons):
        idx = np.flatnonzero(near[k])
        if len(idx):
            inside[k, idx] = shapely.contains_xy(poly, pts[idx, 0], pts[idx, 1])
    inside = inside.reshape(len(ctx.polygons), *corners.shape[:2], 6)  # (L, C, n, 6)
    corner_in = inside[..., :4]
    n_polys = corner_in.any(-1).sum(0)  # (C, n) polygons holding >= 1 corner
    one_holds_all = corner_in.all(-1).any(0)
    return {
        "multiple_lanes": (n_polys >= 2) & ~one_holds_all,
        "non_drivable": ~corner_in.any(0).all(-1),
        "oncoming": ~inside[ctx.on_route, ..., 4].any(0),
        "intersection": inside[ctx.connector, ..., 5].any(0),
    }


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


def _ego(states: np.ndarray, ctx: ScoringContext, cfg: ScorerConfig) -> _Ego:
    spec = ctx.ego_spec
    c, n, _ = states.shape
    rear = states[..., :2]
    heading = states[..., StateIndex.HEADING]
    centre = rear + spec.rear_axle_to_center * np.stack([np.cos(heading), np.sin(heading)], -1)
    corners = box_corners(centre, heading, spec.length, spec.width)  # (C, n, 4, 2)
    masks = area_masks(corners, centre, rear, ctx)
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
# forecast-dependent part: NC and TTC


def _check_forecast(forecast: Forecast, n: int) -> None:
    if not isinstance(forecast, Forecast):
        raise ValueError(f"scorer: forecast must be a Forecast, got {type(forecast).__name__}")
    if abs(forecast.dt - DT) > 1e-9:
        raise ValueError(f"scorer: forecast time step {forecast.dt} s differs from the candidates' {DT} s")
    if forecast.num_frames < n:
        raise ValueError(f"scorer: forecast has {forecast.num_frames} frames, the window needs {n}")


def _first_counted(c, a, key, counts, ignore_if, num_c, num_a):
    """Per-candidate ignore lists (spec §2.2): a hit counts only before the first non-counting hit of its agent."""
    first_ignored = np.full((num_c, num_a), np.iinfo(np.int64).max)
    np.minimum.at(first_ignored, (c[ignore_if], a[ignore_if]), key[ignore_if])
    return counts & (key < first_ignored[c, a])


def _first_per_candidate(c: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Hit indices (one per candidate) of the first entry of each candidate in a candidate-sorted order."""
    if len(order) == 0:
        return order
    _, first = np.unique(c[order], return_index=True)
    return order[first]


def _collisions(ego: _Ego, fc: Forecast, collided: set, cfg: ScorerConfig) -> dict:
    """NC and TTC (C,) plus first-event details against one forecast."""
    num_c, n = ego.corners.shape[:2]
    out = {
        "no_collision": np.ones(num_c),
        "collision_step": np.full(num_c, -1),
        "collision_agent": np.full(num_c, "", dtype=object),
        "collision_type": np.full(num_c, "", dtype=object),
        "contact_step": np.full(num_c, -1),
        "contact_agent": np.full(num_c, "", dtype=object),
        "contact_type": np.full(num_c, "", dtype=object),
        "ttc": np.ones(num_c),
        "ttc_step": np.full(num_c, -1),
        "ttc_agent": np.full(num_c, "", dtype=object),
    }
    keep = np.array([i not in collided for i in fc.ids], bool)
    if not keep.any():
        return out
    ids = np.array(fc.ids, dtype=object)[keep]
    is_agent = fc.is_agent[keep]
    # TTC looks up to max(offsets) frames past the window's last ego frame when the forecast has them
    # (PDM scores 4 s proposals against 8 s of forecast, spec §2.3); NC uses frames [0, n) only.
    nf = min(fc.num_frames, n + max(cfg.ttc_offsets)) if cfg.ttc_past_window else n
    poses = fc.poses[keep, :nf]  # (A, nf, 3)
    valid = fc.valid_mask[keep, :nf]
    speeds = fc.speeds[keep, :nf]
    sizes = fc.sizes[keep]
    num_a = len(ids)
    a_x, a_y, a_h = poses[..., 0], poses[..., 1], poses[..., 2]  # (A, n)
    a_half = 0.5 * sizes  # (A, 2)
    a_radius = np.hypot(a_half[:, 0], a_half[:, 1])[:, None]  # (A, 1)
    e_half = ego.half
    e_x, e_y = ego.centre[..., 0], ego.centre[..., 1]  # (C, n)
    off_lane = ego.masks["multiple_lanes"] | ego.masks["non_drivable"]  # (C, n)
    types = np.array([x.value for x in COLLISION_TYPES], dtype=object)

    def hits_at(shift_x, shift_y, d):
        """Colliding (c, a, t) of the ego at t shifted by (shift_x, shift_y) (C, steps) vs the forecast at t + d."""
        steps = shift_x.shape[1]
        ex, ey = e_x[:, :steps] + shift_x, e_y[:, :steps] + shift_y  # (C, n - d)
        # coarse stage: agents near the circle around all candidates at each step
        mx, my = 0.5 * (ex.max(0) + ex.min(0)), 0.5 * (ey.max(0) + ey.min(0))  # (n - d,)
        spread = np.sqrt(((ex - mx) ** 2 + (ey - my) ** 2).max(0)) + ego.radius
        near = close_pairs(mx, my, spread, a_x[:, d : d + steps], a_y[:, d : d + steps], a_radius)
        near &= valid[:, d : d + steps]  # (A, steps)
        a, t = np.nonzero(near)
        close = close_pairs(ex[:, t], ey[:, t], ego.radius, a_x[a, t + d], a_y[a, t + d], a_radius[a, 0])  # (C, K)
        c, k = np.nonzero(close)
        a, t = a[k], t[k]
        centre = ego.centre[c, t] + np.stack([shift_x[c, t], shift_y[c, t]], -1)
        hit = obb_intersect(
            centre, ego.heading[c, t], e_half[0], e_half[1],
            poses[a, t + d, :2], a_h[a, t + d], a_half[a, 0], a_half[a, 1],
        )  # fmt: skip
        return c[hit], a[hit], t[hit]

    # --- NC (spec §2.2): ego at t against the forecast at t
    zero = np.zeros((num_c, n))
    c, a, t = hits_at(zero, zero, 0)
    if len(c):
        code = classify(
            np.abs(ego.speed[c, t]), ego.rear[c, t], ego.heading[c, t], ego.centre[c, t], e_half,
            is_agent[a], speeds[a, t], poses[a, t, :2], a_h[a, t], a_half[a],
        )  # fmt: skip
        fault = is_at_fault(code, off_lane[c, t])
        counted = _first_counted(c, a, t, fault, ~fault, num_c, num_a)
        penalty = np.where(is_agent[a], 0.0, cfg.static_penalty)
        order = np.lexsort((penalty, t, c))  # by candidate, then step, then worst penalty
        k = _first_per_candidate(c, order)
        out["contact_step"][c[k]], out["contact_agent"][c[k]], out["contact_type"][c[k]] = (
            t[k],
            ids[a[k]],
            types[code[k]],
        )
        np.minimum.at(out["no_collision"], c[counted], penalty[counted])
        k = _first_per_candidate(c, order[counted[order]])
        out["collision_step"][c[k]], out["collision_agent"][c[k]] = t[k], ids[a[k]]
        out["collision_type"][c[k]] = types[code[k]]

    # --- TTC (spec §2.3): ego at t extrapolated by d frames at constant velocity against the forecast at t + d
    risky = off_lane | ego.masks["intersection"]
    moving = np.abs(ego.speed) >= cfg.ttc_min_speed
    cos_h, sin_h = np.cos(ego.heading), np.sin(ego.heading)
    hits = []
    for j, d in enumerate(cfg.ttc_offsets):
        steps = min(n, nf - d)
        if steps <= 0:
            continue
        dist = (ego.speed * d * DT)[:, :steps]
        sx, sy = dist * cos_h[:, :steps], dist * sin_h[:, :steps]
        c, a, t = hits_at(sx, sy, d)
        ok = moving[c, t]  # no TTC check for a standing ego
        c, a, t = c[ok], a[ok], t[ok]
        rear = ego.rear[c, t] + np.stack([sx[c, t], sy[c, t]], -1)
        ang = bearing(rear, ego.heading[c, t], poses[a, t + d, :2])
        qualifies = (ang < FRONT_ANGLE) | (risky[c, t] & (ang <= REAR_ANGLE))
        hits.append((c, a, t, t * len(cfg.ttc_offsets) + j, qualifies))
    if hits:
        c, a, t, key, q = (np.concatenate(x) for x in zip(*hits))
        counted = _first_counted(c, a, key, q, ~q, num_c, num_a)
        order = np.lexsort((key, c))
        k = _first_per_candidate(c, order[counted[order]])
        out["ttc"][c[k]], out["ttc_step"][c[k]], out["ttc_agent"][c[k]] = 0.0, t[k], ids[a[k]]
    return out


# --------------------------------------------------------------------------------------------------
# aggregation (spec §2.4)


def _multiplied_progress(ego: _Ego, cols: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(C, E) multiplier NC x DAC x DDC and multiplied progress raw x multiplier (spec §2.4)."""
    nc = np.stack([col["no_collision"] for col in cols], 1)
    multi = nc * (ego.drivable * ego.direction)[:, None]
    return multi, ego.progress_raw[:, None] * multi


def _assemble(
    ego: _Ego, cols: list[dict], window: int, cfg: ScorerConfig, squeeze: bool, best: float | None = None
) -> ScoreResult:
    """Aggregate one candidate set's columns. best: the progress normaliser P of the whole set (one scale
    for every column, ``score_groups``); None: P per future over these candidates (PDM, spec §2.4)."""
    e = len(cols)
    stack = {k: np.stack([col[k] for col in cols], 1) for k in cols[0]}  # (C, E)
    c = ego.corners.shape[0]
    dac = np.broadcast_to(ego.drivable[:, None], (c, e))
    ddc = np.broadcast_to(ego.direction[:, None], (c, e))
    raw = np.broadcast_to(ego.progress_raw[:, None], (c, e))
    comfort = np.broadcast_to(is_comfortable(ego.checks).astype(float)[:, None], (c, e))
    multi, p = _multiplied_progress(ego, cols)
    best = p.max(0, keepdims=True) if best is None else np.full((1, e), best)  # (1, E)
    progress = np.where(best > cfg.progress_threshold, p / np.maximum(best, 1e-12), np.where(multi == 0, 0.0, 1.0))
    wsum = cfg.weight_progress + cfg.weight_ttc + cfg.weight_comfort
    total = multi * (cfg.weight_progress * progress + cfg.weight_ttc * stack["ttc"] + cfg.weight_comfort * comfort)
    total = total / wsum

    def sq(x):
        return np.ascontiguousarray(x[:, 0]) if squeeze else np.ascontiguousarray(x)

    return ScoreResult(
        drivable=sq(dac),
        direction=sq(ddc),
        progress_raw=sq(raw),
        progress=sq(progress),
        comfort=sq(comfort),
        multiplier=sq(multi),
        total=sq(total),
        **{k: sq(v) for k, v in stack.items()},
        **ego.masks,
        comfort_checks=dict(ego.checks),
        window=window,
    )


def score_candidates(
    states: np.ndarray,
    forecast: Forecast,
    ctx: ScoringContext,
    window: int | None = None,
    collided_ids: Sequence[str] = (),
    cfg: ScorerConfig = ScorerConfig(),
) -> ScoreResult:
    """Score candidates (C, F, STATE_DIM) jointly against one forecast over frames [0, window].

    window: last scored frame (default F - 1); the forecast needs >= window + 1 frames at DT.
    collided_ids: agents already in contact with the real ego (ignored by NC and TTC, spec §1.3).
    Returns a ScoreResult of (C,) arrays. Raises ValueError on malformed or non-finite input.
    """
    states, window = _check_states(states, window)
    _check_forecast(forecast, window + 1)
    ego = _ego(states, ctx, cfg)
    return _assemble(ego, [_collisions(ego, forecast, set(collided_ids), cfg)], window, cfg, squeeze=True)


def score_against_futures(
    states: np.ndarray,
    forecasts: Sequence[Forecast],
    ctx: ScoringContext,
    window: int | None = None,
    collided_ids: Sequence[str] = (),
    cfg: ScorerConfig = ScorerConfig(),
) -> ScoreResult:
    """Score every candidate (C, F, STATE_DIM) against each of E forecasts: a ScoreResult of (C, E) arrays.

    The forecast-independent parts (area masks, DAC, DDC, raw progress, comfort) are computed once;
    progress is normalised per future over the candidate set (spec §2.4), so column e equals
    ``score_candidates(states, forecasts[e], ...)``.
    """
    if len(forecasts) == 0:
        raise ValueError("score_against_futures: need at least one forecast")
    states, window = _check_states(states, window)  # the one-candidate-set messages
    return _score_groups(states[None], [forecasts], ctx, window, collided_ids, cfg, one_scale=False)[0]


def _ego_rows(ego: _Ego, rows: slice) -> _Ego:
    """The candidates ``rows`` of a batched _Ego (every per-candidate array sliced on its first axis)."""
    kw = {}
    for f in fields(ego):
        v = getattr(ego, f.name)
        if isinstance(v, np.ndarray):
            kw[f.name] = v[rows]
        elif isinstance(v, dict):
            kw[f.name] = {k: x[rows] for k, x in v.items()}
        else:
            kw[f.name] = v
    return _Ego(**kw)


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
    the EP. The forecast-independent ego part is computed once for all G x C candidates.
    """
    return _score_groups(states, forecasts, ctx, window, collided_ids, cfg, one_scale=True)


def _score_groups(states, forecasts, ctx, window, collided_ids, cfg, one_scale: bool) -> list[ScoreResult]:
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
    ego = _ego(flat, ctx, cfg)
    collided = set(collided_ids)
    subs = [_ego_rows(ego, slice(k * c, (k + 1) * c)) for k in range(g)]
    cols = [[_collisions(sub, f, collided, cfg) for f in group] for sub, group in zip(subs, forecasts)]
    best = max(float(_multiplied_progress(s, col)[1].max()) for s, col in zip(subs, cols)) if one_scale else None
    return [_assemble(s, col, window, cfg, squeeze=False, best=best) for s, col in zip(subs, cols)]


def window_frames(horizon_s: float) -> int:
    """Window index for a horizon in seconds (e.g. t_b = 4 s -> 40)."""
    return int(round(horizon_s / DT))
