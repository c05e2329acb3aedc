"""Drivable area from a source's own road geometry, repaired into polygons that stay valid as saved.

Sources describe the road surface in different ways: AV2 ships drivable-area polygons; nuScenes (via
ScenarioNet) ships the outline of its drivable area as closed solid lines named ``boundary_N`` (an
outer ring and its holes); Waymo ships open road edges. Every lane is drivable as well (nuPlan counts
lanes and connectors in its drivable layer), so its strip joins the union.

``DrivableArea`` holds one ring without holes, and scenario files round coordinates to 2 decimals, so
the union is cut into hole-free pieces and each piece is made valid after that rounding: a polygon
that is valid only at full precision is what stopped scene-0061's closed loop with a GEOS
TopologyException.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.ops import split

SAVE_DECIMALS = 2  # core.scenario writes polygon coordinates with 2 decimals
MIN_AREA = 0.05  # [m^2] slivers left by the repair are dropped
EDGE_REACH = 3.0  # [m] how far beyond the lanes an open road edge can extend the drivable area


def repair(geom):
    """A valid (Multi)Polygon of the areal part of any geometry (shapely.make_valid, lines dropped)."""
    geom = shapely.make_valid(geom)
    polys = [g for g in shapely.get_parts(geom) if isinstance(g, shapely.Polygon) and g.area > 0]
    if not polys:
        return shapely.Polygon()
    return shapely.union_all(polys) if len(polys) > 1 else polys[0]


def _hole_free(poly, depth: int = 0) -> list:
    """Cut a polygon with holes into pieces without holes: a vertical line through each hole."""
    if not poly.interiors or depth > 64:
        return [shapely.Polygon(poly.exterior)]
    x = poly.interiors[0].centroid.x
    lo, hi = poly.bounds[1] - 1.0, poly.bounds[3] + 1.0
    out = []
    for part in split(poly, shapely.LineString([(x, lo), (x, hi)])).geoms:
        if isinstance(part, shapely.Polygon) and part.area > 0:
            out += _hole_free(part, depth + 1)
    return out


def saved_rings(geom) -> list[np.ndarray]:
    """(P, 2) rings of hole-free pieces that are valid after rounding to ``SAVE_DECIMALS``."""
    rings: list[np.ndarray] = []
    todo = [repair(geom)]
    for _ in range(4):  # rounding can break a piece again: repair and retry a few times
        again = []
        for g in todo:
            for poly in shapely.get_parts(g):
                if not isinstance(poly, shapely.Polygon):
                    continue
                for piece in _hole_free(poly):
                    ring = np.round(np.asarray(piece.exterior.coords)[:-1], SAVE_DECIMALS)
                    if len(ring) < 3:
                        continue
                    rounded = shapely.Polygon(ring)
                    if rounded.is_valid and rounded.area >= MIN_AREA:
                        rings.append(ring)
                    elif not rounded.is_valid and rounded.area >= MIN_AREA:
                        again.append(repair(rounded))
        todo = again
        if not todo:
            break
    return rings


def even_odd(rings: list[np.ndarray]):
    """Region enclosed by closed rings under the even-odd rule (an outline and its holes): the faces the
    rings cut the plane into, kept where an odd number of rings encloses them."""
    polys = [repair(shapely.Polygon(r)) for r in rings]
    tree = shapely.STRtree(polys)
    lines = shapely.union_all([shapely.LineString(np.vstack([r, r[:1]])) for r in rings])
    faces = shapely.get_parts(shapely.polygonize(shapely.get_parts(lines)))
    keep = [f for f in faces if len(tree.query(f.representative_point(), predicate="within")) % 2 == 1]
    return shapely.union_all(keep) if keep else shapely.Polygon()


def edge_cells(lanes, edges: list[np.ndarray], reach: float = EDGE_REACH):
    """Road between the lanes and open road edges: the cells that the edges cut out of the lanes grown by
    ``reach`` and that hold lane surface. Without a cut the growth is bounded by ``reach``."""
    grown = lanes.buffer(reach)
    lines = shapely.union_all([shapely.LineString(e) for e in edges if len(e) >= 2] + [grown.boundary])
    cells = shapely.get_parts(shapely.polygonize(shapely.get_parts(lines)))
    keep = [c for c in cells if c.intersection(lanes).area > 1.0 and grown.contains(c.representative_point())]
    return shapely.union_all(keep) if keep else shapely.Polygon()


def is_closed(line: np.ndarray, tol: float = 0.1) -> bool:
    return len(line) >= 4 and float(np.hypot(*(line[0] - line[-1]))) <= tol
