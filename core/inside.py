"""Polygon predicates with shapely's answers, compiled: ``PolygonIndex.contains`` (points, the scorer's area
masks) and ``PolygonIndex.intersects_boxes`` (oriented boxes, the IDM proposals' corridor test).

``shapely.contains_xy`` (GEOS) counts the crossings of a ray from the point with the rings' edges,
deciding each edge's side with an orientation predicate: a floating-point determinant behind an
error-bound filter, double-double arithmetic where the filter cannot decide. It costs ~120 ns a
(polygon, point) pair, and the scorer tests ~12k pairs per candidate set, three sets a tick;
``shapely.intersects`` of a freshly buffered corridor with ~100 agent boxes ~0.2 ms (most of it GEOS
preparing the corridor), four corridors a refine.

Here the same tests run in numba over only the edges whose y-range can matter (each polygon's edges
binned by y), with GEOS's exact comparisons (a vertex, a horizontal edge, the half-open y-range) and
its orientation filter. Where the filter decides, its sign is the exact one, so the answer is the
exact answer, which GEOS's is too; where it cannot (a point within rounding of an edge's line) the
pair goes to shapely. Boundary points are outside for ``contains``; touching counts for ``intersects``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
import shapely

OUT, IN, UNSURE, ON = 0, 1, 2, 3  # ``locate``'s answers (ON: on the boundary)
_INDEXES: dict[tuple[int, ...], PolygonIndex] = {}  # by the polygons' identities (each entry holds them)
_GRIDS: dict[tuple, tuple] = {}  # by the polygons' identities and bounds: (the polygons, their BoxGrid)
_MAX_INDEXES = 16


@dataclass(frozen=True)
class PolygonIndex:
    """The polygons' closed rings and their edges binned by y (by x for the polygons k with ``flip[k]``: their
    coordinates are stored as (y, x), and the queries swap theirs; every test below is exact, so it answers alike).

    verts (V, 2); ring r is verts[starts[r] : starts[r + 1]] (closed), polygon k owns rings
    rings[k] .. rings[k + 1] (exterior, holes, every part); bounds (L, 4) min x, min y, max x, max y.
    Polygon k's edges start at the vertices ``edges[bin_start[b] : bin_start[b + 1]]`` of its
    bins b in [bin_offset[k], bin_offset[k + 1]); bin b of polygon k covers y in y0[k] + [b', b' + 1) h[k]
    (b' = b - bin_offset[k]; the first and last bins are open towards their side)."""

    polygons: tuple
    flip: np.ndarray
    verts: np.ndarray
    starts: np.ndarray
    rings: np.ndarray
    bounds: np.ndarray
    y0: np.ndarray
    h: np.ndarray
    bin_offset: np.ndarray
    bin_start: np.ndarray
    edges: np.ndarray

    @staticmethod
    def build(polygons: Sequence, transposed: bool | None = None) -> PolygonIndex:
        """``transposed`` None: each polygon binned along the longer side of its bounding box (along a lane or a
        corridor, so that a bin holds the few edges across it, not a whole side); True / False: all by x / y."""
        arr = np.empty(len(polygons), dtype=object)
        arr[:] = list(polygons)
        if ((shapely.get_type_id(arr) == 3) & (shapely.get_num_interior_rings(arr) == 0)).all():
            verts, idx = shapely.get_coordinates(arr, return_index=True)  # one closed ring a polygon (or none)
            starts = np.zeros(len(arr) + 1, np.int64)
            starts[1:] = np.cumsum(np.bincount(idx, minlength=len(arr))) if len(arr) > 1 else len(verts)
            owner = np.arange(len(arr), dtype=np.int64)
        else:
            verts, starts, owner = [np.zeros((0, 2))], [0], []
            for k, g in enumerate(polygons):
                for ring in shapely.get_rings(shapely.get_parts(g)):  # exterior and holes of every part
                    xy = shapely.get_coordinates(ring)  # closed: the first vertex repeated last
                    verts.append(xy)
                    starts.append(starts[-1] + len(xy))
                    owner.append(k)
            verts, starts, owner = np.concatenate(verts), np.array(starts, np.int64), np.array(owner, np.int64)
        mode = -1 if transposed is None else int(transposed)
        arrays = _index_arrays(np.ascontiguousarray(verts, dtype=float), starts, owner, len(arr), mode)
        return PolygonIndex(tuple(polygons), *arrays)

    @property
    def _bins(self) -> tuple:
        return self.verts, self.y0, self.h, self.bin_offset, self.bin_start, self.edges

    @property
    def arrays(self) -> tuple:
        """(flip, verts, y0, h, bin_offset, bin_start, edges): what compiled callers pass to ``locate``."""
        return self.flip, *self._bins

    def contains(self, k: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(M,) bool: does polygon k[m] contain point (x[m], y[m]) (its interior; ``shapely.contains_xy``)?"""
        k = np.asarray(k, np.int64)
        x, y = np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(y, dtype=float)
        state = _contains(k, x, y, self.flip, *self._bins)
        unsure = np.flatnonzero(state == UNSURE)
        out = state == IN
        if len(unsure):  # GEOS's double-double fallback decides these
            out[unsure] = shapely.contains_xy(np.array(self.polygons, dtype=object)[k[unsure]], x[unsure], y[unsure])
        return out

    def intersects_boxes(self, k: int, boxes: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """(N,) bool: does polygon k intersect (or touch) box n (corners boxes[n] (4, 2), a convex quadrilateral),
        for the boxes with valid[n] (the others False); ``shapely.intersects`` with ``shapely.polygons(boxes)``."""
        boxes = np.asarray(boxes, dtype=float)
        stored = np.ascontiguousarray(boxes[..., ::-1] if self.flip[k] else boxes)
        valid = np.ascontiguousarray(valid, dtype=np.bool_)
        state = _intersects_boxes(k, stored, valid, self.starts, self.rings, self.bounds, *self._bins)
        unsure = np.flatnonzero(state == UNSURE)
        out = state == IN
        if len(unsure):  # GEOS's double-double fallback decides these
            out[unsure] = shapely.intersects(self.polygons[k], shapely.polygons(boxes[unsure]))
        return out


def polygon_index(polygons: Sequence) -> PolygonIndex:
    """The index of these polygon objects, built once: a tick's scoring contexts share the map's polygons
    (shapely geometries are immutable; building a map's takes ~0.1 ms, a tenth of what it saves a call)."""
    key = tuple(id(g) for g in polygons)
    index = _INDEXES.get(key)
    if index is None:
        index = PolygonIndex.build(polygons)
        if len(_INDEXES) >= _MAX_INDEXES:
            _INDEXES.pop(next(iter(_INDEXES)))  # the oldest
        _INDEXES[key] = index
    return index


@dataclass(frozen=True)
class BoxGrid:
    """Axis-aligned boxes (L, 4: min x, min y, max x, max y) on a uniform grid, so that a point's candidate boxes
    are its cell's, not all L: cell (i, j) lists, ascending, the boxes that overlap it. A point inside box k lies
    in one of k's cells (``grid_cell`` is monotone in x and y), so scanning the point's cell and testing each
    box finds exactly the boxes a scan of all L finds, in the same order. A real map has hundreds of drivable
    polygons (nuScenes scene-0553: 482), and the scorer's area masks tested every point against each one's box.

    Boxes with a NaN or an empty extent (a polygon without vertices) contain no point and are in no cell."""

    x0: float
    y0: float
    cell: float
    nx: int
    ny: int
    start: np.ndarray  # (nx * ny + 1,) cell c's boxes are items[start[c] : start[c + 1]]
    items: np.ndarray

    @staticmethod
    def build(bounds: np.ndarray, per_cell: float = 1.0, max_cells: int = 1 << 16) -> BoxGrid:
        """Square cells sized for ~``per_cell`` boxes a cell if they tiled the boxes' extent, at most ``max_cells``."""
        b = np.asarray(bounds, dtype=float).reshape(-1, 4)
        ok = np.isfinite(b).all(1) & (b[:, 0] <= b[:, 2]) & (b[:, 1] <= b[:, 3])
        if not ok.any():
            return BoxGrid(0.0, 0.0, 1.0, 1, 1, np.zeros(2, np.int64), np.zeros(0, np.int64))
        x0, y0, x1, y1 = float(b[ok, 0].min()), float(b[ok, 1].min()), float(b[ok, 2].max()), float(b[ok, 3].max())
        w, h = x1 - x0, y1 - y0
        cell = max(math.sqrt(max(w * h, 1e-6) * per_cell / ok.sum()), w / 4096, h / 4096, 1e-3)
        while (math.floor(w / cell) + 1) * (math.floor(h / cell) + 1) > max_cells:
            cell *= 1.5
        # the cells of the largest coordinates, computed as grid_cell computes a point's
        nx, ny = _cell(x1, x0, cell, 1 << 30) + 1, _cell(y1, y0, cell, 1 << 30) + 1
        start, items = _grid_arrays(b, ok, x0, y0, cell, nx, ny)
        return BoxGrid(x0, y0, cell, nx, ny, start, items)

    @property
    def arrays(self) -> tuple:
        """(x0, y0, cell, nx, ny, start, items): what compiled callers pass to ``grid_cell``."""
        return self.x0, self.y0, self.cell, self.nx, self.ny, self.start, self.items


def box_grid(polygons: Sequence, bounds: np.ndarray) -> BoxGrid:
    """The grid of these polygons' bounds (``bounds``, theirs), built once per polygon set (as ``polygon_index``;
    the entry holds the polygons, so that their ids are not reused while it lives)."""
    b = np.ascontiguousarray(bounds, dtype=float)
    key = (*(id(g) for g in polygons), b.tobytes())  # the bounds too: a context may carry others for the same shapes
    hit = _GRIDS.get(key)
    if hit is None:
        hit = (tuple(polygons), BoxGrid.build(b))
        if len(_GRIDS) >= _MAX_INDEXES:
            _GRIDS.pop(next(iter(_GRIDS)))  # the oldest
        _GRIDS[key] = hit
    return hit[1]


@numba.njit(cache=True)
def _cell(v, v0, cell, n):
    # monotone in v (subtraction, division by cell > 0 and floor are); clamped to [0, n - 1]
    return min(max(int(math.floor((v - v0) / cell)), 0), n - 1)


@numba.njit(cache=True)
def grid_cell(x, y, x0, y0, cell, nx, ny):
    """The cell of point (x, y), or -1 outside the grid (then it is in no box, a NaN coordinate included)."""
    fx, fy = (x - x0) / cell, (y - y0) / cell
    if not (fx >= 0.0 and fy >= 0.0 and fx < nx and fy < ny):
        return -1
    return _cell(y, y0, cell, ny) * nx + _cell(x, x0, cell, nx)


@numba.njit(cache=True)
def _box_cells(bounds, k, x0, y0, cell, nx, ny):
    return (_cell(bounds[k, 0], x0, cell, nx), _cell(bounds[k, 2], x0, cell, nx),
            _cell(bounds[k, 1], y0, cell, ny), _cell(bounds[k, 3], y0, cell, ny))  # fmt: skip


@numba.njit(cache=True)
def _grid_arrays(bounds, ok, x0, y0, cell, nx, ny):
    """``BoxGrid``'s start and items: every valid box k in the cells from its min corner's to its max corner's,
    k ascending within a cell."""
    count = np.zeros(nx * ny, np.int64)
    for k in range(len(bounds)):
        if ok[k]:
            i0, i1, j0, j1 = _box_cells(bounds, k, x0, y0, cell, nx, ny)
            for j in range(j0, j1 + 1):
                for i in range(i0, i1 + 1):
                    count[j * nx + i] += 1
    start = np.zeros(nx * ny + 1, np.int64)
    start[1:] = np.cumsum(count)
    items, cursor = np.empty(start[-1], np.int64), start[:-1].copy()
    for k in range(len(bounds)):
        if ok[k]:
            i0, i1, j0, j1 = _box_cells(bounds, k, x0, y0, cell, nx, ny)
            for j in range(j0, j1 + 1):
                for i in range(i0, i1 + 1):
                    items[cursor[j * nx + i]] = k
                    cursor[j * nx + i] += 1
    return start, items


@numba.njit(cache=True)
def _bin(y, y0, h, nb):
    # monotone in y (subtraction, division by h > 0 and floor are), so an edge registered in the bins of its
    # lowest and highest y is found from any y in between
    return min(max(int(math.floor((y - y0) / h)), 0), nb - 1)


@numba.njit(cache=True)
def _index_arrays(verts, starts, owner, num_polys, mode):
    """``PolygonIndex``'s arrays after ``polygons``: flip (mode 1: every polygon, 0: none, -1: those wider than
    tall), verts, rings, bounds and the y-bins (``_bin_edges``)."""
    lo, hi = np.full((num_polys, 2), np.inf), np.full((num_polys, 2), -np.inf)
    for r in range(len(owner)):
        for j in range(starts[r], starts[r + 1]):
            for d in range(2):
                lo[owner[r], d], hi[owner[r], d] = min(lo[owner[r], d], verts[j, d]), max(hi[owner[r], d], verts[j, d])
    flip = np.full(num_polys, mode == 1)
    if mode == -1:
        for k in range(num_polys):
            flip[k] = hi[k, 0] - lo[k, 0] > hi[k, 1] - lo[k, 1]
    stored = np.empty_like(verts)
    for r in range(len(owner)):
        swap = flip[owner[r]]
        for j in range(starts[r], starts[r + 1]):
            stored[j, 0], stored[j, 1] = (verts[j, 1], verts[j, 0]) if swap else (verts[j, 0], verts[j, 1])
    rings = np.searchsorted(owner, np.arange(num_polys + 1)).astype(np.int64)  # owner is sorted
    bounds, y0s, h, bin_offset, bin_start, edges = _bin_edges(stored, starts, owner, num_polys)
    return flip, stored, starts, rings, bounds, y0s, h, bin_offset, bin_start, edges


@numba.njit(cache=True)
def _bin_edges(verts, starts, owner, num_polys):
    """Per polygon its bounds and as many y-bins as edges over its y-extent, each edge listed in every bin its
    y-range meets (bounds of a polygon without vertices: +inf min, -inf max, so that nothing meets it)."""
    bounds = np.empty((num_polys, 4))
    bounds[:, :2], bounds[:, 2:] = np.inf, -np.inf
    count = np.zeros(num_polys, np.int64)
    for r in range(len(owner)):
        k = owner[r]
        for j in range(starts[r], starts[r + 1]):
            bounds[k, 0], bounds[k, 1] = min(bounds[k, 0], verts[j, 0]), min(bounds[k, 1], verts[j, 1])
            bounds[k, 2], bounds[k, 3] = max(bounds[k, 2], verts[j, 0]), max(bounds[k, 3], verts[j, 1])
        count[k] += max(starts[r + 1] - starts[r] - 1, 0)
    nb = np.maximum(count, 1)
    y0, h = np.zeros(num_polys), np.ones(num_polys)
    for k in range(num_polys):
        if bounds[k, 3] > bounds[k, 1]:
            y0[k], h[k] = bounds[k, 1], (bounds[k, 3] - bounds[k, 1]) / nb[k]
    bin_offset = np.zeros(num_polys + 1, np.int64)
    bin_offset[1:] = np.cumsum(nb)
    fill = np.zeros(bin_offset[-1], np.int64)
    _register(verts, starts, owner, y0, h, nb, bin_offset, fill, fill, False)  # count the bins' edges
    bin_start = np.zeros(bin_offset[-1] + 1, np.int64)
    bin_start[1:] = np.cumsum(fill)
    edges = np.empty(bin_start[-1], np.int64)
    _register(verts, starts, owner, y0, h, nb, bin_offset, bin_start[:-1].copy(), edges, True)  # write them
    return bounds, y0, h, bin_offset, bin_start, edges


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
def _locate(p, px, py, verts, y0, h, bin_offset, bin_start, edges):
    """IN / OUT / ON / UNSURE of point (px, py) against polygon p: GEOS's RayCrossingCounter over the
    edges of the point's bin."""
    b = bin_offset[p] + _bin(py, y0[p], h[p], bin_offset[p + 1] - bin_offset[p])
    crossings = 0
    for e in range(bin_start[b], bin_start[b + 1]):
        j = edges[e]
        x1, y1, x2, y2 = verts[j, 0], verts[j, 1], verts[j + 1, 0], verts[j + 1, 1]
        if x1 < px and x2 < px:  # strictly left of the point
            continue
        if px == x2 and py == y2:  # on a vertex (each vertex ends one edge of its ring)
            return ON
        if y1 == py and y2 == py:  # horizontal: on it or not counted
            if min(x1, x2) <= px <= max(x1, x2):
                return ON
            continue
        if (y1 > py and y2 <= py) or (y2 > py and y1 <= py):  # upward edges include their start only
            orient = _orientation_filter(x1, y1, x2, y2, px, py)
            if orient == 2:
                return UNSURE
            if orient == 0:  # on the edge
                return ON
            if y2 < y1:
                orient = -orient
            if orient > 0:
                crossings += 1
    return IN if crossings % 2 == 1 else OUT


@numba.njit(cache=True)
def locate(p, x, y, flip, verts, y0, h, bin_offset, bin_start, edges):
    """For compiled callers (``PolygonIndex.arrays``): point (x, y) against polygon p, IN, OUT, ON (its boundary)
    or UNSURE (the filter could not decide; ``contains`` asks shapely then)."""
    px, py = (y, x) if flip[p] else (x, y)
    return _locate(p, px, py, verts, y0, h, bin_offset, bin_start, edges)


@numba.njit(cache=True)
def _contains(k, x, y, flip, verts, y0, h, bin_offset, bin_start, edges):
    """Per pair IN / OUT (the boundary included) / UNSURE."""
    out = np.empty(len(k), np.int8)
    for m in range(len(k)):
        state = locate(k[m], x[m], y[m], flip, verts, y0, h, bin_offset, bin_start, edges)
        out[m] = OUT if state == ON else state
    return out


@numba.njit(cache=True)
def _on_segment(ax, ay, bx, by, px, py):
    # p collinear with a -> b: on the segment iff within its bounding box (exact comparisons)
    return min(ax, bx) <= px <= max(ax, bx) and min(ay, by) <= py <= max(ay, by)


@numba.njit(cache=True)
def _segments_meet(ax, ay, bx, by, cx, cy, dx, dy):
    """1 if segments ab and cd share a point (touching included), 0 if not, 2 where a sign is undecided: the
    orientation test (crossing, or an end point on the other segment), exact where the filter decides."""
    d1 = _orientation_filter(cx, cy, dx, dy, ax, ay)
    d2 = _orientation_filter(cx, cy, dx, dy, bx, by)
    d3 = _orientation_filter(ax, ay, bx, by, cx, cy)
    d4 = _orientation_filter(ax, ay, bx, by, dx, dy)
    if d1 == 2 or d2 == 2 or d3 == 2 or d4 == 2:
        return 2
    if d1 * d2 < 0 and d3 * d4 < 0:
        return 1
    if (
        (d1 == 0 and _on_segment(cx, cy, dx, dy, ax, ay))
        or (d2 == 0 and _on_segment(cx, cy, dx, dy, bx, by))
        or (d3 == 0 and _on_segment(ax, ay, bx, by, cx, cy))
        or (d4 == 0 and _on_segment(ax, ay, bx, by, dx, dy))
    ):
        return 1
    return 0


@numba.njit(cache=True)
def _in_quad(q, px, py):
    """IN / OUT / ON / UNSURE of a point against a convex quadrilateral q (4, 2) of either orientation."""
    pos, neg = 0, 0
    for i in range(4):
        o = _orientation_filter(q[i, 0], q[i, 1], q[(i + 1) % 4, 0], q[(i + 1) % 4, 1], px, py)
        if o == 2:
            return UNSURE
        pos += o > 0
        neg += o < 0
    if pos == 4 or neg == 4:
        return IN
    return ON if pos + neg < 4 and (pos == 0 or neg == 0) else OUT


@numba.njit(cache=True)
def _beyond_a_side(q, turn, x1, y1, x2, y2):
    """Whether both ends of a segment lie strictly outside one side's line of the convex quadrilateral q whose
    inner side is orientation ``turn`` (then they cannot meet; 4 sign tests where the full test makes 16)."""
    for i in range(4):
        ax, ay, bx, by = q[i, 0], q[i, 1], q[(i + 1) % 4, 0], q[(i + 1) % 4, 1]
        if (
            _orientation_filter(ax, ay, bx, by, x1, y1) == -turn
            and _orientation_filter(ax, ay, bx, by, x2, y2) == -turn
        ):
            return True
    return False


@numba.njit(cache=True)
def _intersects_boxes(k, boxes, valid, starts, rings, bounds, verts, y0, h, bin_offset, bin_start, edges):
    """Per box IN (they intersect or touch) / OUT / UNSURE: the boundaries meet (an edge pair of the bins
    the box's y-range spans), or, where they do not, one lies inside the other (a box corner in the polygon,
    or a ring's first vertex in the box)."""
    out = np.zeros(len(boxes), np.int8)
    nb = bin_offset[k + 1] - bin_offset[k]
    for n in range(len(boxes)):
        if not valid[n]:
            continue
        q = boxes[n]
        qx0, qy0 = min(q[0, 0], q[1, 0], q[2, 0], q[3, 0]), min(q[0, 1], q[1, 1], q[2, 1], q[3, 1])
        qx1, qy1 = max(q[0, 0], q[1, 0], q[2, 0], q[3, 0]), max(q[0, 1], q[1, 1], q[2, 1], q[3, 1])
        if qx1 < bounds[k, 0] or qx0 > bounds[k, 2] or qy1 < bounds[k, 1] or qy0 > bounds[k, 3]:
            continue
        state = OUT
        turn = _orientation_filter(q[0, 0], q[0, 1], q[1, 0], q[1, 1], q[2, 0], q[2, 1])  # the box's inner side
        b0 = bin_offset[k] + _bin(qy0, y0[k], h[k], nb)
        b1 = bin_offset[k] + _bin(qy1, y0[k], h[k], nb)
        for e in range(bin_start[b0], bin_start[b1 + 1]):  # the bins b0..b1 are contiguous
            j = edges[e]
            x1, y1, x2, y2 = verts[j, 0], verts[j, 1], verts[j + 1, 0], verts[j + 1, 1]
            if max(x1, x2) < qx0 or min(x1, x2) > qx1 or max(y1, y2) < qy0 or min(y1, y2) > qy1:
                continue  # bounding boxes apart: the segments cannot meet
            if (turn == 1 or turn == -1) and _beyond_a_side(q, turn, x1, y1, x2, y2):
                continue
            for i in range(4):
                met = _segments_meet(q[i, 0], q[i, 1], q[(i + 1) % 4, 0], q[(i + 1) % 4, 1], x1, y1, x2, y2)
                if met != 0:
                    state = IN if met == 1 else UNSURE
                    break
            if state != OUT:
                break
        if state == OUT:  # boundaries apart: inside one another, or disjoint
            corner = _locate(k, q[0, 0], q[0, 1], verts, y0, h, bin_offset, bin_start, edges)
            state = IN if corner == IN or corner == ON else (UNSURE if corner == UNSURE else OUT)
            for r in range(rings[k], rings[k + 1]):
                if state != OUT:
                    break
                first = _in_quad(q, verts[starts[r], 0], verts[starts[r], 1])
                state = IN if first == IN or first == ON else (UNSURE if first == UNSURE else OUT)
        out[n] = state
    return out
