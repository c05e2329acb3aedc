"""Tiny hand-made maps and observations for the scorer, metrics and PDM-Closed tests and benches."""

from __future__ import annotations

import numpy as np

from core.datatypes import (
    DT,
    HISTORY_FRAMES,
    STATE_DIM,
    AgentsHistory,
    AgentType,
    EgoSpec,
    Lane,
    LightState,
    MapData,
    Observation,
    StateIndex,
)

LANE_WIDTH = 3.5  # [m]


def straight_lane(lane_id: str, y: float, x0: float, x1: float, speed_limit: float | None = 15.0, **kw) -> Lane:
    """A straight lane along +x (or -x if x1 < x0) centred at y, LANE_WIDTH wide."""
    xs = np.linspace(x0, x1, 11)
    sign = 1.0 if x1 > x0 else -1.0
    c = np.stack([xs, np.full_like(xs, y)], -1)
    left = c + [0.0, sign * LANE_WIDTH / 2]
    right = c - [0.0, sign * LANE_WIDTH / 2]
    return Lane(lane_id, c, left, right, speed_limit=speed_limit, **kw)


def two_lane_road(length: float = 300.0, opposite: bool = False, speed_limit: float = 15.0) -> MapData:
    """Lanes 'r0' (y = 0) and 'r1' (y = 3.5) along +x from x = -50 in one roadblock 'rb'.

    opposite=True makes 'r1' an oncoming lane (along -x, its own roadblock 'rb_back').
    """
    r0 = straight_lane("r0", 0.0, -50.0, length, speed_limit, roadblock="rb")
    if opposite:
        r1 = straight_lane("r1", LANE_WIDTH, length, -50.0, speed_limit, roadblock="rb_back")
    else:
        r1 = straight_lane("r1", LANE_WIDTH, -50.0, length, speed_limit, roadblock="rb")
    return MapData(lanes={"r0": r0, "r1": r1})


def ego_state(x: float = 0.0, y: float = 0.0, heading: float = 0.0, v: float = 0.0) -> np.ndarray:
    s = np.zeros(STATE_DIM)
    s[StateIndex.X], s[StateIndex.Y], s[StateIndex.HEADING], s[StateIndex.VX] = x, y, heading, v
    return s


def straight_states(x0: float, v: np.ndarray, y: float = 0.0, heading: float = 0.0) -> np.ndarray:
    """Rear-axle states (F, STATE_DIM) along heading with speed profile v (F,) [m/s]; ax from differences."""
    v = np.asarray(v, float)
    s = np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    out = np.zeros((len(v), STATE_DIM))
    out[:, StateIndex.X] = x0 + s * np.cos(heading)
    out[:, StateIndex.Y] = y + s * np.sin(heading)
    out[:, StateIndex.HEADING] = heading
    out[:, StateIndex.VX] = v
    out[:, StateIndex.AX] = np.gradient(v, DT)
    return out


def observation(
    map: MapData,
    ego: np.ndarray,
    agents: list[tuple[str, AgentType, float, float, float, float]] = (),
    route: tuple[str, ...] = ("r0", "r1"),
    lights: dict[str, LightState] | None = None,
    size: tuple[float, float] = (4.5, 2.0),
) -> Observation:
    """Observation at now with a static ego history; agents as (id, type, x, y, heading, speed) box centres."""
    n = len(agents)
    h = HISTORY_FRAMES
    xy = np.zeros((h, n, 2))
    heading = np.zeros((h, n))
    vel = np.zeros((h, n, 2))
    for j, (_, _, x, y, psi, v) in enumerate(agents):
        back = (np.arange(h) - (h - 1)) * DT * v
        xy[:, j] = np.stack([x + back * np.cos(psi), y + back * np.sin(psi)], -1)
        heading[:, j] = psi
        vel[:, j] = [v * np.cos(psi), v * np.sin(psi)]
    hist = AgentsHistory(
        ids=tuple(a[0] for a in agents),
        types=tuple(a[1] for a in agents),
        sizes=np.tile(np.array(size, float), (n, 1)),
        xy=xy,
        heading=heading,
        velocity=vel,
        valid=np.ones((h, n), bool),
    )
    return Observation(
        tick=0,
        time_s=0.0,
        ego_history=np.tile(ego, (h, 1)),
        agents=hist,
        traffic_lights=lights or {},
        map=map,
        route=route,
        ego_spec=EgoSpec(),
    )


def centerline(y: float = 0.0, x0: float = -50.0, x1: float = 300.0) -> np.ndarray:
    return np.array([[x0, y], [x1, y]])
