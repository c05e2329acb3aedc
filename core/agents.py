"""Other agents in closed loop: log replay (NR) and reactive IDM agents (R), after nuPlan's idm_agents.

Reactive mode (docs/spec/pdm-and-cls.md §7): vehicles present at the start frame are snapped to the lane
with the closest heading and follow lanes with IDM (delta = 4), extending their path through
successors (never through a red connector, preferring the straightest), stopping behind the ego,
other agents, open-loop objects and red lights. Pedestrians, cyclists and static objects replay
the log (nuPlan drops cyclists in R mode; we replay them, a documented deviation). Agents farther
than 100 m from the ego are removed for good.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely

from .datatypes import DT, AgentType, LightState, MapData, Scene
from .geometry import (
    arc_length,
    box_corners,
    interpolate_polyline,
    project_to_dense_polyline,
    project_to_polyline,
    resample_polyline,
)
from .idm import AGENT_IDM, IDMConfig, idm_accel
from .route import lane_at


@dataclass(frozen=True)
class IDMAgentsConfig:
    idm: IDMConfig = AGENT_IDM
    default_target_speed: float = 10.0  # [m/s] when a lane has no speed limit
    min_path_length: float = 20.0  # [m] keep at least this (+ v_target * headway) of path ahead
    radius: float = 100.0  # [m] agents farther from the ego are removed
    path_spacing: float = 1.0  # [m]
    max_lookahead: float = 80.0  # [m] leader search range
    max_extend_lanes: int = 64  # lanes appended per extension at most: a cycle of tiny lanes cannot loop forever


@dataclass(frozen=True)
class Frame:
    """All scene agents at one frame (A = len(scene.agents), fixed order).

    xy (A, 2), heading (A,), velocity (A, 2), valid (A,).
    """

    xy: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray


def log_frame(scene: Scene, frame: int) -> Frame:
    f = int(np.clip(frame, 0, scene.num_frames - 1))
    n = len(scene.agents)
    if n == 0:
        return Frame(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), np.zeros(0, bool))
    return Frame(
        xy=np.array([a.track.xy[f] for a in scene.agents]),
        heading=np.array([a.track.heading[f] for a in scene.agents]),
        velocity=np.array([a.track.velocity[f] for a in scene.agents]),
        valid=np.array([bool(a.track.valid[f]) and 0 <= frame < scene.num_frames for a in scene.agents]),
    )


def box_extents_on_path(path: np.ndarray, cum: np.ndarray, s_lo: float, s_hi: float, corners: np.ndarray, tree=None):
    """Project boxes (..., 4, 2) onto the part [s_lo, s_hi] of a path (P, 2) with arc lengths cum (P,).

    Returns s_min, s_max, d_min, d_max (...): the boxes' extent along and across the path.
    tree: a cKDTree of the whole path, if the caller keeps one (then the whole path is used).
    """
    shape = corners.shape[:-2]
    if tree is not None:
        if corners.size == 0:
            inf = np.full(shape, np.inf)
            return inf, inf, inf, inf
        ps, pd = project_to_dense_polyline(corners.reshape(-1, 2), path, tree)
        ps, pd = ps.reshape(*shape, 4), pd.reshape(*shape, 4)
        return ps.min(-1), ps.max(-1), pd.min(-1), pd.max(-1)
    lo = max(int(np.searchsorted(cum, s_lo)) - 1, 0)
    hi = min(int(np.searchsorted(cum, s_hi)) + 1, len(path))
    if hi - lo < 2 or corners.size == 0:
        inf = np.full(shape, np.inf)
        return inf, inf, inf, inf
    ps, pd = project_to_dense_polyline(corners.reshape(-1, 2), path[lo:hi])
    ps = ps.reshape(*shape, 4) + cum[lo]
    pd = pd.reshape(*shape, 4)
    return ps.min(-1), ps.max(-1), pd.min(-1), pd.max(-1)


def pick_leader(extents, s: float, length: float, half_width: float, lookahead: float, speeds, headings, own_heading):
    """Nearest box ahead in the corridor: (bumper gap [m], speed along the path [m/s]) or None.

    extents: (s_min, s_max, d_min, d_max) arrays (O,) from ``box_extents_on_path``.
    """
    s_min, s_max, d_min, d_max = extents
    front = s + length / 2.0
    hit = np.flatnonzero((d_min < half_width) & (d_max > -half_width) & (s_max > front) & (s_min < s + lookahead))
    if len(hit) == 0:
        return None
    gaps = np.maximum(s_min[hit] - front, 0.0)
    j = int(np.argmin(gaps))
    o = hit[j]
    return float(gaps[j]), float(speeds[o] * np.cos(headings[o] - own_heading))


def leader_on_path(
    path: np.ndarray,
    s: float,
    length: float,
    half_width: float,
    corners: np.ndarray,
    speeds: np.ndarray,
    headings: np.ndarray,
    own_heading: float,
    lookahead: float,
    cum: np.ndarray | None = None,
) -> tuple[float, float] | None:
    """Nearest obstacle ahead in the corridor of a path: (bumper gap [m], speed along the path [m/s]).

    path (P, 2) at ~1 m spacing; s the agent centre's arc length; corners (O, 4, 2) obstacle boxes,
    speeds (O,), headings (O,). Returns None on a free road.
    """
    if len(corners) == 0:
        return None
    cum = arc_length(path) if cum is None else cum
    ext = box_extents_on_path(path, cum, s - 5.0, s + lookahead, corners)
    return pick_leader(ext, s, length, half_width, lookahead, speeds, headings, own_heading)


@dataclass
class _IDMAgent:
    index: int  # into scene.agents
    lanes: list[str]
    path: np.ndarray  # (P, 2)
    s: float
    v: float
    v_target: float
    length: float
    width: float
    active: bool = True
    dead_end: bool = False  # the path cannot be extended (red light or no successor): its end is a stop
    heading: float = 0.0
    xy: np.ndarray = field(default_factory=lambda: np.zeros(2))


def _straightness(map_data: MapData, lane_id: str) -> float:
    c = map_data.lanes[lane_id].centerline
    d0, d1 = c[1] - c[0], c[-1] - c[-2]
    return abs(np.angle(np.exp(1j * (np.arctan2(d1[1], d1[0]) - np.arctan2(d0[1], d0[0])))))


class IDMAgents:
    """Reactive agents for one scene; ``frame`` gives the current states, ``step`` advances one tick."""

    def __init__(self, scene: Scene, cfg: IDMAgentsConfig = IDMAgentsConfig()):
        self.scene = scene
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        scene, cfg = self.scene, self.cfg
        self.tick = 0
        f0 = scene.start_frame
        self._log0 = log_frame(scene, f0)
        self.agents: list[_IDMAgent] = []
        self.removed = np.zeros(len(scene.agents), bool)
        ego_corners = box_corners(
            scene.ego.track.xy[f0], scene.ego.track.heading[f0], scene.ego_spec.length, scene.ego_spec.width
        )

        occupied = [shapely.Polygon(ego_corners)]
        for i, a in enumerate(scene.agents):
            if a.type is not AgentType.VEHICLE:
                continue
            if not a.track.valid[f0]:
                self.removed[i] = True  # only vehicles present at the start become IDM agents
                continue
            lane = lane_at(scene.map, a.track.xy[f0], a.track.heading[f0])
            if lane is None:
                self.removed[i] = True
                continue
            lanes = [lane]
            path = resample_polyline(scene.map.lanes[lane].centerline, cfg.path_spacing)
            s0 = float(project_to_polyline(a.track.xy[f0][None], path)[0][0])
            pose = interpolate_polyline(path, s0)
            box = shapely.Polygon(box_corners(pose[:2], pose[2], a.length, a.width))
            if any(box.intersects(o) for o in occupied):
                self.removed[i] = True  # a snapped box that overlaps is dropped, as nuPlan does
                continue
            occupied.append(box)
            limit = scene.map.lanes[lane].speed_limit
            agent = _IDMAgent(
                index=i,
                lanes=lanes,
                path=path,
                s=s0,
                v=float(a.track.speed[f0]),
                v_target=limit if limit else cfg.default_target_speed,
                length=a.length,
                width=a.width,
                heading=float(pose[2]),
                xy=pose[:2].copy(),
            )
            self._extend(agent, scene.light_states(f0))
            self.agents.append(agent)
        self._is_idm = np.zeros(len(scene.agents), bool)
        for ag in self.agents:
            self._is_idm[ag.index] = True

    def _extend(self, agent: _IDMAgent, lights: dict[str, LightState]) -> None:
        need = agent.s + self.cfg.min_path_length + agent.v_target * self.cfg.idm.headway
        lanes = self.scene.map.lanes
        agent.dead_end = False
        for _ in range(self.cfg.max_extend_lanes):
            if arc_length(agent.path)[-1] >= need:
                break
            succ = list(lanes[agent.lanes[-1]].successors)
            ok = [x for x in succ if lights.get(x, LightState.UNKNOWN) is not LightState.RED]
            if not ok:
                agent.dead_end = True
                break
            nxt = min(ok, key=lambda x: _straightness(self.scene.map, x))
            pts = resample_polyline(lanes[nxt].centerline, self.cfg.path_spacing)
            agent.path = np.concatenate([agent.path, pts[1:] if np.linalg.norm(pts[0] - agent.path[-1]) < 0.5 else pts])
            agent.lanes.append(nxt)

    def frame(self) -> Frame:
        """Current states of all scene agents (IDM agents simulated, the rest replayed)."""
        log = log_frame(self.scene, self.scene.start_frame + self.tick)
        xy, heading, vel = log.xy.copy(), log.heading.copy(), log.velocity.copy()
        valid = log.valid.copy()
        valid[self._is_idm] = False
        for ag in self.agents:
            if ag.active:
                xy[ag.index], heading[ag.index] = ag.xy, ag.heading
                vel[ag.index] = ag.v * np.array([np.cos(ag.heading), np.sin(ag.heading)])
                valid[ag.index] = True
        valid &= ~self.removed
        return Frame(xy, heading, vel, valid)

    def _red_stops(self, agent: _IDMAgent, lights: dict[str, LightState]) -> float | None:
        """Arc length of the first red connector's entry ahead of the agent, if any."""
        start = 0.0
        for lane_id in agent.lanes:
            n = arc_length(self.scene.map.lanes[lane_id].centerline)[-1]
            if lights.get(lane_id) is LightState.RED and start > agent.s + agent.length / 2.0 - 0.5:
                return start
            start += n
        return None

    def step(self, ego_center: np.ndarray, ego_heading: float, ego_speed: float) -> None:
        """Advance every IDM agent by DT, reacting to the ego's current box (the ego at tick t)."""
        scene, cfg = self.scene, self.cfg
        frame = self.frame()
        lights = scene.light_states(scene.start_frame + self.tick)
        sizes = np.array([[a.length, a.width] for a in scene.agents]).reshape(-1, 2)
        idx = np.flatnonzero(frame.valid)
        corners = np.concatenate(
            [
                box_corners(ego_center, ego_heading, scene.ego_spec.length, scene.ego_spec.width)[None],
                box_corners(frame.xy[idx], frame.heading[idx], sizes[idx, 0], sizes[idx, 1]),
            ]
        )
        speeds = np.r_[ego_speed, np.hypot(frame.velocity[idx, 0], frame.velocity[idx, 1])]
        headings = np.r_[ego_heading, frame.heading[idx]]
        owner = np.r_[-1, idx]
        centers = corners.mean(1)
        accels = {}
        for ag in self.agents:
            if not ag.active:
                continue
            lookahead = min(cfg.min_path_length + ag.v * cfg.idm.headway + 30.0, cfg.max_lookahead)
            near = (owner != ag.index) & (np.linalg.norm(centers - ag.xy, axis=1) < lookahead + 10.0)
            lead = leader_on_path(
                ag.path,
                ag.s,
                ag.length,
                ag.width / 2.0,
                corners[near],
                speeds[near],
                headings[near],
                ag.heading,
                lookahead,
            )
            stop = self._red_stops(ag, lights)
            if ag.dead_end:
                end = float(arc_length(ag.path)[-1])
                stop = end if stop is None else min(stop, end)
            gap, v_lead = lead if lead is not None else (arc_length(ag.path)[-1] - ag.s - ag.length / 2.0, 0.0)
            if lead is None and stop is None:
                gap, v_lead = 1e3, ag.v_target  # free road
            if stop is not None and stop - (ag.s + ag.length / 2.0) < gap:
                gap, v_lead = max(stop - (ag.s + ag.length / 2.0), 0.0), 0.0
            accels[ag.index] = float(idm_accel(ag.v, ag.v_target, gap, v_lead, cfg.idm))
        for ag in self.agents:
            if not ag.active:
                continue
            ag.s += DT * ag.v
            ag.v = max(0.0, ag.v + DT * accels[ag.index])
            self._extend(ag, lights)
            pose = interpolate_polyline(ag.path, ag.s)
            ag.xy, ag.heading = pose[:2], float(pose[2])
            if np.linalg.norm(ag.xy - ego_center) > cfg.radius:
                ag.active = False
                self.removed[ag.index] = True
        self.tick += 1
