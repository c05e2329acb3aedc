"""The compiled point-in-polygon (core.inside) against shapely.contains_xy: the same answer for every pair.

Hand-made polygons (a square, an L with horizontal and vertical edges, a polygon with a hole, a multi-
polygon, a thin lane-like strip, a sliver, a rotated box) and random star polygons, probed at random points,
at every vertex, on edge midpoints, just off the vertices and within rounding of the edges (where the
double filter cannot decide and shapely does).
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from core.inside import _UNSURE, PolygonIndex, _contains, polygon_index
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


def _check(polygons, rng):
    index = PolygonIndex.build(polygons)
    undecided = 0
    for k, polygon in enumerate(polygons):
        pts = _probes(rng, polygon)
        kk = np.full(len(pts), k)
        want = shapely.contains_xy(polygon, pts[:, 0], pts[:, 1])
        np.testing.assert_array_equal(index.contains(kk, pts[:, 0], pts[:, 1]), want)
        state = _contains(kk, pts[:, 0], pts[:, 1], index.verts, index.y0, index.h, index.bin_offset,
                          index.bin_start, index.edges)  # fmt: skip
        undecided += int((state == _UNSURE).sum())
        assert 0 < want.sum() < len(want)
    return undecided


def test_hand_made_polygons_answer_as_shapely():
    assert _check(_hand_made(), np.random.default_rng(0)) > 0  # shapely's fallback was exercised


@pytest.mark.parametrize("seed", range(5))
def test_random_star_polygons_answer_as_shapely(seed):
    rng = np.random.default_rng(seed)
    _check([_star(rng, int(rng.integers(3, 200)), rng.uniform(-500, 500, 2)) for _ in range(6)], rng)


def test_mixed_pairs_and_a_scenario_map():
    """Pairs of several polygons in one call, on a scenario's drivable polygons (lanes of 90-350 vertices)."""
    polygons = load_scene("scenarios/merge.json").map.drivable_polygons
    rng = np.random.default_rng(7)
    pts = np.concatenate([_probes(rng, p) for p in polygons])
    k = rng.integers(0, len(polygons), len(pts))
    want = shapely.contains_xy(np.array(polygons, dtype=object)[k], pts[:, 0], pts[:, 1])
    np.testing.assert_array_equal(polygon_index(polygons).contains(k, pts[:, 0], pts[:, 1]), want)
    assert polygon_index(polygons) is polygon_index(list(polygons))  # built once per polygon objects
