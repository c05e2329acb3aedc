"""Stops the source does not record, read from the logged ego: a red light where the human waited at a junction.

AV2 and nuScenes (through ScenarioNet) carry no light states and no stop lines, so every junction looks
passable: a planner that does not know the light drives on where the human waited, into the cross
traffic the log then replays (scene-0757: hit at tick 126 while the recorded ego waits 11.6 s at the
line; scene-0553: the ego waits all 20 s at a crosswalk). What the log does show is the wait: the logged
ego stands (speed < ``wait_speed`` for ``wait_s`` or more) with its front at the entry of a route
connector. That connector is then RED from the log's start (or the previous wait's end) until the ego
moves on, and has no light otherwise. Whether it was a light, a stop sign or a yield is unknown; a
planner sees the same signal the human obeyed, at the moment the human obeyed it. A wait elsewhere
(queueing mid-lane, standing inside the junction) infers nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from ..datatypes import Agent, LightState, MapData
from ..geometry import polyline_headings


@dataclass(frozen=True)
class StopConfig:
    wait_speed: float = 0.3  # [m/s] the logged ego counts as standing below this
    wait_s: float = 1.0  # [s] a stand at least this long is a wait
    reach_before_m: float = 6.0  # [m] the ego's front stands at most this far before the connector's entry
    reach_inside_m: float = 2.5  # [m] ... or at most this far past it (stop lines sit a little inside)
    lateral_m: float = 2.5  # [m] and at most this far beside the connector's entry


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def _connector_ahead(map_data: MapData, route: tuple[str, ...], front: np.ndarray, centre, cfg: StopConfig):
    """First route connector whose entry lies just ahead of (or just behind) the ego's front, or None."""
    for lane_id in route:
        lane = map_data.lanes[lane_id]
        if not lane.is_connector or shapely.contains_xy(lane.polygon, *centre):
            continue  # standing inside a junction is not waiting at its entry
        h = polyline_headings(lane.centerline)[0]
        d = front - lane.centerline[0]
        along = d[0] * np.cos(h) + d[1] * np.sin(h)
        beside = -d[0] * np.sin(h) + d[1] * np.cos(h)
        if -cfg.reach_before_m <= along <= cfg.reach_inside_m and abs(beside) <= cfg.lateral_m:
            return lane_id
    return None


def infer_stops(
    map_data: MapData, route: tuple[str, ...], ego: Agent, start: int, dt: float, cfg: StopConfig = StopConfig()
) -> tuple[dict[str, tuple[LightState, ...]], list[dict]]:
    """(traffic_lights {connector: state per frame}, [{"lane", "first_frame", "last_frame"}]) of the waits of
    the logged ego (frames first..last stand, inclusive) at a route connector's entry that reach the simulated
    frames (>= start). The connector is RED up to last_frame and GREEN after."""
    tr = ego.track
    n = tr.num_frames
    lights: dict[str, list[LightState]] = {}
    found = []
    red_from: dict[str, int] = {}
    for a, b in _runs(tr.speed < cfg.wait_speed):
        if b - a < round(cfg.wait_s / dt) or b <= start:
            continue
        h = tr.heading[a]
        front = tr.xy[a] + 0.5 * ego.length * np.array([np.cos(h), np.sin(h)])
        lane = _connector_ahead(map_data, route, front, tr.xy[a], cfg)
        if lane is None:
            continue
        states = lights.setdefault(lane, [LightState.GREEN] * n)
        lo = red_from.get(lane, 0)
        states[lo:b] = [LightState.RED] * (b - lo)
        red_from[lane] = b
        found.append({"lane": lane, "first_frame": int(a), "last_frame": int(b - 1)})
    return {k: tuple(v) for k, v in lights.items()}, found
