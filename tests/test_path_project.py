"""``Path.project``: the compiled step after the KD-tree against the numpy formulation it replaced, bitwise."""

from __future__ import annotations

import numpy as np
import pytest

from core.route import Path


def _reference(path: Path, xy: np.ndarray) -> np.ndarray:
    """The numpy formulation: the better of the two segments at the nearest vertex, all points at once."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    i = path._tree.query(xy)[1]
    pts = path.poses[:, :2]
    best_s, best_d = path.s[i].copy(), np.full(len(xy), np.inf)
    for lo in (i - 1, i):
        lo = np.clip(lo, 0, len(pts) - 2)
        a, ab = pts[lo], pts[lo + 1] - pts[lo]
        u = np.clip(((xy - a) * ab).sum(-1) / np.maximum((ab**2).sum(-1), 1e-12), 0.0, 1.0)
        d = np.hypot(*(a + u[:, None] * ab - xy).T)
        better = d < best_d
        best_d = np.where(better, d, best_d)
        best_s = np.where(better, path.s[lo] + u * (path.s[lo + 1] - path.s[lo]), best_s)
    return best_s


def _same(got, want):
    assert got.dtype == want.dtype and got.shape == want.shape
    assert got.tobytes() == want.tobytes()  # bitwise, signed zeros included


@pytest.mark.parametrize("seed", range(4))
def test_random_paths_project_as_the_numpy_formulation(seed):
    rng = np.random.default_rng(seed)
    for _ in range(40):
        n = int(rng.integers(2, 200))
        xy = np.cumsum(rng.normal(0.0, 1.0, (n, 2)), 0) * rng.uniform(0.01, 100.0)
        path = Path.from_polyline(xy, float(rng.uniform(0.05, 2.0)))
        v = path.poses[:, :2]
        q = np.concatenate(
            [
                rng.uniform(v.min(0) - 5.0, v.max(0) + 5.0, (300, 2)),  # before the start, past the end too
                v,  # on the vertices
                (v[:-1] + v[1:]) / 2,  # on the segments
                v + 1e-13,
            ]
        )
        _same(path.project(q), _reference(path, q))


def test_hand_cases():
    path = Path.from_polyline(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), 0.5)
    q = np.array([[-0.0, -0.0], [-3.0, 1.0], [5.0, -0.0], [10.0, 0.0], [12.0, -2.0], [10.0, 15.0], [7.0, 7.0]])
    _same(path.project(q), _reference(path, q))
    _same(path.project(q[0]), _reference(path, q[0]))  # one point (2,) as (1, 2)
    two = Path.from_polyline(np.array([[1.0, 1.0], [1.0, 1.0 + 1e-3]]), 0.5)  # one segment
    _same(two.project(q), _reference(two, q))
