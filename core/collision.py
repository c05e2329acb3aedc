"""Oriented-box intersection (separating-axis test: numpy, and compiled for the scorer's contact search) and nuPlan's
collision classification.

Boxes are corner arrays (..., 4, 2) in nuPlan order FL, RL, RR, FR (``geometry.box_corners``).
Touching counts as intersecting, as with shapely's ``intersects`` (docs/spec/pdm-and-cls.md §8).
"""

from __future__ import annotations

import enum

import numba
import numpy as np


class CollisionType(str, enum.Enum):
    """Spec §2.2 / §4.2 classification table, checked in this order."""

    STOPPED_EGO = "STOPPED_EGO"
    STOPPED_TRACK = "STOPPED_TRACK"
    ACTIVE_REAR = "ACTIVE_REAR"
    ACTIVE_FRONT = "ACTIVE_FRONT"
    ACTIVE_LATERAL = "ACTIVE_LATERAL"


COLLISION_TYPES = tuple(CollisionType)  # integer codes index this tuple
STOPPED_SPEED = 0.05  # [m/s] ego / track speed at or below which it counts as stopped (spec §2.2)
REAR_ANGLE = np.deg2rad(150.0)  # [rad] centroid more than this off the ego heading is behind (spec §2.2)
FRONT_ANGLE = np.deg2rad(30.0)  # [rad] centroid less than this off the ego heading is ahead (spec §2.3 TTC)


def _project(axes: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min and max (..., K) of points (..., P, 2) projected on axes (..., K, 2)."""
    p = axes[..., :, None, 0] * pts[..., None, :, 0] + axes[..., :, None, 1] * pts[..., None, :, 1]
    return p.min(-1), p.max(-1)


def boxes_intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(...) bool: do convex quadrilaterals a (..., 4, 2) and b (..., 4, 2) (broadcast) overlap or touch?

    SAT on corner arrays: two rectangles are disjoint iff their projections on one of the four edge
    directions are disjoint (for rectangles the edge directions are the other edges' normals).
    """
    a, b = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float))
    axes = np.stack(
        [
            a[..., 1, :] - a[..., 0, :],
            a[..., 2, :] - a[..., 1, :],
            b[..., 1, :] - b[..., 0, :],
            b[..., 2, :] - b[..., 1, :],
        ],
        -2,
    )  # (..., 4, 2)  fmt: skip
    amin, amax = _project(axes, a)
    bmin, bmax = _project(axes, b)
    return ~((amax < bmin) | (bmax < amin)).any(-1)


def obb_intersect(ca, ha, la, wa, cb, hb, lb, wb) -> np.ndarray:
    """(...) bool: do oriented boxes a and b overlap or touch? The fast path used by the scorer.

    Centres ca, cb (..., 2) [m], headings ha, hb (...) [rad], half lengths la, lb and half widths
    wa, wb (...) [m] (a half length of 0 makes a segment, e.g. the front bumper). SAT on the four box
    axes: separated along unit axis n iff |d . n| > r_a(n) + r_b(n), with r the box's projected radius.
    """
    dx, dy = cb[..., 0] - ca[..., 0], cb[..., 1] - ca[..., 1]
    cos_a, sin_a, cos_b, sin_b = np.cos(ha), np.sin(ha), np.cos(hb), np.sin(hb)
    cos_ab = np.abs(cos_a * cos_b + sin_a * sin_b)  # |u_a . u_b| = |v_a . v_b|
    sin_ab = np.abs(sin_a * cos_b - cos_a * sin_b)  # |u_a . v_b| = |v_a . u_b|
    sep = np.abs(dx * cos_a + dy * sin_a) > la + lb * cos_ab + wb * sin_ab  # along u_a
    sep |= np.abs(-dx * sin_a + dy * cos_a) > wa + lb * sin_ab + wb * cos_ab  # along v_a
    sep |= np.abs(dx * cos_b + dy * sin_b) > lb + la * cos_ab + wa * sin_ab  # along u_b
    sep |= np.abs(-dx * sin_b + dy * cos_b) > wb + la * sin_ab + wa * cos_ab  # along v_b
    return ~sep


def segment_intersects_box(p: np.ndarray, q: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(...) bool: does segment p (..., 2) -> q (..., 2) meet rectangle box (..., 4, 2)?"""
    seg = np.stack([p, q], -2)  # (..., 2, 2)
    d = q - p
    axes = np.stack(
        [box[..., 1, :] - box[..., 0, :], box[..., 2, :] - box[..., 1, :], np.stack([-d[..., 1], d[..., 0]], -1)], -2
    )  # (..., 3, 2)  fmt: skip
    smin, smax = _project(axes, seg)
    bmin, bmax = _project(axes, box)
    return ~((smax < bmin) | (bmax < smin)).any(-1)


def bearing(ego_xy: np.ndarray, ego_heading: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(...) [rad] in [0, pi]: angle between the ego heading and the rear axle -> point direction."""
    d = point - ego_xy
    ang = np.arctan2(d[..., 1], d[..., 0]) - ego_heading
    return np.abs((ang + np.pi) % (2.0 * np.pi) - np.pi)


def classify(
    ego_speed: np.ndarray,
    ego_xy: np.ndarray,
    ego_heading: np.ndarray,
    ego_centre: np.ndarray,
    ego_half: tuple[float, float],
    obj_is_agent: np.ndarray,
    obj_speed: np.ndarray,
    obj_centre: np.ndarray,
    obj_heading: np.ndarray,
    obj_half: np.ndarray,
) -> np.ndarray:
    """Collision type codes (...) (indices into ``COLLISION_TYPES``) for colliding pairs (spec §2.2 table).

    ego_speed (...) [m/s], ego_xy (..., 2) rear axle, ego_heading (...), ego_centre (..., 2) box centre,
    ego_half (half length, half width) [m]; obj_is_agent (...) bool, obj_speed (...) [m/s], obj_centre
    (..., 2), obj_heading (...), obj_half (..., 2) [m].
    """
    u = np.stack([np.cos(ego_heading), np.sin(ego_heading)], -1)
    bumper = ego_centre + ego_half[0] * u  # the FL -> FR segment as a zero-length box
    front = obb_intersect(bumper, ego_heading, 0.0, ego_half[1], obj_centre, obj_heading, obj_half[..., 0],
                          obj_half[..., 1])  # fmt: skip
    behind = bearing(ego_xy, ego_heading, obj_centre) > REAR_ANGLE
    code = np.full(np.shape(ego_speed), COLLISION_TYPES.index(CollisionType.ACTIVE_LATERAL))
    code = np.where(front, COLLISION_TYPES.index(CollisionType.ACTIVE_FRONT), code)
    code = np.where(behind, COLLISION_TYPES.index(CollisionType.ACTIVE_REAR), code)
    stopped_track = ~obj_is_agent | (obj_speed <= STOPPED_SPEED)
    code = np.where(stopped_track, COLLISION_TYPES.index(CollisionType.STOPPED_TRACK), code)
    code = np.where(ego_speed <= STOPPED_SPEED, COLLISION_TYPES.index(CollisionType.STOPPED_EGO), code)
    return code


def is_at_fault(code: np.ndarray, ego_off_lane: np.ndarray) -> np.ndarray:
    """(...) bool: FRONT or STOPPED_TRACK, or LATERAL while the ego is off its lane (spec §2.2, §4.2)."""
    front = code == COLLISION_TYPES.index(CollisionType.ACTIVE_FRONT)
    stopped = code == COLLISION_TYPES.index(CollisionType.STOPPED_TRACK)
    lateral = code == COLLISION_TYPES.index(CollisionType.ACTIVE_LATERAL)
    return front | stopped | (lateral & ego_off_lane)


def close_pairs(xa, ya, ra, xb, yb, rb) -> np.ndarray:
    """(...) bool circle prefilter (broadcast): could boxes with centres (xa, ya), (xb, yb) and half-diagonals
    ra, rb touch?"""
    dx = xa - xb
    dy = ya - yb
    r = ra + rb
    return dx * dx + dy * dy <= r * r + 1e-9


@numba.njit(cache=True)
def box_contacts(ex, ey, cos_e, sin_e, circle, ax, ay, cos_a, sin_a, valid, a_radius, a_half, d, c, e_radius, e_half):
    """Contacts (K, 5) int64 rows (j, s, t, i, r) of ego boxes with agent boxes, found in one compiled pass.

    Ego: candidate rows r = g * c + i (group g, candidate i) at steps t, shifted by shift s: centres ex, ey
    (S, R, n), heading cos_e, sin_e (R, n), half-diagonal e_radius, (half length, half width) e_half; circle
    (3, S, G, n): each group's (x, y, radius) bound of its candidates. Agents: slot j of group g (row
    j = g * J + slot) at frames t + d[s]: centres ax, ay and heading cos_a, sin_a (G, J, NF), valid (G, J, NF),
    half-diagonal a_radius (G, J), a_half (G, J, 2). Rows come in the order j, s, t, i.

    The same tests, in the same floating-point operations, as ``close_pairs`` (the group circle, then each
    candidate's circle) and ``obb_intersect``: numpy's and this kernel's answers are equal bit for bit.
    """
    num_s, _, n = ex.shape
    num_g, width = a_radius.shape
    out = np.empty((1024, 5), np.int64)
    k = 0
    for g in range(num_g):
        for slot in range(width):
            rb, lb, wb = a_radius[g, slot], a_half[g, slot, 0], a_half[g, slot, 1]
            for s in range(num_s):
                for t in range(n):
                    f = d[s] + t
                    if not valid[g, slot, f]:
                        continue
                    bx, by = ax[g, slot, f], ay[g, slot, f]
                    dx, dy, r = circle[0, s, g, t] - bx, circle[1, s, g, t] - by, circle[2, s, g, t] + rb
                    if not dx * dx + dy * dy <= r * r + 1e-9:
                        continue
                    for i in range(c):
                        row = g * c + i
                        dx, dy, r = ex[s, row, t] - bx, ey[s, row, t] - by, e_radius + rb
                        if not dx * dx + dy * dy <= r * r + 1e-9:
                            continue
                        if _obb_separated(bx - ex[s, row, t], by - ey[s, row, t], cos_e[row, t], sin_e[row, t],
                                          e_half[0], e_half[1], cos_a[g, slot, f], sin_a[g, slot, f], lb, wb):  # fmt: skip
                            continue
                        if k == len(out):
                            grown = np.empty((2 * k, 5), np.int64)
                            grown[:k] = out
                            out = grown
                        out[k, 0], out[k, 1], out[k, 2], out[k, 3], out[k, 4] = g * width + slot, s, t, i, row
                        k += 1
    return out[:k]


@numba.njit(cache=True)
def _obb_separated(dx, dy, cos_a, sin_a, la, wa, cos_b, sin_b, lb, wb):
    """``obb_intersect``'s separating-axis test for one pair (d = centre b - centre a), negated."""
    cos_ab = abs(cos_a * cos_b + sin_a * sin_b)
    sin_ab = abs(sin_a * cos_b - cos_a * sin_b)
    return (
        abs(dx * cos_a + dy * sin_a) > la + lb * cos_ab + wb * sin_ab
        or abs(-dx * sin_a + dy * cos_a) > wa + lb * sin_ab + wb * cos_ab
        or abs(dx * cos_b + dy * sin_b) > lb + la * cos_ab + wa * sin_ab
        or abs(-dx * sin_b + dy * cos_b) > wb + la * sin_ab + wa * cos_ab
    )
