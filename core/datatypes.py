"""Shared data types and the shape legend of the whole project.

Shape legend (used in every docstring and shape comment):
    B  batch of samples            A  agents (ego is index 0 in model tensors)
    F  frames of a logged scene    H  history frames (21 = 2 s + now)
    T  future frames (80 = 8 s)    D  state features
    L  lanes                       P  points per polyline
    K  anchors                     N  branches per anchor
    S  denoising steps

Units: metres, seconds, radians, m/s. Time base: 10 Hz (``DT``).
Frames: scenario files and ``Scene`` are in a world frame; model tensors are ego-centric at t=0.
Poses of agents (and of the ego in a ``Scene``) are box centres; the simulated ego state
(``StateIndex``) is the rear axle, as in nuPlan.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import shapely

DT = 0.1  # [s] simulation and model time step
HISTORY_FRAMES = 21  # H: 2 s of history plus the current frame
FUTURE_FRAMES = 80  # T: 8 s planning horizon at 10 Hz
SIM_TICKS = 150  # 15 s closed loop


class AgentType(str, enum.Enum):
    VEHICLE = "vehicle"
    PEDESTRIAN = "pedestrian"
    CYCLIST = "cyclist"
    STATIC = "static"

    @property
    def index(self) -> int:
        return list(AgentType).index(self)

    @property
    def is_dynamic(self) -> bool:
        return self is not AgentType.STATIC


class LightState(str, enum.Enum):
    GREEN = "green"
    YELLOW = "yellow"
    RED = "red"
    UNKNOWN = "unknown"


class StateIndex(enum.IntEnum):
    """Columns of the simulated ego state (rear axle; accelerations in the body frame)."""

    X = 0
    Y = 1
    HEADING = 2
    VX = 3
    VY = 4
    AX = 5
    AY = 6
    STEERING = 7
    STEERING_RATE = 8
    YAW_RATE = 9
    YAW_ACCEL = 10


STATE_DIM = len(StateIndex)


@dataclass(frozen=True)
class EgoSpec:
    """Ego vehicle geometry; defaults are nuPlan's Chrysler Pacifica."""

    length: float = 5.176  # [m]
    width: float = 2.297  # [m]
    rear_axle_to_center: float = 1.461  # [m] rear axle -> box centre along the heading
    wheelbase: float = 3.089  # [m]


@dataclass(frozen=True)
class Track:
    """Motion of one object at 10 Hz in the world frame (box centre).

    xy (F, 2) [m], heading (F,) [rad], velocity (F, 2) [m/s, world frame], valid (F,) bool.
    Values at invalid frames carry no meaning.
    """

    xy: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray

    @property
    def num_frames(self) -> int:
        return len(self.heading)

    @property
    def speed(self) -> np.ndarray:
        """(F,) [m/s]"""
        return np.hypot(self.velocity[:, 0], self.velocity[:, 1])


@dataclass(frozen=True)
class Agent:
    id: str
    type: AgentType
    length: float  # [m]
    width: float  # [m]
    track: Track


@dataclass(frozen=True)
class Lane:
    """A lane or lane connector (connectors cross intersections).

    centerline, left_boundary, right_boundary: (P, 2) [m] in driving direction.
    """

    id: str
    centerline: np.ndarray
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    successors: tuple[str, ...] = ()
    predecessors: tuple[str, ...] = ()
    speed_limit: float | None = None  # [m/s]
    type: str = "lane"  # "lane" | "connector"
    roadblock: str | None = None  # lanes side by side in one road share a roadblock

    @property
    def is_connector(self) -> bool:
        return self.type == "connector"

    @cached_property
    def polygon(self):
        """shapely Polygon between the two boundaries."""
        ring = np.concatenate([self.left_boundary, self.right_boundary[::-1]])
        poly = shapely.Polygon(ring)
        return poly if poly.is_valid else poly.buffer(0)

    @cached_property
    def centerline_geom(self):
        return shapely.LineString(self.centerline)


@dataclass(frozen=True)
class Crosswalk:
    id: str
    polygon: np.ndarray  # (P, 2) [m]


@dataclass(frozen=True)
class DrivableArea:
    id: str
    polygon: np.ndarray  # (P, 2) [m]


@dataclass(frozen=True)
class StopLine:
    id: str
    lane_id: str  # the lane (usually a connector) it guards
    points: np.ndarray  # (P, 2) [m]


@dataclass(frozen=True)
class MapData:
    lanes: dict[str, Lane]
    crosswalks: tuple[Crosswalk, ...] = ()
    drivable_areas: tuple[DrivableArea, ...] = ()
    stop_lines: tuple[StopLine, ...] = ()

    @cached_property
    def drivable_polygons(self) -> list:
        """Every lane polygon plus every extra drivable-area polygon (shapely)."""
        polys = [lane.polygon for lane in self.lanes.values()]
        polys += [shapely.Polygon(d.polygon).buffer(0) for d in self.drivable_areas]
        return polys

    @cached_property
    def drivable_union(self):
        return shapely.union_all(self.drivable_polygons)

    @cached_property
    def lane_ids(self) -> tuple[str, ...]:
        return tuple(self.lanes)

    @cached_property
    def lane_tree(self):
        """STRtree over lane polygons, indices follow ``lane_ids``."""
        return shapely.STRtree([self.lanes[i].polygon for i in self.lane_ids])


@dataclass(frozen=True)
class Scene:
    """One scenario: map, lights, route and logged tracks on a common 10 Hz frame grid.

    Frame ``start_frame`` is simulation time 0; frames before it are history.
    traffic_lights maps a lane id to its light state per frame (F,).
    """

    name: str
    dt: float
    start_frame: int
    map: MapData
    route: tuple[str, ...]
    ego: Agent
    agents: tuple[Agent, ...]
    traffic_lights: dict[str, tuple[LightState, ...]] = field(default_factory=dict)
    ego_spec: EgoSpec = EgoSpec()
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return self.ego.track.num_frames

    @property
    def num_ticks(self) -> int:
        """Closed-loop ticks the log supports (150 for a full 15 s scene)."""
        return min(SIM_TICKS, self.num_frames - 1 - self.start_frame)

    def light_states(self, frame: int) -> dict[str, LightState]:
        frame = min(max(frame, 0), self.num_frames - 1)
        return {lane: states[frame] for lane, states in self.traffic_lights.items()}

    @cached_property
    def agent_index(self) -> dict[str, int]:
        return {a.id: i for i, a in enumerate(self.agents)}


@dataclass(frozen=True)
class AgentsHistory:
    """Other agents over the planner's history window (world frame, box centres).

    ids (A,), types (A,), sizes (A, 2) [length, width] in m,
    xy (H, A, 2), heading (H, A), velocity (H, A, 2), valid (H, A); the last frame is now.
    """

    ids: tuple[str, ...]
    types: tuple[AgentType, ...]
    sizes: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray

    @property
    def num_agents(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class Observation:
    """What a planner sees at one tick.

    ego_history (H, STATE_DIM): simulated rear-axle states, the last row is now.
    """

    tick: int
    time_s: float
    ego_history: np.ndarray
    agents: AgentsHistory
    traffic_lights: dict[str, LightState]
    map: MapData
    route: tuple[str, ...]
    ego_spec: EgoSpec

    @property
    def ego_state(self) -> np.ndarray:
        """(STATE_DIM,) the current rear-axle state."""
        return self.ego_history[-1]


@dataclass(frozen=True)
class PlanResult:
    """A planner's output: rear-axle poses (T + 1, 3) [x, y, heading] at DT from now.

    info carries whatever the planner wants to report to observers (scores, reasons, ...).
    """

    trajectory: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)
    emergency_brake: bool = False
    reason: str = ""


@dataclass(frozen=True)
class SimLog:
    """A recorded closed-loop run: frames 0..n at DT, frame 0 is the initial state (scene.start_frame).

    ego_states (n + 1, STATE_DIM) simulated rear-axle states; agents: what the ego observed at each frame
    (log replay in NR, IDM agents in R) as an AgentsHistory over the n + 1 frames; plans: the planner's
    trajectory (T + 1, 3) at each of the n ticks; lights: light states per frame.
    """

    scene: Scene
    mode: str  # "nr" | "r"
    planner: str
    ego_states: np.ndarray
    agents: AgentsHistory
    plans: tuple[np.ndarray, ...]
    lights: tuple[dict[str, LightState], ...]
    tick_wall_s: np.ndarray  # (n,) planner wall time per tick [s]

    @property
    def num_ticks(self) -> int:
        return len(self.plans)

    @property
    def expert_frames(self) -> slice:
        """Frames of the scene's logged tracks covered by this run."""
        return slice(self.scene.start_frame, self.scene.start_frame + len(self.ego_states))
