"""Map builders for the procedural families: road reference curves, parallel lanes, intersections.

Every road is a reference curve (arc length ``s``, left-positive lateral offset ``d``); its lanes
are parallel offsets of it, so positions given in road coordinates map to the world with
``RoadRef.to_world``. Polylines are (P, 2) in metres, in driving direction.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..datatypes import Crosswalk, DrivableArea, Lane, MapData, StopLine
from ..geometry import resample_polyline

REF_SPACING = 1.0  # [m] internal spacing of reference curves
LANE_SPACING = 2.0  # [m] vertex spacing written to lane polylines (keeps files small)


@dataclass(frozen=True)
class RoadRef:
    """A reference curve: xy (P, 2) [m], s (P,) [m], heading (P,) [rad, unwrapped]."""

    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def heading_at(self, s) -> np.ndarray:
        return np.interp(s, self.s, self.heading)

    def to_world(self, s, d) -> np.ndarray:
        """(..., 2) world points for road coordinates s, d (...); extrapolates linearly past the ends."""
        s = np.asarray(s, float)
        d = np.asarray(d, float)
        h = self.heading_at(s)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        # linear extrapolation beyond the ends keeps agents moving off the map edge
        lo, hi = s < 0, s > self.length
        x = np.where(lo, self.xy[0, 0] + s * np.cos(self.heading[0]), x)
        y = np.where(lo, self.xy[0, 1] + s * np.sin(self.heading[0]), y)
        x = np.where(hi, self.xy[-1, 0] + (s - self.length) * np.cos(self.heading[-1]), x)
        y = np.where(hi, self.xy[-1, 1] + (s - self.length) * np.sin(self.heading[-1]), y)
        return np.stack([x - d * np.sin(h), y + d * np.cos(h)], -1)

    def polyline(self, s0: float, s1: float, d: float = 0.0, spacing: float = LANE_SPACING) -> np.ndarray:
        """(P, 2) offset copy of the curve between s0 and s1 (reversed when s1 < s0)."""
        n = max(int(np.ceil(abs(s1 - s0) / spacing)), 1)
        s = np.linspace(s0, s1, n + 1)
        return self.to_world(s, np.full_like(s, d))


def make_ref(start_xy, start_heading: float, pieces: list[tuple[float, float]]) -> RoadRef:
    """Reference curve from pieces (length [m], curvature [1/m]) with linear curvature blends.

    Curvature changes linearly over the first 20 % of each piece (a clothoid-like transition),
    so yaw rate stays continuous for vehicles that follow the curve.
    """
    kappa, prev = [], 0.0
    for length, k in pieces:
        n = max(int(round(length / REF_SPACING)), 1)
        blend = np.clip(np.arange(n) / max(0.2 * n, 1.0), 0.0, 1.0)
        kappa.append(prev + (k - prev) * blend)
        prev = k
    kappa = np.concatenate(kappa)
    heading = start_heading + np.concatenate([[0.0], np.cumsum(kappa) * REF_SPACING])
    mid = 0.5 * (heading[1:] + heading[:-1])
    steps = np.stack([np.cos(mid), np.sin(mid)], -1) * REF_SPACING
    xy = np.asarray(start_xy, float) + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, 0)])
    return RoadRef(xy=xy, s=np.arange(len(xy)) * REF_SPACING, heading=heading)


def ref_from_polyline(points: np.ndarray) -> RoadRef:
    """RoadRef through arbitrary points (P, 2), resampled at REF_SPACING."""
    xy = resample_polyline(np.asarray(points, float), REF_SPACING)
    seg = np.diff(xy, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    h = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    heading = np.concatenate([h, h[-1:]])
    heading[1:-1] = 0.5 * (h[1:] + h[:-1])
    return RoadRef(xy=xy, s=s, heading=heading)


def concat_refs(a: RoadRef, b: RoadRef) -> RoadRef:
    """b appended to a (b should start where a ends)."""
    return ref_from_polyline(np.concatenate([a.xy, b.xy[1:]]))


def lane_on_ref(
    ref: RoadRef,
    lane_id: str,
    s0: float,
    s1: float,
    d: float,
    width: float,
    speed_limit: float | None,
    roadblock: str,
    kind: str = "lane",
) -> Lane:
    """A lane along ref from s0 to s1 at lateral offset d (s1 < s0: driving against the reference)."""
    sign = 1.0 if s1 >= s0 else -1.0
    n = max(int(np.ceil(abs(s1 - s0) / LANE_SPACING)), 1)
    s = np.linspace(s0, s1, n + 1)
    offsets = np.array([d, d + sign * width / 2, d - sign * width / 2])[:, None]  # centre, left, right
    centre, left, right = ref.to_world(np.broadcast_to(s, (3, n + 1)), np.broadcast_to(offsets, (3, n + 1)))
    return Lane(lane_id, centre, left, right, (), (), speed_limit, kind, roadblock)


def lane_from_centerline(
    lane_id: str, centre: np.ndarray, width: float, speed_limit: float | None, roadblock: str, kind: str = "lane"
) -> Lane:
    ref = ref_from_polyline(centre)
    return lane_on_ref(ref, lane_id, 0.0, ref.length, 0.0, width, speed_limit, roadblock, kind)


def link(lanes: dict[str, Lane], pairs: list[tuple[str, str]]) -> dict[str, Lane]:
    """Copy of lanes with successor/predecessor tuples set from (from_id, to_id) pairs."""
    succ: dict[str, list[str]] = {k: [] for k in lanes}
    pred: dict[str, list[str]] = {k: [] for k in lanes}
    for a, b in pairs:
        succ[a].append(b)
        pred[b].append(a)
    return {
        k: Lane(
            ln.id,
            ln.centerline,
            ln.left_boundary,
            ln.right_boundary,
            tuple(succ[k]),
            tuple(pred[k]),
            ln.speed_limit,
            ln.type,
            ln.roadblock,
        )
        for k, ln in lanes.items()
    }


def strip_polygon(ref: RoadRef, s0: float, s1: float, d0: float, d1: float) -> np.ndarray:
    """(P, 2) closed-free ring of the band d0..d1 over s0..s1 (drivable areas, crosswalks)."""
    a = ref.polyline(s0, s1, d0)
    b = ref.polyline(s0, s1, d1)
    return np.concatenate([a, b[::-1]])


def crosswalk_on_ref(ref: RoadRef, cw_id: str, s_c: float, width: float, d0: float, d1: float) -> Crosswalk:
    return Crosswalk(cw_id, strip_polygon(ref, s_c - width / 2, s_c + width / 2, d0, d1))


def bezier(p0, h0: float, p3, h3: float, c0: float, c3: float, n: int = 24) -> np.ndarray:
    """(n + 1, 2) cubic Bezier leaving p0 along h0 and arriving at p3 along h3 (control arms c0, c3 in m)."""
    p0, p3 = np.asarray(p0, float), np.asarray(p3, float)
    p1 = p0 + c0 * np.array([np.cos(h0), np.sin(h0)])
    p2 = p3 - c3 * np.array([np.cos(h3), np.sin(h3)])
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


# --------------------------------------------------------------------------- intersections

ARMS = ("S", "E", "N", "W")  # arm names; an arm's incoming traffic drives towards the centre
ARM_INBOUND_HEADING = {"S": np.pi / 2, "E": np.pi, "N": -np.pi / 2, "W": 0.0}


@dataclass(frozen=True)
class IntersectionSpec:
    half_size: float  # [m] distance from the centre to each arm's stop line
    arm_length: float  # [m] length of each approach/exit lane
    lane_width: float  # [m]
    speed_limit: float  # [m/s] on the arms
    turn_speed_limit: float | None  # [m/s] on connectors (None: inherit, as nuPlan does)


@dataclass(frozen=True)
class Intersection:
    """A 4-arm, one-lane-per-direction intersection centred at the origin.

    lanes: "<arm>_in", "<arm>_out" and connectors "<from>_<to>" (e.g. "S_W" is a left turn from the south).
    Built once per spec (cached; the families sample specs on a grid), so its map polygons are shared.
    """

    lanes: dict[str, Lane]
    crosswalks: tuple[Crosswalk, ...]
    drivable_areas: tuple[DrivableArea, ...]
    stop_lines: tuple[StopLine, ...]
    spec: IntersectionSpec
    map_data: MapData  # the same lanes as a MapData (its cached polygons are reused across scenes)


def _turn(a_from: str, a_to: str) -> str:
    k = (ARMS.index(a_to) - ARMS.index(a_from)) % 4
    return {1: "right", 2: "straight", 3: "left"}.get(k, "uturn")


@lru_cache(maxsize=256)
def build_intersection(spec: IntersectionSpec, crosswalk_width: float | None = None) -> Intersection:
    h, w, L = spec.half_size, spec.lane_width, spec.arm_length
    lanes: dict[str, Lane] = {}
    pairs: list[tuple[str, str]] = []
    ends: dict[str, tuple[np.ndarray, float]] = {}
    starts: dict[str, tuple[np.ndarray, float]] = {}
    for arm in ARMS:
        hin = ARM_INBOUND_HEADING[arm]
        fwd = np.array([np.cos(hin), np.sin(hin)])
        right = np.array([np.sin(hin), -np.cos(hin)])
        # inbound lane on the right half of the arm, ending at the stop line
        end = -h * fwd + right * w / 2
        ref_in = make_ref(end - L * fwd, hin, [(L, 0.0)])
        lanes[f"{arm}_in"] = lane_on_ref(ref_in, f"{arm}_in", 0, L, 0, w, spec.speed_limit, f"{arm}_in")
        ends[arm] = (end, hin)
        start = -h * fwd - right * w / 2
        ref_out = make_ref(start, hin + np.pi, [(L, 0.0)])
        lanes[f"{arm}_out"] = lane_on_ref(ref_out, f"{arm}_out", 0, L, 0, w, spec.speed_limit, f"{arm}_out")
        starts[arm] = (start, hin + np.pi)
    stops = []
    for a in ARMS:
        for b in ARMS:
            turn = _turn(a, b)
            if turn == "uturn":
                continue
            (p0, h0), (p3, h3) = ends[a], starts[b]
            chord = float(np.linalg.norm(p3 - p0))
            arm = chord / 3 if turn == "straight" else 0.5523 * chord / np.sqrt(2)  # circle-like quarter turn
            centre = bezier(p0, h0, p3, h3, arm, arm, n=max(int(chord / 1.0), 8))
            cid = f"{a}_{b}"
            lanes[cid] = lane_from_centerline(cid, centre, w, spec.turn_speed_limit, f"rb_{cid}", "connector")
            pairs += [(f"{a}_in", cid), (cid, f"{b}_out")]
            hin = ARM_INBOUND_HEADING[a]
            right = np.array([np.sin(hin), -np.cos(hin)])
            stops.append(StopLine(f"stop_{cid}", cid, np.stack([p0 - right * w / 2, p0 + right * w / 2])))
    lanes = link(lanes, pairs)
    box = np.array([[-h, -h], [h, -h], [h, h], [-h, h]], float)
    crosswalks = []
    if crosswalk_width:
        for arm in ARMS:
            hin = ARM_INBOUND_HEADING[arm]
            fwd = np.array([np.cos(hin), np.sin(hin)])
            right = np.array([np.sin(hin), -np.cos(hin)])
            c = -(h + 1.0 + crosswalk_width / 2) * fwd
            crosswalks.append(
                Crosswalk(
                    f"cw_{arm}",
                    np.stack(
                        [
                            c - fwd * crosswalk_width / 2 - right * w,
                            c - fwd * crosswalk_width / 2 + right * w,
                            c + fwd * crosswalk_width / 2 + right * w,
                            c + fwd * crosswalk_width / 2 - right * w,
                        ]
                    ),
                )
            )
    areas = (DrivableArea("intersection", box),)
    map_data = MapData(lanes=lanes, crosswalks=tuple(crosswalks), drivable_areas=areas, stop_lines=tuple(stops))
    return Intersection(lanes, tuple(crosswalks), areas, tuple(stops), spec, map_data)


def path_through(lanes: dict[str, Lane], ids: tuple[str, ...]) -> RoadRef:
    """Reference along the centrelines of consecutive lanes ids (each starts where the previous ends)."""
    pts = [lanes[ids[0]].centerline] + [lanes[i].centerline[1:] for i in ids[1:]]
    return ref_from_polyline(np.concatenate(pts))


def crossing_point(a: RoadRef, b: RoadRef) -> tuple[float, float]:
    """Arc lengths (s_a, s_b) where two references come closest (their crossing)."""
    d = np.linalg.norm(a.xy[:, None, :] - b.xy[None, :, :], axis=-1)
    i, j = np.unravel_index(np.argmin(d), d.shape)
    return float(a.s[i]), float(b.s[j])
