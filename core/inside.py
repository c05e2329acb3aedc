"""Point-in-polygon with shapely's answers, compiled: ``PolygonIndex.contains`` (the scorer's area masks).

``shapely.contains_xy`` (GEOS) counts the crossings of a ray from the point with the rings' edges,
deciding each edge's side with an orientation predicate: a floating-point determinant behind an
error-bound filter, double-double arithmetic where the filter cannot decide. It costs ~120 ns a
(polygon, point) pair, and the scorer tests ~12k pairs per candidate set, three sets a tick.

Here the same count runs in numba over only the edges whose y-range can hold the point (each polygon's
edges binned by y), with the same exact comparisons (a vertex, a horizontal edge, the half-open
y-range) and the same filter. Where the filter decides, its sign is the exact one, so the answer is
the exact answer, which GEOS's is too; where it cannot (the point within rounding of an edge's line)
the pair goes to shapely. Boundary points are outside, as for ``contains``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
import shapely

_OUT, _IN, _UNSURE = 0, 1, 2
_INDEXES: dict[tuple[int, ...], PolygonIndex] = {}  # by the polygons' identities (each entry holds them)
_MAX_INDEXES = 16


@dataclass(frozen=True)
class PolygonIndex:
    """The polygons' closed rings and their edges binned by y, for ``contains``.

    verts (V, 2); polygon k's edges start at the vertices ``edges[bin_start[b] : bin_start[b + 1]]`` of its
    bins b in [bin_offset[k], bin_offset[k + 1]); bin b of polygon k covers y in y0[k] + [b', b' + 1) h[k]
    (b' = b - bin_offset[k]; the first and last bins are open towards their side)."""

    polygons: tuple
    verts: np.ndarray
    y0: np.ndarray
    h: np.ndarray
    bin_offset: np.ndarray
    bin_start: np.ndarray
    edges: np.ndarray

    @staticmethod
    def build(polygons: Sequence) -> PolygonIndex:
        verts, starts, owner = [np.zeros((0, 2))], [0], []
        for k, g in enumerate(polygons):
            for ring in shapely.get_rings(shapely.get_parts(g)):
                xy = shapely.get_coordinates(ring)  # closed: the first vertex repeated last
                verts.append(xy)
                starts.append(starts[-1] + len(xy))
                owner.append(k)
        verts = np.ascontiguousarray(np.concatenate(verts))
        starts, owner = np.array(starts, np.int64), np.array(owner, np.int64)
        y0, h, bin_offset, bin_start, edges = _bin_edges(verts, starts, owner, len(polygons))
        return PolygonIndex(tuple(polygons), verts, y0, h, bin_offset, bin_start, edges)

    def contains(self, k: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(M,) bool: does polygon k[m] contain point (x[m], y[m]) (its interior; ``shapely.contains_xy``)?"""
        state = _contains(k, x, y, self.verts, self.y0, self.h, self.bin_offset, self.bin_start, self.edges)
        unsure = np.flatnonzero(state == _UNSURE)
        out = state == _IN
        if len(unsure):  # GEOS's double-double fallback decides these
            out[unsure] = shapely.contains_xy(np.array(self.polygons, dtype=object)[k[unsure]], x[unsure], y[unsure])
        return out


def polygon_index(polygons: Sequence) -> PolygonIndex:
    """The index of these polygon objects, built once: a tick's scoring contexts share the map's polygons
    (shapely geometries are immutable; building takes ~0.4 ms, a third of what it saves a call)."""
    key = tuple(id(g) for g in polygons)
    index = _INDEXES.get(key)
    if index is None:
        index = PolygonIndex.build(polygons)
        if len(_INDEXES) >= _MAX_INDEXES:
            _INDEXES.pop(next(iter(_INDEXES)))  # the oldest
        _INDEXES[key] = index
    return index


@numba.njit(cache=True)
def _bin(y, y0, h, nb):
    # monotone in y (subtraction, division by h > 0 and floor are), so an edge registered in the bins of its
    # lowest and highest y is found from any y in between
    return min(max(int(math.floor((y - y0) / h)), 0), nb - 1)


@numba.njit(cache=True)
def _bin_edges(verts, starts, owner, num_polys):
    """Per polygon as many y-bins as edges, over its y-extent; each edge listed in every bin its y-range meets."""
    lo, hi = np.full(num_polys, np.inf), np.full(num_polys, -np.inf)
    count = np.zeros(num_polys, np.int64)
    for r in range(len(owner)):
        k = owner[r]
        for j in range(starts[r], starts[r + 1]):
            lo[k], hi[k] = min(lo[k], verts[j, 1]), max(hi[k], verts[j, 1])
        count[k] += starts[r + 1] - starts[r] - 1
    nb = np.maximum(count, 1)
    y0, h = np.zeros(num_polys), np.ones(num_polys)
    for k in range(num_polys):
        if hi[k] > lo[k]:
            y0[k], h[k] = lo[k], (hi[k] - lo[k]) / nb[k]
    bin_offset = np.zeros(num_polys + 1, np.int64)
    bin_offset[1:] = np.cumsum(nb)
    fill = np.zeros(bin_offset[-1], np.int64)
    _register(verts, starts, owner, y0, h, nb, bin_offset, fill, fill, False)  # count the bins' edges
    bin_start = np.zeros(bin_offset[-1] + 1, np.int64)
    bin_start[1:] = np.cumsum(fill)
    edges = np.empty(bin_start[-1], np.int64)
    _register(verts, starts, owner, y0, h, nb, bin_offset, bin_start[:-1].copy(), edges, True)  # write them
    return y0, h, bin_offset, bin_start, edges


@numba.njit(cache=True)
def _register(verts, starts, owner, y0, h, nb, bin_offset, cursor, out, write):
    """Every edge (its start vertex j) into the bins b its y-range meets: out[cursor[b]] = j (if ``write``),
    cursor[b] += 1."""
    for r in range(len(owner)):
        k = owner[r]
        for j in range(starts[r], starts[r + 1] - 1):
            y_a, y_b = verts[j, 1], verts[j + 1, 1]
            b0 = _bin(min(y_a, y_b), y0[k], h[k], nb[k])
            b1 = _bin(max(y_a, y_b), y0[k], h[k], nb[k])
            for b in range(bin_offset[k] + b0, bin_offset[k] + b1 + 1):
                if write:
                    out[cursor[b]] = j
                cursor[b] += 1


@numba.njit(cache=True)
def _sign(v):
    return 1 if v > 0.0 else (-1 if v < 0.0 else 0)


@numba.njit(cache=True)
def _orientation_filter(pax, pay, pbx, pby, pcx, pcy):
    """GEOS's orientationIndexFilter: the sign (-1, 0, 1) of the orientation of c against a -> b where the
    double determinant decides it, else 2 (GEOS then computes in double-double)."""
    detleft = (pax - pcx) * (pby - pcy)
    detright = (pay - pcy) * (pbx - pcx)
    det = detleft - detright
    if detleft > 0.0:
        if detright <= 0.0:
            return _sign(det)
        detsum = detleft + detright
    elif detleft < 0.0:
        if detright >= 0.0:
            return _sign(det)
        detsum = -detleft - detright
    else:
        return _sign(det)
    errbound = 1e-15 * detsum
    if det >= errbound or -det >= errbound:
        return _sign(det)
    return 2


@numba.njit(cache=True)
def _contains(k, x, y, verts, y0, h, bin_offset, bin_start, edges):
    """Per pair _IN / _OUT (boundary included) / _UNSURE: GEOS's RayCrossingCounter over the bin's edges."""
    out = np.empty(len(k), np.int8)
    for m in range(len(k)):
        p, px, py = k[m], x[m], y[m]
        b = bin_offset[p] + _bin(py, y0[p], h[p], bin_offset[p + 1] - bin_offset[p])
        crossings, state = 0, -1
        for e in range(bin_start[b], bin_start[b + 1]):
            j = edges[e]
            x1, y1, x2, y2 = verts[j, 0], verts[j, 1], verts[j + 1, 0], verts[j + 1, 1]
            if x1 < px and x2 < px:  # strictly left of the point
                continue
            if px == x2 and py == y2:  # on a vertex (each vertex ends one edge of its ring)
                state = _OUT
                break
            if y1 == py and y2 == py:  # horizontal: on it or not counted
                if min(x1, x2) <= px <= max(x1, x2):
                    state = _OUT
                    break
                continue
            if (y1 > py and y2 <= py) or (y2 > py and y1 <= py):  # upward edges include their start only
                orient = _orientation_filter(x1, y1, x2, y2, px, py)
                if orient == 2:
                    state = _UNSURE
                    break
                if orient == 0:  # on the edge
                    state = _OUT
                    break
                if y2 < y1:
                    orient = -orient
                if orient > 0:
                    crossings += 1
        out[m] = state if state >= 0 else (_IN if crossings % 2 == 1 else _OUT)
    return out
