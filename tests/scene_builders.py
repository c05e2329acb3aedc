"""Tiny hand-made scenes for unit tests (straight roads, one or two agents)."""

from __future__ import annotations

import numpy as np

from core.datatypes import DT, Agent, AgentType, EgoSpec, Lane, MapData, Scene, Track


def straight_lane(lane_id: str, y: float, x0: float = -100.0, x1: float = 400.0, width: float = 3.6, **kw) -> Lane:
    x = np.linspace(x0, x1, int((x1 - x0) / 5) + 1)
    c = np.stack([x, np.full_like(x, y)], -1)
    return Lane(lane_id, c, c + [0, width / 2], c - [0, width / 2], **kw)


def const_track(x0: float, y0: float, v: float, frames: int, heading: float = 0.0) -> Track:
    t = np.arange(frames) * DT
    xy = np.stack([x0 + v * t * np.cos(heading), y0 + v * t * np.sin(heading)], -1)
    return Track(
        xy,
        np.full(frames, heading),
        np.tile([v * np.cos(heading), v * np.sin(heading)], (frames, 1)),
        np.ones(frames, bool),
    )


def straight_road_scene(
    ego_speed: float = 10.0,
    agents: tuple[tuple[str, float, float, float], ...] = (),
    frames: int = 171,
    speed_limit: float = 15.0,
    name: str = "straight",
) -> Scene:
    """Two lanes along +x (y = 0 and y = 3.6). agents: (id, x, y, speed) with constant velocity.

    The ego's log starts at x = -20 (centre) 2 s before t=0, i.e. at x = -20 + 2 s * ego_speed at t=0.
    """
    lanes = {
        "l0": straight_lane("l0", 0.0, speed_limit=speed_limit, roadblock="rb0"),
        "l1": straight_lane("l1", 3.6, speed_limit=speed_limit, roadblock="rb0"),
    }
    ego = Agent("ego", AgentType.VEHICLE, 5.176, 2.297, const_track(-20.0, 0.0, ego_speed, frames))
    ags = tuple(Agent(i, AgentType.VEHICLE, 4.8, 2.0, const_track(x, y, v, frames)) for i, x, y, v in agents)
    return Scene(
        name=name,
        dt=DT,
        start_frame=20,
        map=MapData(lanes=lanes),
        route=("l0",),
        ego=ego,
        agents=ags,
        ego_spec=EgoSpec(),
        metadata={"name": name, "description": "unit-test road", "source": "test", "license": "MIT"},
    )
