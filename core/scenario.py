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
import shapely

from .atomic import atomic_write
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
MAX_FILE_BYTES = 512 * 2**20  # larger than any real log; bounds the parse
MAX_DEPTH = 32  # the format nests ~7 levels (metadata.decisions[i].reference_xy.<outcome>[j][k])

# Physical bounds (scenarios/FORMAT.md "Valid ranges"): a value outside them is a mistake or an attack,
# and accepting it lets the run overflow or loop later (a 1e300 m/s speed limit, a 1e308 m lane point).
COORD_M = 1e6  # |x|, |y| of every point and pose
HEADING_RAD = 1e3  # |heading|; unwrapped headings are allowed
SPEED_MPS = 100.0  # |(vx, vy)| of every track frame
SPEED_LIMIT_MPS = (0.0, 70.0)  # exclusive, inclusive
SIZE_M = (0.1, 30.0)  # length, width, wheelbase of the ego and every agent
TIME_S = 1e6  # |timestamps_s|
MAX_FRAMES = 36_000  # one hour at 10 Hz
MAX_ITEMS = 100_000  # entries of any list (points of one polyline, crosswalks, ...)
MAX_LANES = 10_000  # real maps hold a few hundred to ~2,000; every tick's lane search scales with this
MAX_AGENTS = 5_000  # real logs hold up to a few hundred
MIN_POLYLINE_M = 1e-3  # a lane centerline or stop line shorter than this has no direction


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
            try:
                value = float(value)
            except OverflowError:
                self.fail(path, "number too large for a float")
            if not math.isfinite(value):
                self.fail(path, "must be finite (NaN or infinity given)")
            return value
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
            if len(value) > MAX_ITEMS:
                self.fail(path, f"more than {MAX_ITEMS} entries")
            return value
        if kind is dict:
            if not isinstance(value, dict):
                self.fail(path, f"expected an object, got {type(value).__name__}")
            return value
        raise TypeError(kind)

    def within(self, value: float, path: str, lo: float, hi: float, unit: str, lo_open: bool = False) -> float:
        """value, or a failure naming the valid range [lo, hi] (lo excluded if lo_open)."""
        if value < lo or value > hi or (lo_open and value == lo):
            self.fail(path, f"{value:g} is outside the valid range {'(' if lo_open else '['}{lo:g}, {hi:g}] {unit}")
        return value

    def number(self, obj: dict, key: str, path: str, lo: float, hi: float, unit: str, **kw) -> float | None:
        """A float field checked against its physical range (None if optional and absent)."""
        lo_open = kw.pop("lo_open", False)
        value = self.get(obj, key, path, float, **kw)
        if value is None:
            return None
        return self.within(value, f"{path}.{key}" if path else key, lo, hi, unit, lo_open)

    def numbers(
        self, value, path: str, length: int | None = None, bound: float | None = None, unit: str = ""
    ) -> np.ndarray:
        self.check(value, path, list)
        if length is not None and len(value) != length:
            self.fail(path, f"expected {length} values, got {len(value)}")
        for i, v in enumerate(value):
            v = self.check(v, f"{path}[{i}]", float)
            if bound is not None:
                self.within(v, f"{path}[{i}]", -bound, bound, unit)
        return np.asarray(value, dtype=float)

    def points(self, value, path: str, min_points: int = 2) -> np.ndarray:
        self.check(value, path, list)
        if len(value) < min_points:
            self.fail(path, f"needs at least {min_points} points, got {len(value)}")
        for i, p in enumerate(value):
            if not isinstance(p, list) or len(p) != 2:
                self.fail(f"{path}[{i}]", "expected a point [x, y]")
            for j in (0, 1):
                self.within(self.check(p[j], f"{path}[{i}][{j}]", float), f"{path}[{i}][{j}]", -COORD_M, COORD_M, "m")
        return np.asarray(value, dtype=float)

    def polyline(self, value, path: str) -> np.ndarray:
        """Points with a direction: at least 2 and a length > MIN_POLYLINE_M (repeated points are dropped)."""
        pts = self.points(value, path)
        keep = np.r_[True, np.any(np.diff(pts, axis=0) != 0.0, axis=1)]
        pts = pts[keep]
        if len(pts) < 2 or np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() < MIN_POLYLINE_M:
            self.fail(path, f"zero length: its points are all (nearly) the same, need >= {MIN_POLYLINE_M} m")
        return pts

    def polygons(self, value, path: str) -> list[np.ndarray]:
        """One polygon ring (>= 3 points), repaired if it self-intersects: the valid pieces, one ring each.

        shapely.make_valid splits a bow-tie into its two triangles; holes are dropped (a drivable area or
        crosswalk is its outline). A ring with no area is an error.
        """
        pts = self.points(value, path, 3)
        poly = shapely.Polygon(pts)
        if poly.is_valid and poly.area > 0:
            return [pts]
        fixed = shapely.make_valid(poly)
        parts = [g for g in getattr(fixed, "geoms", [fixed]) if isinstance(g, shapely.Polygon) and g.area > 0]
        if not parts:
            self.fail(path, "polygon has no area (its points are collinear or repeated)")
        return [np.asarray(g.exterior.coords[:-1], float) for g in parts]

    def enum(self, value, path: str, enum_cls):
        self.check(value, path, str)
        try:
            return enum_cls(value)
        except ValueError:
            allowed = ", ".join(e.value for e in enum_cls)
            self.fail(path, f"unknown value {value!r} (allowed: {allowed})")


class _Invalid:
    """A token strict JSON forbids (NaN, Infinity, a number beyond float range), kept until ``_scan`` can
    report it with its field path."""

    def __init__(self, reason: str):
        self.reason = reason


def _parse_constant(name: str) -> _Invalid:
    return _Invalid(f"{name} is not valid JSON")


def _parse_float(text: str) -> float | _Invalid:
    value = float(text)
    return value if math.isfinite(value) else _Invalid(f"number {text[:20]} is beyond the float range")


def _parse_int(text: str) -> int | _Invalid:
    if len(text) > 309:  # |value| > 1e308 cannot be a float (and int() refuses > 4300 digits)
        return _Invalid(f"integer literal of {len(text)} digits is beyond the float range")
    return int(text)


def _field(path: str, key) -> str:
    return f"{path}[{key}]" if isinstance(key, int) else (f"{path}.{key}" if path else key)


def _scan(tree: Any, source: str) -> None:
    """Fail on the first forbidden token or container nested deeper than MAX_DEPTH (iterative: no recursion)."""
    stack = [(tree, "", 1)]
    while stack:
        node, path, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise ScenarioError(f"{source}: {path}: nested deeper than {MAX_DEPTH} levels (the format needs ~7)")
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for key, value in items:
            if isinstance(value, (dict, list)):
                stack.append((value, _field(path, key), depth + 1))
            elif isinstance(value, _Invalid):
                raise ScenarioError(f"{source}: {_field(path, key)}: {value.reason}")


def read_json(path: str | Path) -> Any:
    """Parse a JSON file strictly (NaN/Infinity, out-of-range numbers and deep nesting rejected with the
    field named), raising ScenarioError."""
    path = Path(path)
    if not path.exists():
        raise ScenarioError(f"{path}: file not found")
    if path.is_dir():
        raise ScenarioError(f"{path}: is a folder, expected a scenario .json file")
    try:
        if path.stat().st_size > MAX_FILE_BYTES:
            raise ScenarioError(f"{path}: larger than {MAX_FILE_BYTES >> 20} MiB, not a scenario file")
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(f"{path}: cannot read: {err}") from None
    return _parse(text, path)


def _parse(text: str, path: Path) -> Any:
    try:
        data = json.loads(text, parse_constant=_parse_constant, parse_float=_parse_float, parse_int=_parse_int)
    except json.JSONDecodeError as err:
        raise ScenarioError(f"{path}: malformed JSON at line {err.lineno} column {err.colno}: {err.msg}") from None
    except RecursionError:
        raise ScenarioError(f"{path}: nested deeper than {MAX_DEPTH} levels (the format needs ~7)") from None
    except (ValueError, MemoryError) as err:
        raise ScenarioError(f"{path}: cannot parse: {err}") from None
    if isinstance(data, _Invalid):
        raise ScenarioError(f"{path}: <root>: {data.reason}")
    if isinstance(data, (dict, list)):
        _scan(data, str(path))
    return data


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
    times = r.numbers(r.get(data, "timestamps_s", "", list), "timestamps_s", bound=TIME_S, unit="s")
    num_frames = len(times)
    if num_frames > MAX_FRAMES:
        r.fail("timestamps_s", f"{num_frames} frames, at most {MAX_FRAMES} (1 h at 10 Hz)")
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
    length = r.number(ego_raw, "length", "ego", *SIZE_M, "m")
    spec = EgoSpec(
        length=length,
        width=r.number(ego_raw, "width", "ego", *SIZE_M, "m"),
        rear_axle_to_center=r.number(
            ego_raw,
            "rear_axle_to_center",
            "ego",
            -length / 2,
            length / 2,
            "m (within the box)",
            optional=True,
            default=1.461,
        ),
        wheelbase=r.number(ego_raw, "wheelbase", "ego", *SIZE_M, "m", optional=True, default=3.089),
    )
    ego_track = _read_track(r, r.get(ego_raw, "track", "ego", dict), "ego.track", num_frames)
    if not ego_track.valid.all():
        r.fail("ego.track.valid", "the ego must be valid in every frame")
    ego = Agent("ego", AgentType.VEHICLE, spec.length, spec.width, ego_track)

    agents = []
    seen = set()
    raw_agents = r.get(data, "agents", "", list)
    if len(raw_agents) > MAX_AGENTS:
        r.fail("agents", f"{len(raw_agents)} agents, at most {MAX_AGENTS}")
    for i, a in enumerate(raw_agents):
        path = f"agents[{i}]"
        agent_id = r.get(a, "id", path, str)
        if agent_id in seen or agent_id == "ego":
            r.fail(f"{path}.id", f"duplicate or reserved id {agent_id!r}")
        seen.add(agent_id)
        kind = r.enum(r.get(a, "type", path, str), f"{path}.type", AgentType)
        length = r.number(a, "length", path, *SIZE_M, "m")
        width = r.number(a, "width", path, *SIZE_M, "m")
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
    bounds = {"x": COORD_M, "y": COORD_M, "heading": HEADING_RAD, "vx": SPEED_MPS, "vy": SPEED_MPS}
    for key, bound in bounds.items():
        values = r.get(raw, key, path, list)
        if len(values) < num_frames:
            r.fail(f"{path}.{key}", f"track shorter than the scene: {len(values)} of {num_frames} frames")
        cols[key] = r.numbers(values, f"{path}.{key}", num_frames, bound, "rad" if key == "heading" else "m or m/s")
    speed = np.hypot(cols["vx"], cols["vy"])
    if np.any(speed > SPEED_MPS):
        j = int(np.argmax(speed > SPEED_MPS))
        r.fail(
            f"{path}.vx[{j}]", f"speed {speed[j]:g} m/s (from vx, vy) is outside the valid range [0, {SPEED_MPS:g}] m/s"
        )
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
    if len(raw_lanes) > MAX_LANES:
        r.fail("map.lanes", f"{len(raw_lanes)} lanes, at most {MAX_LANES}")
    for i, ln in enumerate(raw_lanes):
        path = f"map.lanes[{i}]"
        lane_id = r.get(ln, "id", path, str)
        if lane_id in lanes:
            r.fail(f"{path}.id", f"duplicate lane id {lane_id!r}")
        kind = r.get(ln, "type", path, str, optional=True, default="lane")
        if kind not in ("lane", "connector"):
            r.fail(f"{path}.type", f"unknown lane type {kind!r} (allowed: lane, connector)")
        speed = r.number(ln, "speed_limit", path, *SPEED_LIMIT_MPS, "m/s (or null)", optional=True, lo_open=True)
        lanes[lane_id] = Lane(
            id=lane_id,
            centerline=r.polyline(r.get(ln, "centerline", path, list), f"{path}.centerline"),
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
    crosswalks = tuple(Crosswalk(*item) for item in _read_polygons(r, raw, "crosswalks"))
    areas = tuple(DrivableArea(*item) for item in _read_polygons(r, raw, "drivable_areas"))
    stops = []
    for i, s in enumerate(r.get(raw, "stop_lines", "map", list, True, [])):
        path = f"map.stop_lines[{i}]"
        lane_id = r.get(s, "lane_id", path, str)
        if lane_id not in lanes:
            r.fail(f"{path}.lane_id", f"unknown lane id {lane_id!r}")
        stops.append(
            StopLine(r.get(s, "id", path, str), lane_id, r.polyline(r.get(s, "points", path, list), f"{path}.points"))
        )
    return MapData(lanes=lanes, crosswalks=crosswalks, drivable_areas=areas, stop_lines=tuple(stops))


def _read_polygons(r: _Reader, raw: dict, key: str) -> list[tuple[str, np.ndarray]]:
    """(id, ring) per valid piece; a self-intersecting polygon "a" repaired into two pieces is "a#0", "a#1"."""
    out = []
    for i, c in enumerate(r.get(raw, key, "map", list, True, [])):
        path = f"map.{key}[{i}]"
        item_id = r.get(c, "id", path, str)
        rings = r.polygons(r.get(c, "polygon", path, list), f"{path}.polygon")
        out += [(item_id if len(rings) == 1 else f"{item_id}#{k}", ring) for k, ring in enumerate(rings)]
    return out


# --------------------------------------------------------------------------- writing


def _r(a: np.ndarray, nd: int = 3) -> list:
    a = np.asarray(a, float)
    with np.errstate(all="ignore"):  # rounding 1e308 overflows: keep such values for the check to name
        return np.where(np.abs(a) < 1e15, np.round(a, nd), a).tolist()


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
    """Write a scene atomically (``core.atomic``: no partial output, OutputError naming the path).

    Raises ScenarioError, naming the field, if the scene holds a value the loader would refuse (NaN, a
    coordinate beyond 1e6 m, ...)."""
    text = json.dumps(scene_to_dict(scene), separators=(",", ":"))  # a NaN is named by the check below
    scene_from_dict(_parse(text, Path(path)), source=str(path))  # never write a file the loader would refuse
    atomic_write(path, text)
