"""Angles, frames, oriented boxes and polyline projection (numpy, vectorised; the projection scan compiled)."""

from __future__ import annotations

import numba
import numpy as np


def wrap_angle(angle):
    """Wrap to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def rotation(heading) -> np.ndarray:
    """(..., 2, 2) rotation matrices for headings (...)."""
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def to_local(xy: np.ndarray, origin_xy: np.ndarray, origin_heading: float) -> np.ndarray:
    """World points (..., 2) -> frame at origin with x along origin_heading."""
    c, s = np.cos(origin_heading), np.sin(origin_heading)
    d = np.asarray(xy) - origin_xy
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def to_world(xy: np.ndarray, origin_xy: np.ndarray, origin_heading: float) -> np.ndarray:
    """Inverse of ``to_local``."""
    c, s = np.cos(origin_heading), np.sin(origin_heading)
    xy = np.asarray(xy)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1) + origin_xy


def box_corners(xy, heading, length, width) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes centred at xy (..., 2), nuPlan order FL, RL, RR, FR.

    length and width broadcast against heading (...). Corners 0 -> 3 (FL -> FR) is the front bumper.
    """
    xy, heading = np.asarray(xy, float), np.asarray(heading, float)
    hl = np.broadcast_to(np.asarray(length, float) / 2.0, heading.shape)
    hw = np.broadcast_to(np.asarray(width, float) / 2.0, heading.shape)
    local = np.stack(
        [np.stack([hl, hw], -1), np.stack([-hl, hw], -1), np.stack([-hl, -hw], -1), np.stack([hl, -hw], -1)],
        -2,
    )  # (..., 4, 2)
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    x = c * local[..., 0] - s * local[..., 1] + xy[..., None, 0]
    y = s * local[..., 0] + c * local[..., 1] + xy[..., None, 1]
    return np.stack([x, y], -1)


def rear_axle_to_center(xy, heading, offset: float) -> np.ndarray:
    """Shift rear-axle positions (..., 2) forward by offset along heading (...)."""
    heading = np.asarray(heading)
    return np.asarray(xy) + offset * np.stack([np.cos(heading), np.sin(heading)], -1)


def center_to_rear_axle(xy, heading, offset: float) -> np.ndarray:
    return rear_axle_to_center(xy, heading, -offset)


def arc_length(polyline: np.ndarray) -> np.ndarray:
    """Cumulative arc length (P,) of a polyline (P, 2), starting at 0."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=-1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def polyline_headings(polyline: np.ndarray) -> np.ndarray:
    """(P,) heading of each vertex (forward difference; last copies the previous)."""
    d = np.diff(polyline, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]]) if len(h) else np.zeros(len(polyline))


def interpolate_polyline(polyline: np.ndarray, s, cum: np.ndarray | None = None) -> np.ndarray:
    """Poses (..., 3) [x, y, heading] at arc lengths s (...), clipped to the polyline.

    cum: the polyline's ``arc_length`` if already known.
    """
    cum = arc_length(polyline) if cum is None else cum
    s = np.clip(np.asarray(s, float), 0.0, cum[-1])
    x = np.interp(s, cum, polyline[:, 0])
    y = np.interp(s, cum, polyline[:, 1])
    seg = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(polyline) - 2)
    d = polyline[seg + 1] - polyline[seg]
    return np.stack([x, y, np.arctan2(d[..., 1], d[..., 0])], -1)


def resample_polyline(polyline: np.ndarray, spacing: float) -> np.ndarray:
    """Resample (P, 2) at a fixed arc-length spacing, keeping both ends."""
    cum = arc_length(polyline)
    n = max(int(np.ceil(cum[-1] / spacing)), 1)
    s = np.linspace(0.0, cum[-1], n + 1)
    return np.stack([np.interp(s, cum, polyline[:, 0]), np.interp(s, cum, polyline[:, 1])], -1)


def project_to_polyline(points: np.ndarray, polyline: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length s (M,) and signed lateral offset d (M,) (left positive) of points (M, 2).

    Points before the start or past the end project onto the extended end segments, so s can be
    negative or exceed the length (useful for progress along a route). The nearest segment (ties to
    the lowest index) is found by a compiled scan over all segments: exact, O(M P) without the
    (M, P, 2) temporaries (the scorer projects every candidate on a ~600-point route each tick).
    """
    points = np.ascontiguousarray(np.atleast_2d(np.asarray(points, float)))
    polyline = np.ascontiguousarray(polyline, dtype=float)
    if len(polyline) < 2:
        raise ValueError(f"project_to_polyline: the polyline needs >= 2 points, got {len(polyline)}")
    k, uc = _nearest_segment(points, polyline)  # (M,) segment index, clipped parameter
    a, ab = polyline[k], polyline[k + 1] - polyline[k]  # (M, 2)
    ap = points - a
    seg_len = np.sqrt(np.maximum((ab**2).sum(-1), 1e-12))
    s = arc_length(polyline)[k] + uc * seg_len
    cross = ab[:, 0] * ap[:, 1] - ab[:, 1] * ap[:, 0]
    return s, cross / seg_len


@numba.njit(cache=True)
def _nearest_segment(points, polyline):
    """Per point the segment with the smallest squared distance (first on ties) and its parameter u,
    clipped to [0, 1] except below 0 on the first and above 1 on the last segment (extended ends)."""
    m, n = len(points), len(polyline) - 1
    best_k = np.zeros(m, np.int64)
    best_u = np.zeros(m)
    for i in range(m):
        px, py = points[i, 0], points[i, 1]
        best = np.inf
        for j in range(n):
            ax, ay = polyline[j, 0], polyline[j, 1]
            bx, by = polyline[j + 1, 0] - ax, polyline[j + 1, 1] - ay
            u = ((px - ax) * bx + (py - ay) * by) / max(bx * bx + by * by, 1e-12)
            if j > 0:
                u = max(u, 0.0)
            if j < n - 1:
                u = min(u, 1.0)
            dx, dy = px - (ax + u * bx), py - (ay + u * by)
            d2 = dx * dx + dy * dy
            if d2 < best:
                best, best_k[i], best_u[i] = d2, j, u
    return best_k, best_u


def offset_polyline(polyline: np.ndarray, offset: float) -> np.ndarray:
    """Parallel copy of a polyline, offset to the left (positive) or right."""
    h = polyline_headings(polyline)
    normal = np.stack([-np.sin(h), np.cos(h)], -1)
    return polyline + offset * normal


def project_to_dense_polyline(points: np.ndarray, polyline: np.ndarray, tree=None) -> tuple[np.ndarray, np.ndarray]:
    """``project_to_polyline`` for densely sampled polylines (~1 m): nearest vertex by KD-tree, then
    only its two adjacent segments are considered. O(M log P) instead of O(M P)."""
    from scipy.spatial import cKDTree  # lazy: scipy (~0.3 s of a start-up that may not need it)

    points = np.atleast_2d(np.asarray(points, float))
    tree = cKDTree(polyline) if tree is None else tree
    _, k = tree.query(points)
    n = len(polyline)
    seg = np.stack([np.clip(k - 1, 0, n - 2), np.clip(k, 0, n - 2)], 1)  # (M, 2) candidate segments
    a, b = polyline[seg], polyline[seg + 1]  # (M, 2, 2)
    ab = b - a
    seg_len2 = np.maximum((ab**2).sum(-1), 1e-12)
    ap = points[:, None] - a
    u = (ap * ab).sum(-1) / seg_len2
    lo = np.where(seg == 0, -np.inf, 0.0)
    hi = np.where(seg == n - 2, np.inf, 1.0)
    uc = np.clip(u, lo, hi)
    dist2 = ((ap - uc[..., None] * ab) ** 2).sum(-1)
    j = np.argmin(dist2, 1)
    rows = np.arange(len(points))
    sj, uj = seg[rows, j], uc[rows, j]
    cum = arc_length(polyline)
    seg_len = np.sqrt(seg_len2[rows, j])
    s = cum[sj] + uj * seg_len
    cross = ab[rows, j, 0] * ap[rows, j, 1] - ab[rows, j, 1] * ap[rows, j, 0]
    return s, cross / seg_len
