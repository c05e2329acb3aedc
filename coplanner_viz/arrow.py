"""Rerun components built straight as arrow arrays, for what the debugger logs every tick.

Rerun's archetypes convert their inputs in Python on every log (a colour tuple ~50 us, a scalar ~35 us, a list of
strips per strip). A tick logs ~35 entities, so the logger builds the arrays itself where that is measurably
cheaper, and keeps the parts that repeat from tick to tick (styles, hover ids) built once. Every array here equals
the one Rerun would build from the same input (tests/test_viz_logging.py).
"""

from __future__ import annotations

from functools import cache

import numba
import numpy as np
import pyarrow as pa
import rerun as rr

STRIPS = rr.LineStrips2D.descriptor_strips()
SCALARS = rr.Scalars.descriptor_scalars()
_STRIP_TYPE = rr.components.LineStrip2DBatch._ARROW_DATATYPE  # list<fixed_size_list<float not null>[2] not null>


class Column:
    """A component batch or column whose arrow array is built already: all that ``log`` and ``send_columns``
    read of one (its descriptor and array). Rerun's own columns rebuild their list array on every send."""

    __slots__ = ("descriptor", "array")

    def __init__(self, descriptor, array: pa.Array):
        self.descriptor, self.array = descriptor, array

    def component_descriptor(self):
        return self.descriptor

    def as_arrow_array(self) -> pa.Array:
        return self.array


def frozen(columns) -> tuple:
    """Component columns (or batches) with their arrow arrays built now, to be sent again as they are."""
    return tuple(Column(c.component_descriptor(), c.as_arrow_array()) for c in columns)


def described(descriptor, array: pa.Array) -> rr.DescribedComponentBatch:
    """A built arrow array as the component ``log`` takes."""
    return rr.DescribedComponentBatch(Column(descriptor, array), descriptor)


def batches(*archetypes) -> tuple:
    """The components of archetypes (e.g. a style-only ``LineStrips2D.from_fields`` and an ``AnyValues``) as
    ``log`` takes them, converted once."""
    return tuple(
        described(b.component_descriptor(), b.as_arrow_array()) for a in archetypes for b in a.as_component_batches()
    )


def strips_batch(strips: pa.Array | list) -> rr.DescribedComponentBatch:
    """LineStrips2D's strips component of a ``strips_array`` (or of a list of (n, 2) strips, converted by Rerun)."""
    if not isinstance(strips, pa.Array):
        return rr.LineStrips2D(strips).as_component_batches()[0]
    return described(STRIPS, strips)


def scalar(value: float) -> list:
    """``rr.Scalars(value)``'s one component: a tick logs ~20 series points, and the archetype's converters cost
    more than the log call itself (~70 against ~35 us a point)."""
    return [described(SCALARS, pa.array([float(value)], pa.float64()))]


def any_values(**fields) -> list:
    """``rr.AnyValues(**fields)``'s components for float values: Rerun parses each through its type registry
    (~20 us a field); float64 is what that registry gives them."""
    return [
        described(rr.ComponentDescriptor(k), pa.array(np.asarray(v, np.float64).reshape(-1))) for k, v in fields.items()
    ]


@cache
def packed(color: tuple) -> np.ndarray:
    """One colour as Rerun's packed 0xRRGGBBAA (1,) uint32: the same arrow values as the tuple, converted once."""
    r, g, b, a = (*color, 255) if len(color) == 3 else color
    out = np.array([(r << 24) | (g << 16) | (b << 8) | a], np.uint32)
    out.flags.writeable = False  # shared by every caller
    return out


def strips_array(points: np.ndarray, lengths: np.ndarray) -> pa.Array:
    """LineStrip2D arrow array from concatenated points (M, 2) and strip lengths (S,): Rerun converts a list of
    strips one by one in Python (the bulk of the logging time for the K x N x A denoising strips)."""
    flat = pa.array(np.ascontiguousarray(points, np.float32).reshape(-1))
    values = pa.FixedSizeListArray.from_arrays(flat, type=_STRIP_TYPE.value_type)
    offsets = pa.array(np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32))
    return pa.ListArray.from_arrays(offsets, values, type=_STRIP_TYPE)


def equal_strips(strips: np.ndarray) -> pa.Array:
    """``strips_array`` of M strips of L points each, (M, L, 2)."""
    M, L = strips.shape[:2]
    return strips_array(strips.reshape(M * L, 2), np.full(M, L))


def finite_strips(poses: np.ndarray, use: np.ndarray | None = None) -> tuple[list[np.ndarray] | pa.Array, np.ndarray]:
    """Split (M, T, >=2) into strips of xy, dropping non-finite points and rows with use[i] False.

    Returns (strips, index of each strip's row); strips is one arrow array when every kept row is finite.
    """
    rows = np.arange(len(poses)) if use is None else np.flatnonzero(use)
    xy = poses[rows, :, :2]
    if len(rows) and np.isfinite(xy).all():  # fast path: equal-length strips
        return strips_array(xy.reshape(-1, 2), np.full(len(rows), xy.shape[1])), rows
    strips, kept = [], []
    for i, p in enumerate(poses):
        if use is not None and not use[i]:
            continue
        ok = np.isfinite(p[:, :2]).all(-1)
        if ok.sum() >= 2:
            strips.append(np.ascontiguousarray(p[ok, :2], np.float32))
            kept.append(i)
    return strips, np.array(kept, int)


def stride_index(n: int, stride: int) -> np.ndarray:
    """Every stride-th of n frames, and the last."""
    idx = np.arange(0, n, max(stride, 1))
    return idx if len(idx) == 0 or idx[-1] == n - 1 else np.r_[idx, n - 1]


def thinned_strips(poses: np.ndarray, use: np.ndarray, agent: np.ndarray, stride: int):
    """Like finite_strips, keeping every stride-th frame (and the last) of the agents' rows (agent > 0) and
    every frame of the ego's; returns (one arrow array, index of each strip's row)."""
    T = poses.shape[1]
    thin = stride_index(T, stride)
    rows = np.flatnonzero(use)
    ego = agent[rows] == 0
    if len(rows) and min(T, len(thin)) >= 2:
        lengths = np.where(ego, T, len(thin))
        pts = np.empty((int(lengths.sum()), 2), np.float32)
        if _thin_points(poses, rows, ego, thin, pts):  # every kept point finite: laid out in one pass
            return strips_array(pts, lengths), rows
    pts, lengths, kept = [], [], []
    for i in rows:
        p = poses[i, :, :2] if agent[i] == 0 else poses[i, thin, :2]
        p = p[np.isfinite(p).all(-1)]
        if len(p) >= 2:
            pts.append(p)
            lengths.append(len(p))
            kept.append(i)
    if not kept:
        return [], np.zeros(0, int)
    return strips_array(np.concatenate(pts), np.array(lengths)), np.array(kept, int)


@numba.njit(cache=True)
def _thin_points(poses, rows, ego, thin, out) -> bool:
    """out (M, 2) <- the xy of rows (every frame of an ego row, the thin frames of the others), in row order;
    False (out partly written) at the first non-finite value. numpy's index arithmetic cost ~0.15 ms an anchor."""
    w = 0
    for i in range(rows.shape[0]):
        p = poses[rows[i]]
        n = p.shape[0] if ego[i] else thin.shape[0]
        for j in range(n):
            f = j if ego[i] else thin[j]
            x, y = p[f, 0], p[f, 1]
            if not (np.isfinite(x) and np.isfinite(y)):
                return False
            out[w, 0] = x
            out[w, 1] = y
            w += 1
    return True


def row_points(xy: np.ndarray, first: np.ndarray, rest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """xy (S, B, R, F, 2) -> (S, B, len(first) + (R - 1) len(rest), 2) float32: per (s, b) row 0 at frames
    ``first``, then rows 1.. at frames ``rest``, laid out as strips; and (S,) whether all of step s is finite."""
    S, B, R = xy.shape[:3]
    out = np.empty((S, B, len(first) + (R - 1) * len(rest), 2), np.float32)
    ok = np.empty(S, np.bool_)
    _row_points(xy, np.asarray(first, np.int64), np.asarray(rest, np.int64), out, ok)
    return out, ok


@numba.njit(cache=True)
def _row_points(xy, first, rest, out, ok):
    for s in range(xy.shape[0]):
        finite = True
        for b in range(xy.shape[1]):
            w = 0
            for r in range(xy.shape[2]):
                frames = first if r == 0 else rest
                for f in frames:
                    x, y = xy[s, b, r, f, 0], xy[s, b, r, f, 1]
                    finite = finite and np.isfinite(x) and np.isfinite(y)
                    out[s, b, w, 0] = x
                    out[s, b, w, 1] = y
                    w += 1
        ok[s] = finite
