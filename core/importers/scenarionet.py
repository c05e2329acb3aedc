"""ScenarioNet pickles <-> ``Scene``.

A ScenarioNet scenario is a pickled dict: ``tracks`` (id -> type + per-frame ``state`` arrays),
``map_features`` (id -> typed polylines / polygons), ``dynamic_map_states`` (traffic lights) and
``metadata`` (``sdc_id``, ``ts``, ``dataset``). Pickles can run code when loaded, so they are read
only through ``safe_pickle.safe_load``: plain containers and numpy arrays, with bounded memory.

Source quirks handled here (see /work/shared/data/NOTICE.md): nuScenes files swap the ego box's
length and width; their 100 km/h lane speed limits are converter placeholders, not data; their
ego pose is the rear-axle origin of nuScenes' ego frame; lanes have no connectivity and lane
connectors no polygon.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import shapely

from ..datatypes import DT, Agent, AgentType, Crosswalk, DrivableArea, EgoSpec, Lane, LightState, MapData, Scene
from ..geometry import rear_axle_to_center
from .common import (
    DEFAULT_CONFIG,
    ImportConfig,
    ImporterError,
    assemble_scene,
    boundaries_from_centerline,
    derive_connectivity,
    interpolate_poses,
    make_track,
    resample_n,
    width_from_polygon,
)
from .drivable import edge_cells, even_odd, is_closed, repair, saved_rings
from .safe_pickle import DEFAULT_MAX_MEMORY, safe_load

LICENSES = {
    "nuscenes": "CC BY-NC-SA 4.0, nuScenes (Motional), via ScenarioNet (Apache-2.0)",
    "waymo": "Waymo Open Dataset License Agreement (non-commercial), via ScenarioNet (Apache-2.0)",
}
SURFACE_TYPES = ("DRIVEWAY", "DRIVABLE_AREA", "PARKING_LOT", "CARPARK_AREA")  # drivable polygons
TRACK_TYPES = {"VEHICLE": AgentType.VEHICLE, "PEDESTRIAN": AgentType.PEDESTRIAN, "CYCLIST": AgentType.CYCLIST}
EXPORT_TYPES = {AgentType.VEHICLE: "VEHICLE", AgentType.PEDESTRIAN: "PEDESTRIAN", AgentType.CYCLIST: "CYCLIST"}
LIGHT_WORDS = (
    (("STOP", "RED"), LightState.RED),
    (("CAUTION", "YELLOW"), LightState.YELLOW),
    (("GO", "GREEN"), LightState.GREEN),
)
EXPORT_LIGHTS = {
    LightState.RED: "LANE_STATE_STOP",
    LightState.YELLOW: "LANE_STATE_CAUTION",
    LightState.GREEN: "LANE_STATE_GO",
    LightState.UNKNOWN: "LANE_STATE_UNKNOWN",
}


@dataclass(frozen=True)
class ScenarioNetConfig:
    rear_axle_datasets: tuple[str, ...] = ("nuscenes",)  # sdc pose is the rear axle, not the box centre
    no_speed_limit_datasets: tuple[str, ...] = ("nuscenes",)  # their speed_limit_kmh is a placeholder
    polygonless_connector_datasets: tuple[str, ...] = ("nuscenes",)  # lanes without polygon are connectors
    max_memory: int = DEFAULT_MAX_MEMORY  # [bytes] unpickling never allocates more (nor 64x the file size)
    common: ImportConfig = DEFAULT_CONFIG


# ------------------------------------------------------------------- import


def import_scenarionet(path: str | Path, cfg: ScenarioNetConfig = ScenarioNetConfig()) -> Scene:
    """Import one ScenarioNet scenario pickle as a ``Scene`` (the SDC track is the ego)."""
    path = Path(path)
    raw = safe_load(path, cfg.max_memory)
    c = cfg.common
    if not isinstance(raw, dict) or not all(k in raw for k in ("tracks", "map_features", "metadata")):
        raise ImporterError(path, "not a ScenarioNet scenario: expected a dict with tracks, map_features, metadata")
    meta_in = raw["metadata"]
    try:
        dataset = str(meta_in.get("dataset", "unknown"))
        sdc_id = str(meta_in.get("sdc_id", ""))
        tracks = raw["tracks"]
        if sdc_id not in tracks:
            raise ImporterError(path, f"the ego is missing: metadata.sdc_id {sdc_id!r} has no track")

        # 1. Time base: frames must be 0.1 s apart; resample to 10 Hz when the file says otherwise.
        num = len(np.asarray(tracks[sdc_id]["state"]["heading"]))
        ts = np.asarray(meta_in.get("ts", np.arange(num) * float(meta_in.get("sample_rate", DT))), float)[:num]
        ts = ts - ts[0]
        grid = np.arange(int(np.floor(ts[-1] / DT + 1e-6)) + 1) * DT
        on_grid = len(ts) == len(grid) and np.allclose(ts, grid, atol=1e-3)

        # 2. Ego: crop to its valid span; rear axle -> box centre where the dataset says so.
        ego_s = _state(tracks[sdc_id], ts, grid, on_grid)
        _check_states(path, sdc_id, ego_s)
        span = np.flatnonzero(ego_s["valid"])
        if len(span) == 0:
            raise ImporterError(path, f"the ego is missing: track {sdc_id!r} is never valid")
        lo, hi = int(span[0]), int(span[-1]) + 1
        spec = EgoSpec()
        ok = ego_s["valid"][lo:hi]
        frames = np.arange(hi - lo)
        ego_xy, ego_h = interpolate_poses(frames[ok], ego_s["xy"][lo:hi][ok], ego_s["heading"][lo:hi][ok], frames)
        if dataset in cfg.rear_axle_datasets:
            ego_xy = rear_axle_to_center(ego_xy, ego_h, spec.rear_axle_to_center)
        src_len, src_wid = float(np.median(ego_s["length"][ok])), float(np.median(ego_s["width"][ok]))
        fixes = []
        if src_len < src_wid:  # nuScenes ScenarioNet files store the ego's length and width swapped
            src_len, src_wid = src_wid, src_len
            fixes.append("ego length/width swapped in the source")

        # 3. Agents.
        agents = []
        for agent_id, tr in tracks.items():
            if str(agent_id) == sdc_id:
                continue
            s = _state(tr, ts, grid, on_grid)
            _check_states(path, agent_id, s)
            valid = s["valid"][lo:hi]
            if not valid.any():
                continue
            kind = TRACK_TYPES.get(str(tr.get("type", "")), AgentType.STATIC)
            length, width = np.median(s["length"][lo:hi][valid]), np.median(s["width"][lo:hi][valid])
            if not (np.isfinite(length) and np.isfinite(width) and length > 0 and width > 0):
                length, width = c.size_for(kind.value)
            vel = s["velocity"][lo:hi] if s["velocity"] is not None else None
            track = make_track(s["xy"][lo:hi], s["heading"][lo:hi], valid, vel, c.velocity_smoothing_frames)
            agents.append(Agent(str(agent_id), kind, float(length), float(width), track))

        # 4. Map and traffic lights.
        map_data, map_notes = _read_map(path, raw["map_features"], dataset, cfg)
        lights = _read_lights(raw.get("dynamic_map_states") or {}, map_data, lo, hi, ts, grid, on_grid)
    except ImporterError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as err:
        raise ImporterError(path, f"malformed ScenarioNet scenario ({type(err).__name__}: {err})") from None

    scenario_id = str(raw.get("id", meta_in.get("scenario_id", path.stem)))
    missing = [k for k, absent in (("traffic_lights", not lights), ("stop_lines", True), ("route", True)) if absent]
    missing += map_notes["missing"]
    exported = meta_in.get("coplanner_metadata")
    meta = {
        "name": f"scenarionet-{dataset}-{scenario_id}",
        "description": f"ScenarioNet {dataset} scenario {scenario_id} ({meta_in.get('map', 'unknown map')}), "
        f"{(hi - lo) * DT:.1f} s",
        "source": f"scenarionet-{dataset}:{scenario_id}",
        "license": LICENSES.get(dataset, "see the source dataset's licence, via ScenarioNet (Apache-2.0)"),
        "dataset": f"scenarionet-{dataset}",
        "dataset_id": scenario_id,
        "missing": sorted(set(missing)),
        "fixed": fixes,
        "derived": map_notes["derived"] + ["route (lanes along the logged ego path)"],
        "dropped": map_notes["dropped"],
        "source_ego_size_m": [round(src_len, 3), round(src_wid, 3)],
        "source_time_base": "10 Hz in the file" if on_grid else "resampled to 10 Hz",
        "defaults": {
            "speed_limit_lane_mps": c.lane_speed_limit,
            "speed_limit_connector_mps": c.connector_speed_limit,
            "lane_width_m": c.default_lane_width,
            "ego": "EgoSpec (nuPlan Pacifica)",
        },
    }
    if isinstance(exported, dict):  # our own export: keep the original provenance
        meta.update({k: v for k, v in exported.items() if k in ("name", "description", "source", "license")})
    return assemble_scene(path, map_data, ego_xy, ego_h, agents, meta, lights, spec=spec, cfg=c)


def _state(track: dict, ts: np.ndarray, grid: np.ndarray, on_grid: bool) -> dict:
    """Per-frame arrays of one track on the 10 Hz grid: xy (F, 2), heading (F,), velocity (F, 2)|None,
    valid (F,), length (F,), width (F,)."""
    st = track["state"]
    n = len(ts)
    xy = np.asarray(st["position"], float)[:n, :2]
    heading = np.asarray(st["heading"], float).reshape(-1)[:n]
    valid = np.asarray(st["valid"]).reshape(-1)[:n].astype(bool)
    vel = np.asarray(st["velocity"], float)[:n, :2] if "velocity" in st else None
    length = np.asarray(st.get("length", np.full(n, np.nan)), float).reshape(-1)[:n]
    width = np.asarray(st.get("width", np.full(n, np.nan)), float).reshape(-1)[:n]
    if not on_grid:  # linear in time; a grid frame is valid only between two valid samples
        ok = valid
        if ok.sum() >= 2:
            xy, heading = interpolate_poses(ts[ok], xy[ok], heading[ok], grid)
            if vel is not None:
                vel = np.stack([np.interp(grid, ts[ok], vel[ok, i]) for i in range(2)], -1)
            valid = (grid >= ts[ok][0]) & (grid <= ts[ok][-1])
        else:
            xy, heading, valid = np.zeros((len(grid), 2)), np.zeros(len(grid)), np.zeros(len(grid), bool)
            vel = None if vel is None else np.zeros((len(grid), 2))
        length = np.full(len(grid), np.nanmedian(length) if np.isfinite(length).any() else np.nan)
        width = np.full(len(grid), np.nanmedian(width) if np.isfinite(width).any() else np.nan)
    return {"xy": xy, "heading": heading, "velocity": vel, "valid": valid, "length": length, "width": width}


MAX_COORD = 1e6  # [m] beyond this a coordinate is damage, not a map (scenarios/FORMAT.md)


def _xy(points) -> np.ndarray:
    return np.asarray(points, float).reshape(len(points), -1)[:, :2]


def _check_points(path: Path, fid: str, f: dict) -> None:
    """NaN or absurd map coordinates are refused here, naming the feature, not at the save step."""
    for key in ("polyline", "polygon", "left_boundary", "right_boundary"):
        if f.get(key) is None:
            continue
        try:
            xy = _xy(f[key])
        except (TypeError, ValueError) as err:
            raise ImporterError(path, f"map_features[{fid!r}].{key}: not a list of points ({err})") from None
        bad = ~(np.isfinite(xy) & (np.abs(xy) <= MAX_COORD)).all(1)
        if bad.any():
            raise ImporterError(
                path,
                f"map_features[{fid!r}].{key}[{int(np.flatnonzero(bad)[0])}]: {xy[bad][0].tolist()} "
                "is not finite or beyond 1e6 m",
            )


def _check_states(path: Path, track_id, s: dict) -> None:
    """A NaN or absurd position or heading in a valid frame is damage: refused here, naming the track and
    frame, before it reaches the geometry (a NaN box corner is a GEOS error three steps later)."""
    valid = np.asarray(s["valid"], bool)
    for key, bound in (("xy", MAX_COORD), ("heading", 1e3), ("velocity", 1e3)):
        if s[key] is None:
            continue
        v = np.asarray(s[key], float).reshape(len(valid), -1)
        bad = valid & ~(np.isfinite(v) & (np.abs(v) <= bound)).all(1)
        if bad.any():
            frame = int(np.flatnonzero(bad)[0])
            raise ImporterError(
                path,
                f"tracks[{str(track_id)!r}].state.{key}[{frame}]: {v[frame].tolist()} is not finite or out of range",
            )


def _read_map(path: Path, features: dict, dataset: str, cfg: ScenarioNetConfig) -> tuple[MapData, dict]:
    """Lanes (boundaries offset from the centreline where missing), crosswalks, drivable areas."""
    c = cfg.common
    lanes: dict[str, Lane] = {}
    crosswalks, areas, edges, rings = [], [], [], []
    dropped: dict[str, int] = {}
    has_links = False
    derived_bounds = 0
    for fid, f in features.items():
        fid, kind = str(fid), str(f.get("type", ""))
        _check_points(path, fid, f)
        if kind.startswith("LANE") and kind != "LANE_BIKE_LANE":
            centre = _xy(f["polyline"])
            if len(centre) < 2:
                continue
            polygon = _xy(f["polygon"]) if f.get("polygon") is not None and len(f["polygon"]) >= 3 else None
            if f.get("left_boundary") is not None and f.get("right_boundary") is not None:
                left, right = _xy(f["left_boundary"]), _xy(f["right_boundary"])
                n = len(centre)
                centre, left, right = resample_n(centre, n), resample_n(left, n), resample_n(right, n)
            else:
                width = width_from_polygon(polygon, centre, c) if polygon is not None else c.default_lane_width
                centre, left, right = boundaries_from_centerline(centre, width, c.point_spacing)
                derived_bounds += 1
            if "is_intersection" in f:
                connector = bool(f["is_intersection"])
            else:
                connector = dataset in cfg.polygonless_connector_datasets and polygon is None
            speed = None
            if dataset not in cfg.no_speed_limit_datasets:
                if f.get("speed_limit_kmh") is not None:
                    speed = float(f["speed_limit_kmh"]) / 3.6
                elif f.get("speed_limit_mph") is not None:
                    speed = float(f["speed_limit_mph"]) * 0.44704
            if speed is None or speed <= 0:
                speed = c.connector_speed_limit if connector else c.lane_speed_limit
            links = [str(x) for x in f.get("exit_lanes", []) or []], [str(x) for x in f.get("entry_lanes", []) or []]
            has_links |= bool(links[0] or links[1])
            lanes[fid] = Lane(
                fid, centre, left, right, tuple(links[0]), tuple(links[1]), speed, "connector" if connector else "lane"
            )
            if polygon is not None:  # the surveyed lane surface is drivable even where our strip is narrower
                areas.append(polygon)
        elif kind == "CROSSWALK" and f.get("polygon") is not None:
            crosswalks.append(Crosswalk(fid, _xy(f["polygon"])))
        elif kind in SURFACE_TYPES and f.get("polygon") is not None and len(f["polygon"]) >= 3:
            areas.append(_xy(f["polygon"]))
        elif kind.startswith("ROAD_EDGE") or (kind.startswith("ROAD_LINE") and fid.startswith("boundary_")):
            line = _xy(f["polyline"])  # nuScenes: the drivable-area outline as closed lines boundary_N
            (rings if is_closed(line) else edges).append(line)
        else:
            dropped[kind] = dropped.get(kind, 0) + 1  # road lines, stop signs, speed bumps: not in MapData
    if not lanes:
        raise ImporterError(path, "the map has no lanes")
    lanes = {
        k: replace(
            ln,
            successors=tuple(x for x in ln.successors if x in lanes),
            predecessors=tuple(x for x in ln.predecessors if x in lanes),
        )
        for k, ln in lanes.items()
    }
    derived = []
    missing = []
    if not has_links:
        lanes = derive_connectivity(lanes, c)
        derived.append("lane connectivity (lane ends meeting lane starts)")
        missing.append("lane_connectivity")
    if derived_bounds:
        derived.append(f"lane boundaries for {derived_bounds} lanes (centreline offset by half the lane width)")
    if dataset in cfg.no_speed_limit_datasets or not any(
        f.get("speed_limit_kmh") or f.get("speed_limit_mph") for f in features.values()
    ):
        missing.append("speed_limits")
    # drivable area: the source's surfaces, its outline rings (even-odd) and open edges, and every lane
    # (only the pieces an outline does not already cover enter the union: it is the slow step)
    outline = even_odd(rings) if rings else shapely.Polygon()
    shapely.prepare(outline)
    pieces = [ln.polygon for ln in lanes.values()] + [repair(shapely.Polygon(a)) for a in areas]
    region = shapely.union_all([outline] + [p for p in pieces if not outline.covers(p)])
    if rings:
        derived.append(f"drivable area from {len(rings)} closed road outlines")
    if edges:
        lane_union = shapely.union_all([ln.polygon for ln in lanes.values()])
        region = shapely.union_all([region, edge_cells(lane_union, edges)])
        derived.append(f"drivable area up to {len(edges)} open road edges")
    if not (rings or edges or areas):
        missing.append("drivable_areas")
        derived.append("drivable area = the lanes")
    drivable = tuple(DrivableArea(f"drivable:{i}", r) for i, r in enumerate(saved_rings(region)))
    notes = {"derived": derived, "missing": missing, "dropped": dropped}
    return MapData(lanes=lanes, crosswalks=tuple(crosswalks), drivable_areas=drivable), notes


def _light_state(value) -> LightState:
    text = str(value).upper()
    for words, state in LIGHT_WORDS:
        if any(w in text for w in words):
            return state
    return LightState.UNKNOWN


def _read_lights(states: dict, map_data: MapData, lo: int, hi: int, ts, grid, on_grid: bool) -> dict:
    """Lane id -> light state per frame (F,), for lights whose lane is in the map."""
    out = {}
    for s in states.values():
        lane = str(s.get("lane", ""))
        if s.get("type", "TRAFFIC_LIGHT") != "TRAFFIC_LIGHT" or lane not in map_data.lanes:
            continue
        seq = [_light_state(v) for v in s["state"]["object_state"]]
        if not on_grid:  # hold the last sample
            idx = np.clip(np.searchsorted(ts, grid, side="right") - 1, 0, len(seq) - 1)
            seq = [seq[i] for i in idx]
        seq = seq[lo:hi] + [LightState.UNKNOWN] * max(0, hi - lo - len(seq[lo:hi]))
        out[lane] = tuple(seq)
    return out


# ------------------------------------------------------------------- export


def export_scenarionet(scene: Scene, path: str | Path) -> None:
    """Write a scene as a ScenarioNet-style pickle (plain dicts and numpy arrays only).

    Poses are box centres (dataset ``coplanner``, so the reader shifts nothing); lanes carry their
    boundaries as ``left_boundary`` / ``right_boundary`` and connectivity as exit/entry lanes.
    Written atomically (temporary file renamed into place).
    """
    path = Path(path)
    f = scene.num_frames
    ts = np.arange(f) * scene.dt

    def state(agent: Agent) -> dict:
        tr = agent.track
        return {
            "position": np.concatenate([tr.xy, np.zeros((f, 1))], -1),
            "heading": tr.heading.copy(),
            "velocity": tr.velocity.copy(),
            "valid": tr.valid.astype(float),
            "length": np.full((f, 1), agent.length),
            "width": np.full((f, 1), agent.width),
            "height": np.full((f, 1), 1.5),
        }

    tracks = {"ego": {"type": "VEHICLE", "state": state(scene.ego), "metadata": {"object_id": "ego"}}}
    for a in scene.agents:
        tracks[a.id] = {
            "type": EXPORT_TYPES.get(a.type, "TRAFFIC_OBJECT"),
            "state": state(a),
            "metadata": {"object_id": a.id},
        }
    features = {}
    for ln in scene.map.lanes.values():
        features[ln.id] = {
            "type": "LANE_SURFACE_STREET",
            "polyline": ln.centerline.copy(),
            "left_boundary": ln.left_boundary.copy(),
            "right_boundary": ln.right_boundary.copy(),
            "exit_lanes": list(ln.successors),
            "entry_lanes": list(ln.predecessors),
            "is_intersection": ln.is_connector,
            **({"speed_limit_kmh": ln.speed_limit * 3.6} if ln.speed_limit else {}),
        }
    for cw in scene.map.crosswalks:
        features[f"crosswalk:{cw.id}"] = {"type": "CROSSWALK", "polygon": cw.polygon.copy()}
    for da in scene.map.drivable_areas:
        features[f"drivable:{da.id}"] = {"type": "DRIVABLE_AREA", "polygon": da.polygon.copy()}
    lights = {
        f"light:{lane}": {
            "type": "TRAFFIC_LIGHT",
            "lane": lane,
            "state": {"object_state": [EXPORT_LIGHTS[s] for s in seq]},
            "stop_point": np.append(scene.map.lanes[lane].centerline[-1], 0.0),
        }
        for lane, seq in scene.traffic_lights.items()
    }
    keep = ("name", "description", "source", "license")
    data = {
        "id": scene.name,
        "version": "coplanner-export-1",
        "length": f,
        "metadata": {
            "dataset": "coplanner",
            "id": scene.name,
            "scenario_id": scene.name,
            "sdc_id": "ego",
            "ts": ts,
            "sample_rate": scene.dt,
            "coordinate": "right-handed",
            "coplanner_metadata": {k: scene.metadata[k] for k in keep if k in scene.metadata},
        },
        "tracks": tracks,
        "dynamic_map_states": lights,
        "map_features": features,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(pickle.dumps(data, protocol=4))
    tmp.replace(path)
