"""Polyline projection: the compiled scan against the brute-force numpy formulation."""

from __future__ import annotations

import numpy as np
import pytest

from core.geometry import arc_length, project_to_polyline


def _reference(points, polyline):
    """All (M, P - 1) foot points at once; argmin (first on ties) over squared distances."""
    points = np.atleast_2d(np.asarray(points, float))
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    seg_len2 = np.maximum((ab**2).sum(-1), 1e-12)
    ap = points[:, None, :] - a[None]
    u = (ap * ab[None]).sum(-1) / seg_len2
    lo, hi = np.zeros_like(u), np.ones_like(u)
    lo[:, 0], hi[:, -1] = -np.inf, np.inf
    uc = np.clip(u, lo, hi)
    foot = a[None] + uc[..., None] * ab[None]
    k = np.argmin(((points[:, None, :] - foot) ** 2).sum(-1), axis=1)
    rows = np.arange(len(points))
    seg_len = np.sqrt(seg_len2)
    s = arc_length(polyline)[k] + uc[rows, k] * seg_len[k]
    d = (ab[k, 0] * ap[rows, k, 1] - ab[k, 1] * ap[rows, k, 0]) / seg_len[k]
    return s, d


def test_projection_matches_the_brute_force_formulation():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 3 * np.pi, 400)
    curvy = np.stack([20 * np.cos(t) + t, 20 * np.sin(t)], -1)  # a spiral-ish loop: near-ties across laps
    kinked = np.array([[0, 0], [10, 0], [10, 10], [0, 10], [0, 0.5]], float)
    for poly in (curvy, kinked):
        pts = rng.uniform(poly.min(0) - 15, poly.max(0) + 15, (500, 2))
        pts[:20] = poly[rng.integers(0, len(poly), 20)]  # on vertices
        s, d = project_to_polyline(pts, poly)
        rs, rd = _reference(pts, poly)
        np.testing.assert_allclose(s, rs, rtol=0, atol=1e-9)
        np.testing.assert_allclose(d, rd, rtol=0, atol=1e-9)


def test_projection_hand_cases():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    s, d = project_to_polyline(np.array([[5.0, 2.0], [-3.0, -1.0], [12.0, 15.0], [11.0, 5.0]]), line)
    np.testing.assert_allclose(s, [5.0, -3.0, 25.0, 15.0])  # extended ends give s < 0 and s > length
    np.testing.assert_allclose(d, [2.0, -1.0, -2.0, -1.0])  # left of the direction of travel is positive
    with pytest.raises(ValueError, match="needs >= 2 points"):
        project_to_polyline(np.zeros((1, 2)), np.zeros((1, 2)))
