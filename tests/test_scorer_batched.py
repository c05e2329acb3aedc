"""The one-pass Stage 2 (``score_groups``: every group x candidate x future at once) against a per-pair reference.

``_reference_pair`` is the scorer's NC / TTC before vectorisation (one candidate group against one
future, one ego shift at a time), kept here only as the oracle. On random scenes with collisions,
TTC failures, static objects, invalid frames, collided ids, short forecasts and ragged future counts,
every sub-score must be bitwise equal.
"""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest
import shapely

from core.collision import (
    COLLISION_TYPES,
    FRONT_ANGLE,
    REAR_ANGLE,
    _obb_separated,
    bearing,
    classify,
    close_pairs,
    is_at_fault,
    obb_intersect,
)
from core.datatypes import DT, AgentType, MapData, StateIndex
from core.forecast import Forecast
from core.geometry import box_corners
from core.route import route_path
from core.scenario import load_scene
from core.scorer import (
    ScorerConfig,
    ScoringContext,
    _ego,
    _masks_one_pass,
    area_masks,
    score_against_futures,
    score_candidates,
    score_groups,
)
from tests.roads import centerline, ego_state, observation, straight_lane, straight_states, two_lane_road

TYPES = (AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST, AgentType.STATIC)


def _rows(ego, rows: slice):
    kw = {}
    for f in fields(ego):
        v = getattr(ego, f.name)
        kw[f.name] = (
            v[rows] if isinstance(v, np.ndarray) else {k: x[rows] for k, x in v.items()} if isinstance(v, dict) else v
        )
    return replace(ego, **kw)


def _first(c, order):
    if len(order) == 0:
        return order
    return order[np.unique(c[order], return_index=True)[1]]


def _counted(c, a, key, counts, ignore_if, num_c, num_a):
    first_ignored = np.full((num_c, num_a), np.iinfo(np.int64).max)
    np.minimum.at(first_ignored, (c[ignore_if], a[ignore_if]), key[ignore_if])
    return counts & (key < first_ignored[c, a])


def _reference_pair(ego, fc: Forecast, collided: set, cfg: ScorerConfig) -> dict:
    """NC and TTC (C,) of one candidate group against one forecast, one ego shift per call (the old scorer)."""
    num_c, n = ego.corners.shape[:2]
    out = {"no_collision": np.ones(num_c), "collision_step": np.full(num_c, -1),
           "collision_agent": np.full(num_c, "", dtype=object), "collision_type": np.full(num_c, "", dtype=object),
           "contact_step": np.full(num_c, -1), "contact_agent": np.full(num_c, "", dtype=object),
           "contact_type": np.full(num_c, "", dtype=object), "ttc": np.ones(num_c), "ttc_step": np.full(num_c, -1),
           "ttc_agent": np.full(num_c, "", dtype=object)}  # fmt: skip
    keep = np.array([i not in collided for i in fc.ids], bool)
    if not keep.any():
        return out
    ids, is_agent = np.array(fc.ids, dtype=object)[keep], fc.is_agent[keep]
    nf = min(fc.num_frames, n + max(cfg.ttc_offsets)) if cfg.ttc_past_window else n
    poses, valid, speeds = fc.poses[keep, :nf], fc.valid_mask[keep, :nf], fc.speeds[keep, :nf]
    num_a = len(ids)
    a_half = 0.5 * fc.sizes[keep]
    a_radius = np.hypot(a_half[:, 0], a_half[:, 1])[:, None]
    e_x, e_y = ego.centre[..., 0], ego.centre[..., 1]
    off_lane = ego.masks["multiple_lanes"] | ego.masks["non_drivable"]
    types = np.array([x.value for x in COLLISION_TYPES], dtype=object)

    def hits_at(sx, sy, d):
        steps = sx.shape[1]
        ex, ey = e_x[:, :steps] + sx, e_y[:, :steps] + sy
        mx, my = 0.5 * (ex.max(0) + ex.min(0)), 0.5 * (ey.max(0) + ey.min(0))
        spread = np.sqrt(((ex - mx) ** 2 + (ey - my) ** 2).max(0)) + ego.radius
        near = close_pairs(mx, my, spread, poses[:, d : d + steps, 0], poses[:, d : d + steps, 1], a_radius)
        a, t = np.nonzero(near & valid[:, d : d + steps])
        close = close_pairs(ex[:, t], ey[:, t], ego.radius, poses[a, t + d, 0], poses[a, t + d, 1], a_radius[a, 0])
        c, k = np.nonzero(close)
        a, t = a[k], t[k]
        centre = ego.centre[c, t] + np.stack([sx[c, t], sy[c, t]], -1)
        hit = obb_intersect(centre, ego.heading[c, t], *ego.half, poses[a, t + d, :2], poses[a, t + d, 2],
                            a_half[a, 0], a_half[a, 1])  # fmt: skip
        return c[hit], a[hit], t[hit]

    zero = np.zeros((num_c, n))
    c, a, t = hits_at(zero, zero, 0)
    if len(c):
        code = classify(np.abs(ego.speed[c, t]), ego.rear[c, t], ego.heading[c, t], ego.centre[c, t], ego.half,
                        is_agent[a], speeds[a, t], poses[a, t, :2], poses[a, t, 2], a_half[a])  # fmt: skip
        fault = is_at_fault(code, off_lane[c, t])
        counted = _counted(c, a, t, fault, ~fault, num_c, num_a)
        penalty = np.where(is_agent[a], 0.0, cfg.static_penalty)
        order = np.lexsort((penalty, t, c))
        k = _first(c, order)
        out["contact_step"][c[k]], out["contact_agent"][c[k]], out["contact_type"][c[k]] = (
            t[k],
            ids[a[k]],
            types[code[k]],
        )
        np.minimum.at(out["no_collision"], c[counted], penalty[counted])
        k = _first(c, order[counted[order]])
        out["collision_step"][c[k]], out["collision_agent"][c[k]] = t[k], ids[a[k]]
        out["collision_type"][c[k]] = types[code[k]]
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
        ok = moving[c, t]
        c, a, t = c[ok], a[ok], t[ok]
        rear = ego.rear[c, t] + np.stack([sx[c, t], sy[c, t]], -1)
        ang = bearing(rear, ego.heading[c, t], poses[a, t + d, :2])
        hits.append((c, a, t, t * len(cfg.ttc_offsets) + j, (ang < FRONT_ANGLE) | (risky[c, t] & (ang <= REAR_ANGLE))))
    c, a, t, key, q = (np.concatenate(x) for x in zip(*hits))
    counted = _counted(c, a, key, q, ~q, num_c, num_a)
    k = _first(c, np.lexsort((key, c))[counted[np.lexsort((key, c))]])
    out["ttc"][c[k]], out["ttc_step"][c[k]], out["ttc_agent"][c[k]] = 0.0, t[k], ids[a[k]]
    return out


def _reference_totals(ego, cols: dict, best: float | np.ndarray, cfg: ScorerConfig) -> np.ndarray:
    """Spec §2.4 totals (C, E) from columns (C, E) and the normaliser P."""
    multi = cols["no_collision"] * (ego.drivable * ego.direction)[:, None]
    p = ego.progress_raw[:, None] * multi
    progress = np.where(best > cfg.progress_threshold, p / np.maximum(best, 1e-12), np.where(multi == 0, 0.0, 1.0))
    comfort = np.logical_and.reduce(list(ego.checks.values())).astype(float)[:, None]
    return multi * (cfg.weight_progress * progress + cfg.weight_ttc * cols["ttc"] + cfg.weight_comfort * comfort) / 12.0


def _random_scene(rng, g: int, c: int, frames: int):
    """Candidates (G, C, F, D) on the two-lane road and per-group futures crowding their paths."""
    obs = observation(two_lane_road(), ego_state(v=8.0), [("o0", AgentType.VEHICLE, 20.0, 0.0, 0.0, 5.0)])
    ctx = ScoringContext.from_observation(obs, centerline())
    states = np.zeros((g, c, frames, 11))
    for k in range(g):
        for i in range(c):
            v = np.clip(rng.uniform(-0.5, 14.0) + np.cumsum(rng.normal(0, 0.4, frames)), -1.0, None)
            v[rng.uniform() < 0.2] = 0.0  # a standing ego: no TTC, STOPPED_EGO contacts
            states[k, i] = straight_states(0.0, v, y=rng.uniform(-1.0, 4.5), heading=rng.normal(0.0, 0.05))
            states[k, i, :, StateIndex.AY] = rng.normal(0.0, 0.5, frames)
    futures, all_ids = [], [f"a{i}" for i in range(10)]
    for _ in range(g):
        group = []
        for _ in range(rng.integers(1, 4)):  # ragged future counts
            num = rng.integers(0, 11)
            ids = tuple(rng.choice(all_ids, num, replace=False))
            f = int(rng.choice([frames, frames + 3, frames + 20]))
            x0 = rng.uniform(-10.0, 60.0, num)
            y0 = rng.choice([0.0, 3.5, 1.7], num) + rng.normal(0, 0.3, num)
            heading = rng.choice([0.0, np.pi, 0.5 * np.pi], num) + rng.normal(0, 0.1, num)
            v = rng.uniform(0.0, 12.0, num) * (rng.uniform(size=num) < 0.8)
            t = np.arange(f) * DT
            poses = np.stack([x0[:, None] + v[:, None] * np.cos(heading)[:, None] * t,
                              y0[:, None] + v[:, None] * np.sin(heading)[:, None] * t,
                              np.broadcast_to(heading[:, None], (num, f))], -1)  # fmt: skip
            poses[..., :2] += np.cumsum(rng.normal(0, 0.05, (num, f, 2)), 1)
            valid = rng.uniform(size=(num, f)) > 0.1
            types = tuple(TYPES[i] for i in rng.integers(0, 4, num))
            sizes = np.stack([rng.uniform(0.5, 5.0, num), rng.uniform(0.5, 2.2, num)], -1)
            speeds = np.broadcast_to(v[:, None], (num, f)).copy()
            group.append(Forecast(ids, types, sizes, poses, speeds, valid if rng.uniform() < 0.5 else None))
        futures.append(group)
    return states, futures, ctx, list(rng.choice(all_ids, rng.integers(0, 3), replace=False))


def _assert_same(a: np.ndarray, b: np.ndarray, what: str) -> None:
    assert a.shape == b.shape and a.dtype == b.dtype, (what, a.shape, b.shape, a.dtype, b.dtype)
    if a.dtype.kind == "f":
        assert a.tobytes() == b.tobytes(), what  # bitwise
    else:
        np.testing.assert_array_equal(a, b, err_msg=what)


@pytest.mark.parametrize("past_window", [True, False])
def test_one_pass_stage2_equals_the_per_group_per_future_reference(past_window):
    cfg = ScorerConfig(ttc_past_window=past_window)
    rng = np.random.default_rng(38)
    seen = {"nc0": 0, "nc_half": 0, "ttc0": 0, "contact": 0}
    for trial in range(16):
        g, c, frames = int(rng.integers(1, 4)), int(rng.integers(1, 4)), 41
        window = int(rng.choice([20, 40]))
        states, futures, ctx, collided = _random_scene(rng, g, c, frames)
        out = score_groups(states, futures, ctx, window=window, collided_ids=collided, cfg=cfg)
        ego = _ego(states.reshape(g * c, frames, -1)[:, : window + 1], ctx, cfg)
        subs = [_rows(ego, slice(k * c, (k + 1) * c)) for k in range(g)]
        ref = [[_reference_pair(s, f, set(collided), cfg) for f in group] for s, group in zip(subs, futures)]
        ref = [{name: np.stack([col[name] for col in cols], 1) for name in cols[0]} for cols in ref]  # (C, E_g)
        best = max(float((s.progress_raw[:, None] * r["no_collision"] * (s.drivable * s.direction)[:, None]).max())
                   for s, r in zip(subs, ref))  # fmt: skip
        for k in range(g):
            for name, want in ref[k].items():
                _assert_same(getattr(out[k], name), want, f"trial {trial} group {k} {name}")
            _assert_same(out[k].total, _reference_totals(subs[k], ref[k], best, cfg), f"trial {trial} total")
            seen["nc0"] += int((ref[k]["no_collision"] == 0).sum())
            seen["nc_half"] += int((ref[k]["no_collision"] == 0.5).sum())
            seen["ttc0"] += int((ref[k]["ttc"] == 0).sum())
            seen["contact"] += int((ref[k]["contact_step"] >= 0).sum())
        # one group: score_against_futures (P per future) and score_candidates (its first column)
        joint = score_against_futures(states[0], futures[0], ctx, window=window, collided_ids=collided, cfg=cfg)
        p = subs[0].progress_raw[:, None] * ref[0]["no_collision"] * (subs[0].drivable * subs[0].direction)[:, None]
        _assert_same(joint.total, _reference_totals(subs[0], ref[0], p.max(0, keepdims=True), cfg), "per-future P")
        single = score_candidates(states[0], futures[0][0], ctx, window=window, collided_ids=collided, cfg=cfg)
        _assert_same(single.total, joint.total[:, 0], "score_candidates")
        _assert_same(single.ttc_step, ref[0]["ttc_step"][:, 0], "score_candidates ttc_step")
    assert min(seen.values()) > 0, seen  # the random scenes exercise every outcome


def test_compiled_separating_axis_test_equals_numpy_including_touching_boxes():
    """collision._obb_separated (numba) and obb_intersect (numpy) agree on every pair, touching ones included."""
    rng = np.random.default_rng(7)
    m = 4000
    ca, cb = rng.uniform(-4, 4, (m, 2)), rng.uniform(-4, 4, (m, 2))
    ha, hb = rng.uniform(-np.pi, np.pi, m), rng.uniform(-np.pi, np.pi, m)
    la, wa, lb, wb = 2.4, 1.0, rng.uniform(0.0, 3.0, m), rng.uniform(0.3, 1.5, m)
    # axis-aligned pairs that touch exactly along x: |dx| == la + lb, where ">" versus ">=" decides
    t = slice(0, 500)
    ha[t], hb[t], ca[t] = 0.0, 0.0, 0.0
    cb[t, 0], cb[t, 1] = la + lb[t], rng.uniform(-1, 1, 500)
    want = obb_intersect(ca, ha, la, wa, cb, hb, lb, wb)
    got = ~np.array([_obb_separated(cb[i, 0] - ca[i, 0], cb[i, 1] - ca[i, 1], np.cos(ha[i]), np.sin(ha[i]), la, wa,
                                    np.cos(hb[i]), np.sin(hb[i]), lb[i], wb[i]) for i in range(m)])  # fmt: skip
    np.testing.assert_array_equal(got, want)
    assert want[t].all() and 0 < want.sum() < m  # touching counts as a contact; both outcomes occur


def test_negative_ttc_offsets_are_refused():
    with pytest.raises(ValueError, match="ttc_offsets must be frame counts >= 0"):
        ScorerConfig(ttc_offsets=(0, -3))


def _reference_area_masks(corners, centre, rear, ctx):
    """The per-polygon numpy area masks (the scorer's before compilation)."""
    pts = np.concatenate([corners, centre[..., None, :], rear[..., None, :]], -2).reshape(-1, 2)
    inside = np.zeros((len(ctx.polygons), len(pts)), bool)
    for k, poly in enumerate(ctx.polygons):
        inside[k] = shapely.contains_xy(poly, pts[:, 0], pts[:, 1])
    inside = inside.reshape(len(ctx.polygons), *corners.shape[:2], 6)
    corner_in = inside[..., :4]
    return {
        "multiple_lanes": (corner_in.any(-1).sum(0) >= 2) & ~corner_in.all(-1).any(0),
        "non_drivable": ~corner_in.any(0).all(-1),
        "oncoming": ~inside[ctx.on_route, ..., 4].any(0),
        "intersection": inside[ctx.connector, ..., 5].any(0),
    }


def test_compiled_area_masks_equal_the_per_polygon_reference():
    lanes = {
        "r0": straight_lane("r0", 0.0, -50.0, 60.0, roadblock="rb"),
        "r1": straight_lane("r1", 3.5, -50.0, 60.0, roadblock="rb"),
        "x": straight_lane("x", 0.0, 60.0, 90.0, roadblock="rx", type="connector"),  # on the route
        "side": straight_lane("side", 7.0, 90.0, -50.0, roadblock="rs"),  # oncoming, off the route
        "cross": straight_lane("cross", 20.0, 40.0, 80.0, type="connector"),  # a connector off the route
    }
    obs = observation(MapData(lanes=lanes), ego_state(), [], route=("r0", "x"))
    ctx = ScoringContext.from_observation(obs, centerline())
    rng = np.random.default_rng(5)
    rear = np.stack([rng.uniform(-60, 100, (6, 30)), rng.uniform(-3, 24, (6, 30))], -1)
    assert_masks_match_reference(rear, rng.uniform(-np.pi, np.pi, (6, 30)), ctx)


def assert_masks_match_reference(rear: np.ndarray, heading: np.ndarray, ctx: ScoringContext) -> None:
    """area_masks of ego boxes at these rear axles and headings equal the per-polygon reference, and every mask
    has both outcomes."""
    centre = rear + 1.4 * np.stack([np.cos(heading), np.sin(heading)], -1)
    corners = box_corners(centre, heading, 4.8, 2.0)
    got, want = area_masks(corners, centre, rear, ctx), _reference_area_masks(corners, centre, rear, ctx)
    for name in want:
        _assert_same(got[name], want[name], name)
        assert 0 < want[name].sum() < want[name].size, name  # both outcomes occur


def test_one_pass_area_masks_and_their_pair_path_on_a_scenario_map():
    """The one-pass kernel against the per-polygon reference on merge.json's lanes, with ego boxes whose corners
    sit on the lanes' vertices, on their edges and within rounding of them: some pairs the compiled filter cannot
    decide, where area_masks takes the pair path (shapely decides those pairs)."""
    scene = load_scene("scenarios/merge.json")
    ctx = ScoringContext.build(scene.map, scene.route, scene.ego_spec, route_path(scene.map, scene.route))
    rng = np.random.default_rng(11)
    edge = np.concatenate([shapely.get_coordinates(p) for p in ctx.polygons])
    mid = (edge[:-1] + edge[1:]) / 2
    rear = np.stack([rng.uniform(edge.min(0), edge.max(0), (400, 2)), mid[rng.integers(0, len(mid), 400)]])
    heading = rng.uniform(-np.pi, np.pi, (2, 400))
    centre = rear + 1.4 * np.stack([np.cos(heading), np.sin(heading)], -1)
    corners = box_corners(centre, heading, 4.8, 2.0)
    at = rng.integers(0, len(mid), (2, 400))
    corners[1, :, 0] = mid[at[1]] + rng.normal(0.0, 1e-13, (400, 2))  # within rounding of an edge
    corners[1, :100, 1] = edge[at[0, :100]]  # on a vertex
    want = _reference_area_masks(corners, centre, rear, ctx)
    got = area_masks(corners, centre, rear, ctx)
    for name in want:
        _assert_same(got[name], want[name], name)
    idx = ctx.polygon_index
    pts = np.concatenate([corners, centre[..., None, :], rear[..., None, :]], -2).reshape(-1, 2)
    _, decided = _masks_one_pass(pts, ctx.bounds, ctx.on_route, ctx.connector, *ctx.bounds_grid.arrays, *idx.arrays)
    assert not decided  # the pair path ran
    plain = slice(0, 1)  # the random boxes alone: decided in one pass
    masks, decided = _masks_one_pass(
        pts[: 400 * 6], ctx.bounds, ctx.on_route, ctx.connector, *ctx.bounds_grid.arrays, *idx.arrays
    )
    assert decided
    for row, name in enumerate(("multiple_lanes", "non_drivable", "oncoming", "intersection")):
        _assert_same(masks[row], want[name][plain].reshape(-1), name)
