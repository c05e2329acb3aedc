"""Pieces shared by the family builders: multi-lane roads, agent sizes, routes, the output record."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import shapely

from ..datatypes import Agent, AgentType, Crosswalk, DrivableArea, EgoSpec, Lane, LightState, MapData, StopLine, Track
from ..route import extend_lanes
from .motion import track_on_ref
from .roads import RoadRef, lane_on_ref, link, strip_polygon

START_FRAME = 20  # 2 s of history
FULL_LOG_FRAMES = 171  # 2 s history + now + 15 s
EGO = EgoSpec()
GENERATOR_VERSION = "families-2"
LICENSE = "MIT (procedurally generated)"
MISSION_REACH = 400.0  # [m] a procedural route goes on this far past the lanes the expert reaches

Chooser = Callable[[float], str]  # p(first outcome) -> the outcome to build


@dataclass(frozen=True)
class SizeConfig:
    car_length: tuple[float, float] = (4.2, 5.2)  # [m] uniform range
    car_width: tuple[float, float] = (1.75, 2.05)  # [m]
    truck_length: tuple[float, float] = (7.5, 10.0)  # [m]
    truck_width: tuple[float, float] = (2.4, 2.55)  # [m]
    pedestrian_size: tuple[float, float] = (0.5, 0.7)  # [m] length = width
    cyclist_length: float = 1.8  # [m]
    cyclist_width: float = 0.7  # [m]


SIZES = SizeConfig()


def vehicle_size(rng: np.random.Generator, truck_p: float = 0.0) -> tuple[float, float]:
    if rng.random() < truck_p:
        return float(rng.uniform(*SIZES.truck_length)), float(rng.uniform(*SIZES.truck_width))
    return float(rng.uniform(*SIZES.car_length)), float(rng.uniform(*SIZES.car_width))


@dataclass
class FamilyOutput:
    """What a family builder returns; ``generate_scene`` turns it into a Scene."""

    lanes: dict[str, Lane]
    ego: Track
    agents: list[Agent]
    route_hint: tuple[str, ...]  # lanes the ego may use, in driving order (route is read off the track)
    description: str
    crosswalks: tuple[Crosswalk, ...] = ()
    drivable_areas: tuple[DrivableArea, ...] = ()
    stop_lines: tuple[StopLine, ...] = ()
    lights: dict[str, tuple[LightState, ...]] = field(default_factory=dict)
    decisions: list[dict] = field(default_factory=list)
    params: dict = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)  # family-specific failures (e.g. merge not completed)
    # the other outcomes' (ego track, agents, problems): a parameter set is kept only if every outcome's
    # expert is valid, otherwise rejection would skew the outcome frequencies away from the probabilities
    alternatives: dict[str, tuple[Track, list[Agent], list[str]]] = field(default_factory=dict)
    map_data: MapData | None = None  # a prebuilt (cached) map; else built from the fields above


@dataclass(frozen=True)
class Road:
    """Lanes along one reference: same-direction lanes at d = i * width (0 = rightmost), oncoming
    lanes further left; the road is cut into segments (roadblocks) named A, B, C, ...

    ids[seg][i] is the lane id of lane i in segment seg (oncoming lanes have negative i: -1, -2 ...).
    """

    ref: RoadRef
    lanes: dict[str, Lane]
    width: float
    bounds: tuple[tuple[float, float], ...]
    n_lanes: int
    n_oncoming: int

    def lane_id(self, seg: int, i: int) -> str:
        return f"{'ABCDEFGH'[seg]}{i}" if i >= 0 else f"{'ABCDEFGH'[seg]}o{-i - 1}"

    def offset(self, i: int) -> float:
        """Lateral offset [m] of lane i's centre (oncoming i = -1 is the first lane left of the ego side)."""
        return i * self.width if i >= 0 else (self.n_lanes - 1 - i) * self.width

    def lane_chain(self, i: int = 0) -> tuple[str, ...]:
        """Lane i of every segment, in driving order (a route that keeps to one lane)."""
        return tuple(self.lane_id(k, i) for k in range(len(self.bounds)))

    def seg_of(self, s: float) -> int:
        for k, (_, s1) in enumerate(self.bounds):
            if s < s1:
                return k
        return len(self.bounds) - 1


def build_road(
    ref: RoadRef,
    n_lanes: int,
    width: float,
    seg_lengths: list[float],
    speed_limit: float,
    n_oncoming: int = 0,
    prefix: str = "",
) -> Road:
    lanes: dict[str, Lane] = {}
    pairs = []
    bounds = []
    s = 0.0
    road = Road(ref, {}, width, (), n_lanes, n_oncoming)
    for k, length in enumerate(seg_lengths):
        s0, s1 = s, s + length
        bounds.append((s0, s1))
        rb = f"{prefix}rb{'ABCDEFGH'[k]}"
        for i in range(n_lanes):
            lid = prefix + road.lane_id(k, i)
            lanes[lid] = lane_on_ref(ref, lid, s0, s1, road.offset(i), width, speed_limit, rb)
            if k:
                pairs.append((prefix + road.lane_id(k - 1, i), lid))
        for i in range(1, n_oncoming + 1):
            lid = prefix + road.lane_id(k, -i)
            lanes[lid] = lane_on_ref(ref, lid, s1, s0, road.offset(-i), width, speed_limit, rb + "o")
            if k:
                pairs.append((lid, prefix + road.lane_id(k - 1, -i)))
        s = s1
    return Road(ref, link(lanes, pairs), width, tuple(bounds), n_lanes, n_oncoming)


def sidewalk_strip(road: Road, side: int, gap: float, width: float) -> np.ndarray:
    """(P, 2) polygon of a band beside the road (side -1 right, +1 left) starting ``gap`` m from the edge."""
    right_edge = -road.width / 2
    left_edge = road.offset(-road.n_oncoming) + road.width / 2 if road.n_oncoming else (road.n_lanes - 0.5) * road.width
    if side < 0:
        d0, d1 = right_edge - gap - width, right_edge - gap
    else:
        d0, d1 = left_edge + gap, left_edge + gap + width
    return strip_polygon(road.ref, 0.0, road.ref.length, d0, d1)


def route_from_track(lanes: dict[str, Lane], xy: np.ndarray, hint: tuple[str, ...]) -> tuple[str, ...]:
    """Lanes the centre track xy (F, 2) passes through, in order; prefers successors, then same-roadblock
    neighbours, then hinted lanes, so that the route is a connected chain."""
    ids = list(lanes)
    tree = shapely.STRtree([lanes[i].polygon for i in ids])
    pts = shapely.points(xy)
    q_pt, q_ln = tree.query(pts, predicate="within")
    cands: list[list[str]] = [[] for _ in range(len(pts))]
    for p, li in zip(q_pt, q_ln):
        cands[p].append(ids[li])
    rank = {lid: r for r, lid in enumerate(hint)}
    route: list[str] = []
    for c in cands:
        if not c:
            continue
        if route and route[-1] in c:
            continue
        if not route:
            route.append(min(c, key=lambda x: rank.get(x, 1_000)))
            continue
        cur = lanes[route[-1]]
        succ = [x for x in c if x in cur.successors]
        side = [x for x in c if lanes[x].roadblock == cur.roadblock and x != cur.id]
        pick = min(succ or side or c, key=lambda x: rank.get(x, 1_000))
        if not succ and not side:
            # changed lanes across a roadblock boundary: bridge through the successor beside the target
            # or the neighbour whose successor it is, so the route stays a connected chain
            rb = lanes[pick].roadblock
            bridge = [s for s in cur.successors if lanes[s].roadblock == rb] + [
                n for n in lanes if lanes[n].roadblock == cur.roadblock and n != cur.id and pick in lanes[n].successors
            ]
            if bridge:
                route.append(bridge[0])
        route.append(pick)
    return tuple(route) if route else hint[:1]


def mission_route(out: FamilyOutput, outcomes: tuple[str, ...]) -> tuple[str, ...]:
    """The scene's route, the same whichever outcome its decision took.

    Read off the ego track of the family's first outcome (the built one or its alternative) and
    continued MISSION_REACH metres beyond the track's end. Reading it off the logged track instead leaked the outcome into
    the t = 0 observation (a yielding ego's route ended sooner; a lane change's route showed where
    the ego would merge), which the generator learned to exploit.
    """
    track = out.ego
    if outcomes and outcomes[0] in out.alternatives:
        track = out.alternatives[outcomes[0]][0]
    rank = {lid: r for r, lid in enumerate(out.route_hint)}
    route = route_from_track(out.lanes, track.xy, out.route_hint)
    # on through successors (hinted lanes first, then by id), like a navigation route past the log's end
    return tuple(extend_lanes(out.lanes, route, MISSION_REACH, prefer=lambda x: (rank.get(x, 1_000), x)))


def make_map(out: FamilyOutput) -> MapData:
    if out.map_data is not None:
        return out.map_data
    return MapData(
        lanes=out.lanes, crosswalks=out.crosswalks, drivable_areas=out.drivable_areas, stop_lines=out.stop_lines
    )


def agent(agent_id: str, kind: AgentType, size: tuple[float, float], track: Track) -> Agent:
    return Agent(agent_id, kind, round(size[0], 2), round(size[1], 2), track)


def r3(x) -> float:
    return round(float(x), 3)


def truncate(agents: list[Agent], num_frames: int) -> tuple[Agent, ...]:
    """The agents' first num_frames frames (for a causal pre-run of the expert up to the start frame)."""
    return tuple(
        Agent(
            a.id,
            a.type,
            a.length,
            a.width,
            Track(
                a.track.xy[:num_frames],
                a.track.heading[:num_frames],
                a.track.velocity[:num_frames],
                a.track.valid[:num_frames],
            ),
        )
        for a in agents
    )


def speed_at(track: Track, frame: int) -> float:
    return float(np.hypot(*track.velocity[frame]))


def lane_vehicles(
    rng: np.random.Generator,
    ref: RoadRef,
    prefix: str,
    n: int,
    d: float,
    s_centre: float,
    spread: tuple[float, float],
    speed: tuple[float, float],
    num_frames: int,
    direction: int = 1,
    spacing: float = 35.0,
) -> list[Agent]:
    """n constant-speed vehicles on the lane at offset d, spaced >= ``spacing`` m apart at the start frame."""
    out = []
    t = (np.arange(num_frames) - START_FRAME) * 0.1
    s = s_centre + rng.uniform(*spread)
    for j in range(n):
        size = vehicle_size(rng, 0.15)
        v = float(rng.uniform(*speed))
        out.append(
            agent(
                f"{prefix}{j}",
                AgentType.VEHICLE,
                size,
                track_on_ref(ref, s + direction * v * t, np.full(num_frames, d), direction),
            )
        )
        s += direction * (spacing + rng.uniform(0, 25))
    return out


def sidewalk_pedestrians(
    rng: np.random.Generator, ref: RoadRef, n: int, d: float, s_centre: float, num_frames: int, prefix: str = "ped"
) -> list[Agent]:
    """n pedestrians walking along the sidewalk at offset d, either way."""
    out = []
    t = (np.arange(num_frames) - START_FRAME) * 0.1
    for j in range(n):
        direction = int(rng.choice([-1, 1]))
        v = float(rng.uniform(0.9, 1.5))
        s = float(s_centre + rng.uniform(-40, 120))
        sz = float(rng.uniform(*SIZES.pedestrian_size))
        out.append(
            agent(
                f"{prefix}{j}",
                AgentType.PEDESTRIAN,
                (sz, sz),
                track_on_ref(ref, s + direction * v * t, np.full(num_frames, d), direction),
            )
        )
    return out


def shoulder_cyclists(
    rng: np.random.Generator, ref: RoadRef, n: int, d: float, s_centre: float, num_frames: int
) -> list[Agent]:
    """n cyclists riding along the road edge at offset d (left positive), 3.5-6 m/s."""
    out = []
    t = (np.arange(num_frames) - START_FRAME) * 0.1
    for j in range(n):
        v = float(rng.uniform(3.5, 6.0))
        s = float(s_centre + rng.uniform(20, 120))
        size = (SIZES.cyclist_length, SIZES.cyclist_width)
        out.append(agent(f"cyclist{j}", AgentType.CYCLIST, size, track_on_ref(ref, s + v * t, np.full(num_frames, d))))
    return out
