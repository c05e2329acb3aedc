"""The only reader and writer of scenario JSON files (format: ``scenarios/FORMAT.md``).

``load_scene(path)`` validates everything it reads and raises ``ScenarioError`` with one line
``<file>: <field path>: <reason>`` on the first problem; the CLI prints that line and exits 2.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .datatypes import (
    DT,
    HISTORY_FRAMES,
    Agent,
    AgentType,
    Crosswalk,
    DrivableArea,
    EgoSpec,
    Lane,
    LightState,
    MapData,
    Scene,
    StopLine,
    Track,
)

FORMAT_VERSION = 1
MIN_FUTURE_FRAMES = 10  # a log must support at least 1 s of closed loop


class ScenarioError(ValueError):
    """A scenario file is unreadable or invalid; str(err) is one line naming file and field."""


class _Reader:
    """Typed access to a JSON tree that reports the field path on every error."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, path: str, reason: str):
        raise ScenarioError(f"{self.source}: {path}: {reason}")

    def get(self, obj: dict, key: str, path: str, kind, optional: bool = False, default=None):
        full = f"{path}.{key}" if path else key
        if not isinstance(obj, dict):
            self.fail(path or "<root>", "expected an object")
        if key not in obj or obj[key] is None:
            if optional:
                return default
            self.fail(full, "missing field")
        return self.check(obj[key], full, kind)

    def check(self, value, path: str, kind):
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                self.fail(path, f"expected a number, got {type(value).__name__}")
            if not math.isfinite(value):
                self.fail(path, "must be finite (NaN or infinity given)")
            return float(value)
        if kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                self.fail(path, f"expected an integer, got {type(value).__name__}")
            return value
        if kind is bool:
            if not isinstance(value, bool):
                self.fail(path, f"expected true/false, got {type(value).__name__}")
            return value
        if kind is str:
            if not isinstance(value, str):
                self.fail(path, f"expected a string, got {type(value).__name__}")
            return value
        if kind is list:
            if not isinstance(value, list):
                self.fail(path, f"expected a list, got {type(value).__name__}")
            return value
        if kind is dict:
            if not isinstance(value, dict):
                self.fail(path, f"expected an object, got {type(value).__name__}")
            return value
        raise TypeError(kind)

    def numbers(self, value, path: str, length: int | None = None) -> np.ndarray:
        self.check(value, path, list)
        if length is not None and len(value) != length:
            self.fail(path, f"expected {length} values, got {len(value)}")
        for i, v in enumerate(value):
            self.check(v, f"{path}[{i}]", float)
        return np.asarray(value, dtype=float)

    def points(self, value, path: str, min_points: int = 2) -> np.ndarray:
        self.check(value, path, list)
        if len(value) < min_points:
            self.fail(path, f"needs at least {min_points} points, got {len(value)}")
        for i, p in enumerate(value):
            if not isinstance(p, list) or len(p) != 2:
                self.fail(f"{path}[{i}]", "expected a point [x, y]")
            self.check(p[0], f"{path}[{i}][0]", float)
            self.check(p[1], f"{path}[{i}][1]", float)
        return np.asarray(value, dtype=float)

    def enum(self, value, path: str, enum_cls):
        self.check(value, path, str)
        try:
            return enum_cls(value)
        except ValueError:
            allowed = ", ".join(e.value for e in enum_cls)
            self.fail(path, f"unknown value {value!r} (allowed: {allowed})")


def _reject_constant(name: str):
    raise ValueError(f"{name} is not valid JSON")


def read_json(path: str | Path) -> Any:
    """Parse a JSON file strictly (NaN/Infinity rejected), raising ScenarioError."""
    path = Path(path)
    if not path.exists():
        raise ScenarioError(f"{path}: file not found")
    if path.is_dir():
        raise ScenarioError(f"{path}: is a folder, expected a scenario .json file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(f"{path}: cannot read: {err}") from None
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as err:
        raise ScenarioError(f"{path}: malformed JSON at line {err.lineno} column {err.colno}: {err.msg}") from None
    except ValueError as err:
        raise ScenarioError(f"{path}: <json>: {err}") from None


def load_scene(path: str | Path) -> Scene:
    """Load and validate a scenario file."""
    return scene_from_dict(read_json(path), source=str(path))


def scene_from_dict(data: Any, source: str = "<scenario>") -> Scene:
    r = _Reader(source)
    r.check(data, "<root>", dict)
    version = r.get(data, "format_version", "", int)
    if version != FORMAT_VERSION:
        r.fail("format_version", f"unsupported version {version} (this build reads {FORMAT_VERSION})")
    dt = r.get(data, "dt", "", float)
    if abs(dt - DT) > 1e-9:
        r.fail("dt", f"must be {DT} (10 Hz), got {dt}")
    times = r.numbers(r.get(data, "timestamps_s", "", list), "timestamps_s")
    num_frames = len(times)
    steps = np.diff(times)
    if num_frames >= 2 and np.any(steps <= 0):
        i = int(np.argmax(steps <= 0)) + 1
        r.fail(f"timestamps_s[{i}]", "time is not strictly increasing")
    if num_frames >= 2 and np.any(np.abs(steps - DT) > 1e-3):
        i = int(np.argmax(np.abs(steps - DT) > 1e-3)) + 1
        r.fail(f"timestamps_s[{i}]", f"frames must be {DT} s apart (got {steps[i - 1]:.4f} s)")
    start = r.get(data, "start_frame", "", int)
    if start < HISTORY_FRAMES - 1:
        r.fail("start_frame", f"needs >= {HISTORY_FRAMES - 1} history frames (2 s), got {start}")
    if num_frames - 1 - start < MIN_FUTURE_FRAMES:
        r.fail("timestamps_s", f"log too short: {num_frames} frames leave < {MIN_FUTURE_FRAMES} after start_frame")

    meta = r.get(data, "metadata", "", dict)
    for key in ("name", "description", "source", "license"):
        r.get(meta, key, "metadata", str)

    map_data = _read_map(r, r.get(data, "map", "", dict))
    route = tuple(r.get(data, "route", "", list))
    if not route:
        r.fail("route", "must name at least one lane")
    for i, lane_id in enumerate(route):
        r.check(lane_id, f"route[{i}]", str)
        if lane_id not in map_data.lanes:
            r.fail(f"route[{i}]", f"unknown lane id {lane_id!r}")

    lights: dict[str, tuple[LightState, ...]] = {}
    for i, tl in enumerate(r.get(data, "traffic_lights", "", list, optional=True, default=[])):
        path = f"traffic_lights[{i}]"
        lane_id = r.get(tl, "lane_id", path, str)
        if lane_id not in map_data.lanes:
            r.fail(f"{path}.lane_id", f"unknown lane id {lane_id!r}")
        states = r.get(tl, "states", path, list)
        if len(states) != num_frames:
            r.fail(f"{path}.states", f"expected {num_frames} states (one per frame), got {len(states)}")
        lights[lane_id] = tuple(r.enum(s, f"{path}.states[{j}]", LightState) for j, s in enumerate(states))

    ego_raw = r.get(data, "ego", "", dict)
    spec = EgoSpec(
        length=r.get(ego_raw, "length", "ego", float),
        width=r.get(ego_raw, "width", "ego", float),
        rear_axle_to_center=r.get(ego_raw, "rear_axle_to_center", "ego", float, optional=True, default=1.461),
        wheelbase=r.get(ego_raw, "wheelbase", "ego", float, optional=True, default=3.089),
    )
    for name in ("length", "width", "wheelbase"):
        if getattr(spec, name) <= 0:
            r.fail(f"ego.{name}", "must be positive")
    ego_track = _read_track(r, r.get(ego_raw, "track", "ego", dict), "ego.track", num_frames)
    if not ego_track.valid.all():
        r.fail("ego.track.valid", "the ego must be valid in every frame")
    ego = Agent("ego", AgentType.VEHICLE, spec.length, spec.width, ego_track)

    agents = []
    seen = set()
    for i, a in enumerate(r.get(data, "agents", "", list)):
        path = f"agents[{i}]"
        agent_id = r.get(a, "id", path, str)
        if agent_id in seen or agent_id == "ego":
            r.fail(f"{path}.id", f"duplicate or reserved id {agent_id!r}")
        seen.add(agent_id)
        kind = r.enum(r.get(a, "type", path, str), f"{path}.type", AgentType)
        length = r.get(a, "length", path, float)
        width = r.get(a, "width", path, float)
        if length <= 0 or width <= 0:
            r.fail(f"{path}.length", "length and width must be positive")
        agents.append(
            Agent(
                agent_id,
                kind,
                length,
                width,
                _read_track(r, r.get(a, "track", path, dict), f"{path}.track", num_frames),
            )
        )

    return Scene(
        name=meta["name"],
        dt=dt,
        start_frame=start,
        map=map_data,
        route=route,
        ego=ego,
        agents=tuple(agents),
        traffic_lights=lights,
        ego_spec=spec,
        metadata=meta,
    )


def _read_track(r: _Reader, raw: dict, path: str, num_frames: int) -> Track:
    cols = {}
    for key in ("x", "y", "heading", "vx", "vy"):
        values = r.get(raw, key, path, list)
        if len(values) < num_frames:
            r.fail(f"{path}.{key}", f"track shorter than the scene: {len(values)} of {num_frames} frames")
        cols[key] = r.numbers(values, f"{path}.{key}", num_frames)
    valid_raw = r.get(raw, "valid", path, list, optional=True)
    if valid_raw is None:
        valid = np.ones(num_frames, bool)
    else:
        if len(valid_raw) != num_frames:
            r.fail(f"{path}.valid", f"expected {num_frames} flags, got {len(valid_raw)}")
        valid = np.array([r.check(v, f"{path}.valid[{j}]", bool) for j, v in enumerate(valid_raw)], bool)
    return Track(
        xy=np.stack([cols["x"], cols["y"]], -1),
        heading=cols["heading"],
        velocity=np.stack([cols["vx"], cols["vy"]], -1),
        valid=valid,
    )


def _read_map(r: _Reader, raw: dict) -> MapData:
    lanes: dict[str, Lane] = {}
    raw_lanes = r.get(raw, "lanes", "map", list)
    if not raw_lanes:
        r.fail("map.lanes", "the map has no lanes")
    for i, ln in enumerate(raw_lanes):
        path = f"map.lanes[{i}]"
        lane_id = r.get(ln, "id", path, str)
        if lane_id in lanes:
            r.fail(f"{path}.id", f"duplicate lane id {lane_id!r}")
        kind = r.get(ln, "type", path, str, optional=True, default="lane")
        if kind not in ("lane", "connector"):
            r.fail(f"{path}.type", f"unknown lane type {kind!r} (allowed: lane, connector)")
        speed = r.get(ln, "speed_limit", path, float, optional=True)
        if speed is not None and speed <= 0:
            r.fail(f"{path}.speed_limit", "must be positive (m/s) or null")
        lanes[lane_id] = Lane(
            id=lane_id,
            centerline=r.points(r.get(ln, "centerline", path, list), f"{path}.centerline"),
            left_boundary=r.points(r.get(ln, "left_boundary", path, list), f"{path}.left_boundary"),
            right_boundary=r.points(r.get(ln, "right_boundary", path, list), f"{path}.right_boundary"),
            successors=tuple(
                r.check(s, f"{path}.successors", str) for s in r.get(ln, "successors", path, list, True, [])
            ),
            predecessors=tuple(
                r.check(s, f"{path}.predecessors", str) for s in r.get(ln, "predecessors", path, list, True, [])
            ),
            speed_limit=speed,
            type=kind,
            roadblock=r.get(ln, "roadblock", path, str, optional=True),
        )
    for i, lane in enumerate(lanes.values()):
        for key in ("successors", "predecessors"):
            for j, other in enumerate(getattr(lane, key)):
                if other not in lanes:
                    r.fail(f"map.lanes[{i}].{key}[{j}]", f"unknown lane id {other!r}")
    crosswalks = tuple(
        Crosswalk(
            r.get(c, "id", f"map.crosswalks[{i}]", str),
            r.points(r.get(c, "polygon", f"map.crosswalks[{i}]", list), f"map.crosswalks[{i}].polygon", 3),
        )
        for i, c in enumerate(r.get(raw, "crosswalks", "map", list, True, []))
    )
    areas = tuple(
        DrivableArea(
            r.get(c, "id", f"map.drivable_areas[{i}]", str),
            r.points(r.get(c, "polygon", f"map.drivable_areas[{i}]", list), f"map.drivable_areas[{i}].polygon", 3),
        )
        for i, c in enumerate(r.get(raw, "drivable_areas", "map", list, True, []))
    )
    stops = []
    for i, s in enumerate(r.get(raw, "stop_lines", "map", list, True, [])):
        path = f"map.stop_lines[{i}]"
        lane_id = r.get(s, "lane_id", path, str)
        if lane_id not in lanes:
            r.fail(f"{path}.lane_id", f"unknown lane id {lane_id!r}")
        stops.append(
            StopLine(r.get(s, "id", path, str), lane_id, r.points(r.get(s, "points", path, list), f"{path}.points"))
        )
    return MapData(lanes=lanes, crosswalks=crosswalks, drivable_areas=areas, stop_lines=tuple(stops))


# --------------------------------------------------------------------------- writing


def _r(a: np.ndarray, nd: int = 3) -> list:
    return np.round(np.asarray(a, float), nd).tolist()


def _track_dict(track: Track) -> dict:
    out = {
        "x": _r(track.xy[:, 0]),
        "y": _r(track.xy[:, 1]),
        "heading": _r(track.heading, 4),
        "vx": _r(track.velocity[:, 0]),
        "vy": _r(track.velocity[:, 1]),
    }
    if not track.valid.all():
        out["valid"] = [bool(v) for v in track.valid]
    return out


def scene_to_dict(scene: Scene) -> dict:
    m = scene.map
    return {
        "format_version": FORMAT_VERSION,
        "metadata": dict(scene.metadata, name=scene.name),
        "dt": scene.dt,
        "start_frame": scene.start_frame,
        "timestamps_s": _r(np.arange(scene.num_frames) * scene.dt, 2),
        "map": {
            "lanes": [
                {
                    "id": ln.id,
                    "type": ln.type,
                    "roadblock": ln.roadblock,
                    "speed_limit": ln.speed_limit,
                    "centerline": _r(ln.centerline, 2),
                    "left_boundary": _r(ln.left_boundary, 2),
                    "right_boundary": _r(ln.right_boundary, 2),
                    "successors": list(ln.successors),
                    "predecessors": list(ln.predecessors),
                }
                for ln in m.lanes.values()
            ],
            "crosswalks": [{"id": c.id, "polygon": _r(c.polygon, 2)} for c in m.crosswalks],
            "drivable_areas": [{"id": d.id, "polygon": _r(d.polygon, 2)} for d in m.drivable_areas],
            "stop_lines": [{"id": s.id, "lane_id": s.lane_id, "points": _r(s.points, 2)} for s in m.stop_lines],
        },
        "traffic_lights": [{"lane_id": k, "states": [s.value for s in v]} for k, v in scene.traffic_lights.items()],
        "route": list(scene.route),
        "ego": {
            "length": scene.ego_spec.length,
            "width": scene.ego_spec.width,
            "rear_axle_to_center": scene.ego_spec.rear_axle_to_center,
            "wheelbase": scene.ego_spec.wheelbase,
            "track": _track_dict(scene.ego.track),
        },
        "agents": [
            {"id": a.id, "type": a.type.value, "length": a.length, "width": a.width, "track": _track_dict(a.track)}
            for a in scene.agents
        ],
    }


def save_scene(scene: Scene, path: str | Path) -> None:
    """Write a scene atomically (a temporary file renamed into place: no partial output)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(scene_to_dict(scene), separators=(",", ":"), allow_nan=False))
    tmp.replace(path)
