"""Validation of an imported log: what would make a closed loop on it misleading, found before scoring.

``import_warnings`` reads the scene and the figures ``assemble_scene`` put in its metadata and returns
``[{"frame", "text"}]``: the frame where the problem starts (so ``inspect`` can put it on the timeline)
and one line of text. ``import`` prints them as its report; they are saved in ``metadata`` as
``import_warnings``. ``assumptions`` says, for each piece the source lacks, what was assumed instead.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import shapely

from ..datatypes import Agent, Scene
from ..geometry import box_corners

ROUTE_COVERAGE_MIN = 0.95  # the logged ego centre is in a route lane at least this often


def ego_corners(ego: Agent) -> np.ndarray:
    """(F, 4, 2) corners of the ego box."""
    return box_corners(ego.track.xy, ego.track.heading, ego.length, ego.width)


def corners_inside(union, corners: np.ndarray, tol: float) -> np.ndarray:
    """(F, 4) bool: corner within ``tol`` of the union (slack for polygons that meet edge to edge).
    Distances only for the points outside: buffering a whole city's union costs far more."""
    inside = shapely.contains_xy(union, corners[..., 0], corners[..., 1])
    out = np.flatnonzero(~inside.reshape(-1))
    if len(out):
        pts = shapely.points(corners.reshape(-1, 2)[out])
        inside.reshape(-1)[out] = shapely.distance(union, pts) <= tol
    return inside


def off_drivable_frames(scene: Scene) -> np.ndarray:
    """Simulated frames where an ego corner lies outside every lane and drivable area (10 cm slack)."""
    corners = ego_corners(scene.ego)[scene.start_frame :]
    inside = corners_inside(scene.map.drivable_union, corners, 0.1).all(-1)
    return scene.start_frame + np.flatnonzero(~inside)


def import_warnings(scene: Scene) -> list[dict]:
    meta, start = scene.metadata, scene.start_frame
    out = []
    off = off_drivable_frames(scene)
    if len(off):
        out.append(
            {
                "frame": int(off[0]),
                "text": f"the logged ego leaves the drivable area in {len(off)} of {scene.num_frames - start} "
                f"simulated frames (first at frame {int(off[0])}): the expert's own drive would score drivable 0",
            }
        )
    for hit in meta.get("overlaps_at_start", []):
        out.append(
            {
                "frame": start,
                "text": f"agent {hit['id']} ({hit['type']}) overlaps the ego at the start by {hit['area_m2']} m^2",
            }
        )
    for hit in meta.get("overlaps_in_log", []):
        if hit["first_frame"] > start:
            out.append(
                {
                    "frame": hit["first_frame"],
                    "text": f"agent {hit['id']} touches the logged ego box in {hit['frames']} frames from frame "
                    f"{hit['first_frame']}: a replay collides there whatever the planner does",
                }
            )
    cov = meta.get("route_coverage", 1.0)
    if cov < ROUTE_COVERAGE_MIN:
        out.append({"frame": start, "text": f"the route lanes hold the logged ego centre in only {cov:.0%} of frames"})
    route = scene.route
    gaps = [(a, b) for a, b in zip(route, route[1:]) if b not in scene.map.lanes[a].successors]
    if gaps:
        out.append(
            {
                "frame": start,
                "text": f"the route has {len(gaps)} step(s) without a successor link (lane changes or missing "
                f"connectivity), first {gaps[0][0]} -> {gaps[0][1]}: route following may stop there",
            }
        )
    top = float(np.max(scene.ego.track.speed[start:])) if scene.num_frames > start else 0.0
    limit = max(ln.speed_limit or 0.0 for ln in scene.map.lanes.values())
    if top > limit + 0.5:
        out.append({"frame": start, "text": f"the logged ego reaches {top:.1f} m/s, above every lane limit"})
    return out


def raise_missing_speed_limits(lanes: dict, ego_speed: np.ndarray, default: float) -> tuple[dict, float]:
    """Where the source has no speed limits: lanes below the recorded driver's top speed (+0.5 m/s, rounded
    up to 1 m/s) are raised to it, so that the log itself is not a speeding offence. Returns (lanes, limit)."""
    limit = max(default, float(np.ceil(float(np.max(ego_speed)) + 0.5)))
    out = {k: (replace(ln, speed_limit=limit) if (ln.speed_limit or 0.0) < limit else ln) for k, ln in lanes.items()}
    return out, limit


def assumptions(meta: dict, limit: float | None) -> dict:
    """Piece the source lacks -> what the scene assumes instead (saved in metadata, shown by inspect)."""
    missing = set(meta.get("missing", []))
    d = meta.get("defaults", {})
    out = {}
    if "traffic_lights" in missing:
        stops = meta.get("inferred_stops", [])
        out["traffic_lights"] = (
            f"none in the source; red on {len(stops)} route connector(s) while the logged ego waited at their "
            "entry (inferred_stops: from the log start until it moved on), every other lane always passable"
            if stops
            else "none: every lane is always passable (no red light can be run or obeyed)"
        )
    if "speed_limits" in missing:
        base = d.get("speed_limit_lane_mps", 15.0), d.get("speed_limit_connector_mps", 11.0)
        out["speed_limits"] = f"{base[0]} m/s on lanes, {base[1]} m/s on connectors" + (
            f", raised to {limit:.0f} m/s where the recorded driver drove faster" if limit and limit > base[1] else ""
        )
    if "lane_connectivity" in missing:
        out["lane_connectivity"] = "derived: a lane end within 1 m of a lane start, headings within 0.8 rad"
    if "stop_lines" in missing:
        out["stop_lines"] = (
            "none in the source; the logged ego's waits stand in for them (see traffic_lights)"
            if meta.get("inferred_stops")
            else "none: no stop is required anywhere"
        )
    if "route" in missing:
        out["route"] = (
            "the lanes the logged ego drove through, joined by successor links where they exist, then on "
            "along the straightest successors until 120 m of road lies past the last logged pose"
        )
    if "box_sizes" in missing:
        out["box_sizes"] = "per-category defaults (defaults.sizes_m)"
    if "drivable_areas" in missing:
        out["drivable_areas"] = "the lanes only"
    return out
