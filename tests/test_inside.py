"""The compiled polygon predicates (core.inside) against shapely: the same answer for every pair.

``contains``: hand-made polygons (a square, an L with horizontal and vertical edges, a polygon with a hole, a
multi-polygon, a thin lane-like strip, a sliver, a rotated box) and random star polygons, probed at random
points, at every vertex, on edge midpoints, just off the vertices and within rounding of the edges (where
the double filter cannot decide and shapely does), with the index binned by y, by x and per polygon.
``intersects_boxes``: random oriented boxes, boxes touching at a vertex, boxes inside, around and in a hole,
against the same polygons and against buffered corridors like the IDM proposals'.
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from core.geometry import box_corners
from core.inside import UNSURE, PolygonIndex, _contains, polygon_index
from core.scenario import load_scene


def _star(rng, n, centre=(0.0, 0.0), scale=10.0):
    angle = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = scale * rng.uniform(0.3, 1.0, n)
    return shapely.Polygon(np.stack([centre[0] + r * np.cos(angle), centre[1] + r * np.sin(angle)], -1))


def _hand_made():
    t = np.linspace(0, 30, 61)
    strip = np.concatenate([np.stack([t, 0.1 * t**1.5], -1), np.stack([t[::-1], 0.1 * t[::-1] ** 1.5 + 3.5], -1)])
    return [
        shapely.box(0.0, 0.0, 4.0, 4.0),
        shapely.Polygon([(0, 0), (6, 0), (6, 2), (2, 2), (2, 6), (0, 6)]),  # horizontal / vertical edges
        shapely.Polygon([(0, 0), (10, 0), (10, 10), (0, 10)], holes=[[(3, 3), (7, 3), (7, 7), (3, 7)]]),
        shapely.MultiPolygon([shapely.box(0, 0, 1, 1), shapely.box(2, 2, 3, 3)]),
        shapely.Polygon(strip),  # a lane-like strip
        shapely.Polygon([(0, 0), (100, 1e-3), (0, 2e-3)]),  # a sliver
        shapely.Polygon(shapely.affinity.rotate(shapely.box(-2.4, -1.0, 2.4, 1.0), 33.0)),
    ]


def _probes(rng, polygon):
    x0, y0, x1, y1 = polygon.bounds
    xy = shapely.get_coordinates(polygon)
    mid = (xy[:-1] + xy[1:]) / 2
    pad = 0.1 * max(x1 - x0, y1 - y0)
    return np.concatenate(
        [
            rng.uniform([x0 - pad, y0 - pad], [x1 + pad, y1 + pad], (3000, 2)),
            xy,
            mid,
            xy + 1e-9,
            xy - 1e-12,
            mid + rng.normal(0.0, 1e-13, mid.shape),  # within rounding of the edge: some undecided pairs
            np.stack([mid[:, 0], np.full(len(mid), xy[0, 1])], -1),  # on the first vertex's horizontal
        ]
    )


def _check(polygons, rng, transposed=False):
    index = PolygonIndex.build(polygons, transposed)
    undecided = 0
    for k, polygon in enumerate(polygons):
        pts = _probes(rng, polygon)
        kk = np.full(len(pts), k)
        want = shapely.contains_xy(polygon, pts[:, 0], pts[:, 1])
        np.testing.assert_array_equal(index.contains(kk, pts[:, 0], pts[:, 1]), want)
        state = _contains(kk, pts[:, 0].copy(), pts[:, 1].copy(), index.flip, index.verts, index.y0, index.h,
                          index.bin_offset, index.bin_start, index.edges)  # fmt: skip
        undecided += int((state == UNSURE).sum())
        assert 0 < want.sum() < len(want)
    return undecided


@pytest.mark.parametrize("transposed", [False, True, None])
def test_hand_made_polygons_answer_as_shapely(transposed):
    assert _check(_hand_made(), np.random.default_rng(0), transposed) > 0  # shapely's fallback was exercised


@pytest.mark.parametrize("seed", range(5))
def test_random_star_polygons_answer_as_shapely(seed):
    rng = np.random.default_rng(seed)
    polygons = [_star(rng, int(rng.integers(3, 200)), rng.uniform(-500, 500, 2)) for _ in range(6)]
    for transposed in (False, True, None):
        _check(polygons, rng, transposed)


def _boxes(rng, polygon, n=1500):
    """Random oriented boxes around the polygon, 10 % of them with a corner on one of its vertices."""
    x0, y0, x1, y1 = polygon.bounds
    pad = 0.1 * max(x1 - x0, y1 - y0)
    scale = 0.2 * max(x1 - x0, y1 - y0)
    centre = rng.uniform([x0 - pad, y0 - pad], [x1 + pad, y1 + pad], (n, 2))
    heading = rng.uniform(-np.pi, np.pi, n)
    boxes = box_corners(centre, heading, scale * rng.uniform(0.02, 1.0, n), scale * rng.uniform(0.02, 0.5, n))
    vertex = shapely.get_coordinates(polygon)[rng.integers(0, shapely.get_num_coordinates(polygon), n // 10)]
    boxes[: n // 10] += (vertex - boxes[: n // 10, 0])[:, None]  # touching at a vertex (or crossing there)
    return boxes


def _check_boxes(polygon, boxes, rng):
    valid = rng.uniform(size=len(boxes)) < 0.9
    want = shapely.intersects(polygon, shapely.polygons(boxes)) & valid
    for transposed in (False, True, None):
        got = PolygonIndex.build([polygon], transposed).intersects_boxes(0, boxes, valid)
        np.testing.assert_array_equal(got, want)
    assert 0 < want.sum() < valid.sum()


def test_boxes_intersect_as_shapely():
    rng = np.random.default_rng(3)
    for polygon in _hand_made() + [_star(rng, 150, (40.0, -20.0)) for _ in range(3)]:
        _check_boxes(polygon, _boxes(rng, polygon), rng)


def test_boxes_inside_around_and_in_a_hole():
    ring = shapely.Polygon([(0, 0), (10, 0), (10, 10), (0, 10)], holes=[[(3, 3), (7, 3), (7, 7), (3, 7)]])
    boxes = np.array([
        [[4, 4], [4, 6], [6, 6], [6, 4]],  # in the hole: apart
        [[-1, -1], [-1, 11], [11, 11], [11, -1]],  # around the polygon
        [[3, 3], [3, 2], [2, 2], [2, 3]],  # touching at a vertex
        [[11, 0], [11, 1], [12, 1], [12, 0]],  # apart
        [[10, 2], [10, 3], [11, 3], [11, 2]],  # an edge on an edge
        [[1, 1], [1, 2], [2, 2], [2, 1]],  # inside
        [[2.5, 2.5], [2.5, 7.5], [7.5, 7.5], [7.5, 2.5]],  # around the hole, inside the exterior
    ], float)  # fmt: skip
    want = [False, True, True, False, True, True, True]
    np.testing.assert_array_equal(shapely.intersects(ring, shapely.polygons(boxes)), want)
    for transposed in (False, True, None):
        got = PolygonIndex.build([ring], transposed).intersects_boxes(0, boxes, np.ones(len(boxes), bool))
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("seed", range(3))
def test_boxes_against_corridors_as_shapely(seed):
    """Corridors as ``idm_unroll`` builds them: a wiggly path buffered by half the ego's width, square caps."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, 240)
    heading = rng.uniform(-np.pi, np.pi)
    xy = (
        120.0 * t[:, None] * np.array([np.cos(heading), np.sin(heading)]) + rng.normal(0, 2, 2) * np.sin(6 * t)[:, None]
    )
    corridor = shapely.LineString(xy).buffer(1.05, cap_style="square")
    rng_boxes = np.random.default_rng(seed + 10)
    centre = xy[rng_boxes.integers(0, len(xy), 3000)] + rng_boxes.normal(0, 2.5, (3000, 2))
    boxes = box_corners(centre, rng_boxes.uniform(-np.pi, np.pi, 3000), 4.8, 2.0)
    _check_boxes(corridor, boxes, rng_boxes)


def test_mixed_pairs_and_a_scenario_map():
    """Pairs of several polygons in one call, on a scenario's drivable polygons (lanes of 90-350 vertices)."""
    polygons = load_scene("scenarios/merge.json").map.drivable_polygons
    rng = np.random.default_rng(7)
    pts = np.concatenate([_probes(rng, p) for p in polygons])
    k = rng.integers(0, len(polygons), len(pts))
    want = shapely.contains_xy(np.array(polygons, dtype=object)[k], pts[:, 0], pts[:, 1])
    np.testing.assert_array_equal(polygon_index(polygons).contains(k, pts[:, 0], pts[:, 1]), want)
    assert polygon_index(polygons) is polygon_index(list(polygons))  # built once per polygon objects


def test_box_grid_gives_every_box_a_point_lies_in_and_in_order():
    """BoxGrid: a point's cell lists exactly the boxes a scan of all of them finds (touching an edge included), in
    ascending order; boxes with a NaN or an empty extent contain nothing; points off the grid or NaN have no cell."""
    from core.inside import BoxGrid, grid_cell

    rng = np.random.default_rng(7)
    lo = rng.uniform(-200.0, 200.0, (300, 2))
    bounds = np.concatenate([lo, lo + rng.uniform(0.0, 40.0, (300, 2))], 1)
    bounds[5] = np.nan
    bounds[6] = [np.inf, np.inf, -np.inf, -np.inf]  # a polygon without vertices (PolygonIndex's bounds)
    bounds[7, 2] = bounds[7, 0]  # zero width: a segment still contains its own points
    grid = BoxGrid.build(bounds)
    assert 1 < grid.nx * grid.ny <= 1 << 16
    pts = np.concatenate([
        rng.uniform(-260.0, 260.0, (5000, 2)),
        bounds[rng.integers(0, 300, 500)][:, :2], bounds[rng.integers(0, 300, 500)][:, 2:],  # on corners
        np.array([[np.nan, 0.0], [0.0, np.nan], [1e9, 0.0]]),
    ])  # fmt: skip
    seen = 0
    for x, y in pts:
        inside = [k for k in range(300) if bounds[k, 0] <= x <= bounds[k, 2] and bounds[k, 1] <= y <= bounds[k, 3]]
        c = grid_cell(x, y, *grid.arrays[:5])
        listed = [] if c < 0 else list(grid.items[grid.start[c] : grid.start[c + 1]])
        assert listed == sorted(listed)
        got = [k for k in listed if bounds[k, 0] <= x <= bounds[k, 2] and bounds[k, 1] <= y <= bounds[k, 3]]
        assert got == inside, (x, y)
        seen += len(inside)
    assert seen > 1000  # the points do hit boxes
    assert 5 not in grid.items and 6 not in grid.items and 7 in grid.items


def test_area_masks_on_a_map_of_hundreds_of_polygons_equal_the_reference():
    """The scorer's one-pass masks through the bounds' grid, on 400 overlapping lane-like strips (a real map's
    count), against the per-polygon shapely reference of tests/test_scorer_batched.py."""
    from core.datatypes import EgoSpec
    from core.scorer import ScoringContext
    from tests.test_scorer_batched import assert_masks_match_reference

    rng = np.random.default_rng(3)
    polys = []
    for _ in range(400):
        x, y, a = rng.uniform(-150, 150), rng.uniform(-150, 150), rng.uniform(0, np.pi)
        d = np.array([np.cos(a), np.sin(a)])
        polys.append(shapely.LineString([(x, y), (x + 40 * d[0], y + 40 * d[1])]).buffer(1.8, cap_style="flat"))
    ctx = ScoringContext(
        polygons=tuple(polys), bounds=shapely.bounds(np.array(polys, dtype=object)).reshape(-1, 4),
        on_route=rng.random(400) < 0.3, connector=rng.random(400) < 0.2,
        centerline=np.array([[0.0, 0.0], [1.0, 0.0]]), ego_spec=EgoSpec(),
    )  # fmt: skip
    assert_masks_match_reference(rng.uniform(-160, 160, (40, 60, 2)), rng.uniform(-np.pi, np.pi, (40, 60)), ctx)


def test_box_grid_cache_keeps_its_polygons_alive():
    """The grid cache is keyed by the polygons' ids, so each entry holds the polygons: a freed polygon's id could
    otherwise be reused by another map's and fetch a stale grid."""
    from core import inside

    polys = [shapely.box(i, 0.0, i + 1.0, 1.0) for i in range(3)]
    bounds = shapely.bounds(np.array(polys, dtype=object))
    grid = inside.box_grid(polys, bounds)
    assert inside.box_grid(polys, bounds) is grid  # built once
    held, cached = inside._GRIDS[(*(id(p) for p in polys), np.ascontiguousarray(bounds, dtype=float).tobytes())]
    assert cached is grid and all(a is b for a, b in zip(held, polys))
    other = bounds + 100.0  # the same shapes with other bounds: another grid
    assert inside.box_grid(polys, other) is not grid and inside.box_grid(polys, other).x0 == 100.0
