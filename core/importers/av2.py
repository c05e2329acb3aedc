"""Argoverse 2 logs -> ``Scene``: sensor logs and motion-forecasting scenarios.

Sensor log folder: ``annotations.feather`` (cuboids in the ego frame, ~10 Hz with jitter),
``city_SE3_egovehicle.feather`` (ego poses in the city frame, dense) and
``map/log_map_archive_*.json``. Forecasting folder: ``scenario_*.parquet`` (tracks at exactly
10 Hz, no sizes; the ego is track ``AV``) and ``log_map_archive_*.json``.

AV2's egovehicle frame has its origin at the centre of the rear axle (av2-api docs, "ego-vehicle
reference frame"), so ego poses are shifted forward by ``EgoSpec.rear_axle_to_center`` to our box
centre. The ego box itself is our EgoSpec (nuPlan's Pacifica), not AV2's Ford Fusion.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import shapely

from ..datatypes import DT, Agent, AgentType, Crosswalk, DrivableArea, EgoSpec, Lane, MapData
from ..geometry import rear_axle_to_center
from .common import (
    DEFAULT_CONFIG,
    ImportConfig,
    ImporterError,
    assemble_scene,
    grid_index,
    interpolate_poses,
    make_track,
    midline,
    resample_n,
)
from .drivable import repair, saved_rings

LICENSE = "CC BY-NC-SA 4.0, Argoverse 2, Argo AI"
MAX_COORD = 1e6  # [m] any number in a table or map beyond this is damage, not a city (scenarios/FORMAT.md)
EGO_CATEGORY = "EGO_VEHICLE"  # scenario-mining annotations also hold a cuboid of the recording car

# AV2 sensor cuboid categories -> our agent types (anything unlisted is static)
SENSOR_TYPES = {
    **dict.fromkeys(
        (
            "REGULAR_VEHICLE",
            "LARGE_VEHICLE",
            "BUS",
            "BOX_TRUCK",
            "TRUCK",
            "TRUCK_CAB",
            "VEHICULAR_TRAILER",
            "SCHOOL_BUS",
            "ARTICULATED_BUS",
            "RAILED_VEHICLE",
            "MESSAGE_BOARD_TRAILER",
        ),
        AgentType.VEHICLE,
    ),
    **dict.fromkeys(("PEDESTRIAN", "OFFICIAL_SIGNALER", "STROLLER", "WHEELCHAIR"), AgentType.PEDESTRIAN),
    **dict.fromkeys(("BICYCLIST", "MOTORCYCLIST", "WHEELED_RIDER"), AgentType.CYCLIST),
}
# AV2 forecasting object_type -> (our type, size category for the defaults)
FORECAST_TYPES = {
    "vehicle": (AgentType.VEHICLE, "vehicle"),
    "bus": (AgentType.VEHICLE, "bus"),
    "pedestrian": (AgentType.PEDESTRIAN, "pedestrian"),
    "cyclist": (AgentType.CYCLIST, "cyclist"),
    "motorcyclist": (AgentType.CYCLIST, "motorcyclist"),
    "riderless_bicycle": (AgentType.STATIC, "riderless_bicycle"),
}


@dataclass(frozen=True)
class Av2Config:
    lane_types: tuple[str, ...] = ("VEHICLE", "BUS")  # BIKE lanes are not for the ego; left out
    ego_track_id: str = "AV"  # forecasting: the ego's track id
    common: ImportConfig = DEFAULT_CONFIG


def import_av2(path: str | Path, cfg: Av2Config = Av2Config()):
    """Import an AV2 sensor-log folder or forecasting-scenario folder (detected) as a ``Scene``."""
    path = Path(path)
    if not path.exists():
        raise ImporterError(path, "no such file or folder")
    if path.is_file():
        path = path.parent
    if (path / "annotations.feather").exists():
        return _import_sensor(path, cfg)
    if sorted(path.glob("scenario_*.parquet")):
        return _import_forecasting(path, cfg)
    raise ImporterError(
        path, "not an AV2 log: expected annotations.feather (sensor) or scenario_*.parquet (forecasting)"
    )


# ------------------------------------------------------------------- readers


def _read_table(file: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Columns of a feather / parquet file as numpy arrays; any read problem is an ImporterError."""
    import pyarrow as pa  # lazy: pyarrow (0.15 s of every `import` and `benchmark` start-up otherwise)

    if not file.exists():
        raise ImporterError(file, "file not found")
    try:
        if file.suffix == ".parquet":
            import pyarrow.parquet as pq  # lazy: pyarrow

            table = pq.read_table(file)
        else:
            import pyarrow.feather as feather  # lazy: pyarrow

            table = feather.read_table(file)
        table.validate(full=True)  # damaged offsets would otherwise crash the process when read
    except (pa.ArrowException, OSError, ValueError) as err:
        raise ImporterError(file, f"unreadable {file.suffix[1:]} file ({type(err).__name__}: {err})") from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise ImporterError(file, f"missing columns {', '.join(missing)}")
    try:  # decoding a damaged column fails here, not at read_table
        out = {c: table.column(c).to_numpy(zero_copy_only=False) for c in columns}
    except (pa.ArrowException, OSError, ValueError, TypeError) as err:
        raise ImporterError(file, f"unreadable {file.suffix[1:]} column ({type(err).__name__}: {err})") from None
    for c, v in out.items():  # NaN or absurd numbers would pass through and break the saved scene
        if v.dtype.kind == "f" and not (np.isfinite(v).all() and (np.abs(v) <= MAX_COORD).all()):
            bad = int(np.flatnonzero(~(np.isfinite(v) & (np.abs(v) <= MAX_COORD)))[0])
            raise ImporterError(file, f"column {c}: row {bad} holds {v[bad]!r} (expected a finite value within 1e6)")
    return out


def _find_map(folder: Path) -> Path:
    files = sorted(folder.glob("log_map_archive_*.json")) + sorted((folder / "map").glob("log_map_archive_*.json"))
    if not files:
        raise ImporterError(folder, "no map: expected log_map_archive_*.json (or map/log_map_archive_*.json)")
    return files[0]


def _xy(points: list[dict]) -> np.ndarray:
    xy = np.array([[p["x"], p["y"]] for p in points], float).reshape(-1, 2)
    if not (np.isfinite(xy).all() and (np.abs(xy) <= MAX_COORD).all()):
        raise ValueError(
            f"a point {xy[~np.isfinite(xy).all(1) | (np.abs(xy) > MAX_COORD).any(1)][0]} is not finite or beyond 1e6 m"
        )
    return xy


def read_map(file: Path, cfg: Av2Config = Av2Config()) -> MapData:
    """AV2 vector map -> MapData (lanes resampled, connectors at intersections, default speeds)."""
    try:
        raw = json.loads(file.read_text(encoding="utf-8"))
        segments = raw.get("lane_segments") or {}
        c = cfg.common
        kept = {str(k): s for k, s in segments.items() if s.get("lane_type", "VEHICLE") in cfg.lane_types}
        if not kept:
            raise ImporterError(file, f"the map has no lanes of type {'/'.join(cfg.lane_types)}")
        roadblocks = _roadblocks(kept)
        lanes = {}
        for lane_id, s in kept.items():
            left, right = _xy(s["left_lane_boundary"]), _xy(s["right_lane_boundary"])
            if len(left) < 2 or len(right) < 2:
                continue
            if s.get("centerline"):  # forecasting maps carry one: keep it, resample all three alike
                centre = _xy(s["centerline"])
                n = max(len(midline(left, right, c.point_spacing)[0]), 2)
                centre, left, right = resample_n(centre, n), resample_n(left, n), resample_n(right, n)
            else:
                centre, left, right = midline(left, right, c.point_spacing)
            connector = bool(s.get("is_intersection", False))
            lanes[lane_id] = Lane(
                id=lane_id,
                centerline=centre,
                left_boundary=left,
                right_boundary=right,
                successors=tuple(str(x) for x in s.get("successors", []) if str(x) in kept),
                predecessors=tuple(str(x) for x in s.get("predecessors", []) if str(x) in kept),
                speed_limit=c.connector_speed_limit if connector else c.lane_speed_limit,
                type="connector" if connector else "lane",
                roadblock=roadblocks[lane_id],
            )
        # successors may name a lane dropped above for degenerate geometry
        lanes = {
            k: replace(
                ln,
                successors=tuple(x for x in ln.successors if x in lanes),
                predecessors=tuple(x for x in ln.predecessors if x in lanes),
            )
            for k, ln in lanes.items()
        }
        # the map's drivable areas and every lane strip, repaired into rings valid as saved
        polys = [
            repair(shapely.Polygon(_xy(a["area_boundary"])))
            for a in (raw.get("drivable_areas") or {}).values()
            if len(a["area_boundary"]) >= 3
        ]
        region = shapely.union_all(polys + [ln.polygon for ln in lanes.values()])
        areas = tuple(DrivableArea(f"drivable:{i}", r) for i, r in enumerate(saved_rings(region)))
        # a crossing is two parallel edges in the same direction: close the ring via the reversed second
        walks = tuple(
            Crosswalk(str(k), np.concatenate([_xy(w["edge1"]), _xy(w["edge2"])[::-1]]))
            for k, w in (raw.get("pedestrian_crossings") or {}).items()
        )
    except ImporterError:
        raise
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as err:
        raise ImporterError(file, f"malformed AV2 map ({type(err).__name__}: {err})") from None
    if not lanes:
        raise ImporterError(file, "the map has no lanes")
    return MapData(lanes=lanes, crosswalks=walks, drivable_areas=areas)


def _roadblocks(segments: dict[str, dict]) -> dict[str, str]:
    """Lanes linked by left/right neighbours share a roadblock (named by its smallest id)."""
    parent = {k: k for k in segments}

    def find(k):
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for k, s in segments.items():
        for key in ("left_neighbor_id", "right_neighbor_id"):
            other = s.get(key)
            if other is not None and str(other) in parent:
                a, b = find(k), find(str(other))
                parent[max(a, b)] = min(a, b)
    return {k: find(k) for k in segments}


# ------------------------------------------------------------------- sensor log


def _quat_to_matrix(qw, qx, qy, qz) -> np.ndarray:
    """(M, 3, 3) rotations of unit quaternions (M,) in AV2's scalar-first order."""
    from scipy.spatial.transform import Rotation  # lazy: scipy (0.3 s of every `import` start-up otherwise)

    return Rotation.from_quat(np.stack([qx, qy, qz, qw], -1)).as_matrix()


def _yaw(rot: np.ndarray) -> np.ndarray:
    """Heading (M,) of rotations (M, 3, 3): the direction of the body x axis in the ground plane."""
    return np.arctan2(rot[:, 1, 0], rot[:, 0, 0])


def _ego_poses_at(times_ns: np.ndarray, ego: dict[str, np.ndarray], file: Path):
    """City-frame ego rotation (M, 3, 3) and translation (M, 3) at times_ns (M,).

    Annotation stamps coincide with ego-pose stamps in AV2, so this is an exact lookup there; other
    times are interpolated (slerp for the rotation, linear for the translation).
    """
    from scipy.spatial.transform import Rotation, Slerp  # lazy: scipy

    t = ego["timestamp_ns"].astype(np.int64)
    order = np.argsort(t, kind="stable")
    t, keep = np.unique(t[order], return_index=True)
    idx = order[keep]
    if len(t) < 2:
        raise ImporterError(file, f"the ego is missing: {len(t)} ego pose(s), need at least 2")
    lo, hi = times_ns.min(), times_ns.max()
    if lo < t[0] or hi > t[-1]:
        raise ImporterError(
            file, f"the ego poses ({t[0]}..{t[-1]} ns) do not cover the requested times ({lo}..{hi} ns)"
        )
    rel = (t - t[0]) * 1e-9  # [s] float64 keeps ns precision only relative to a nearby origin
    q = np.stack([ego["qx"][idx], ego["qy"][idx], ego["qz"][idx], ego["qw"][idx]], -1)
    rots = Slerp(rel, Rotation.from_quat(q))((times_ns - t[0]) * 1e-9).as_matrix()
    trans = np.stack([np.interp((times_ns - t[0]) * 1e-9, rel, ego[k][idx]) for k in ("tx_m", "ty_m", "tz_m")], -1)
    return rots, trans


def _import_sensor(folder: Path, cfg: Av2Config):
    c = cfg.common
    ann_file = folder / "annotations.feather"
    ego_file = folder / "city_SE3_egovehicle.feather"
    ann_cols = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "qw", "qx", "qy", "qz")
    ann = _read_table(ann_file, ann_cols + ("tx_m", "ty_m", "tz_m"))
    ego = _read_table(ego_file, ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"))
    map_file = _find_map(folder)
    map_data = read_map(map_file, cfg)
    if len(ann["timestamp_ns"]) == 0:
        raise ImporterError(ann_file, "no annotations")
    if len(ego["timestamp_ns"]) == 0:
        raise ImporterError(ego_file, "the ego is missing: no ego poses")

    # 1. The 10 Hz grid starts at the first sweep and stays where ego poses exist.
    ts = ann["timestamp_ns"].astype(np.int64)
    ego_start, ego_end = int(ego["timestamp_ns"].min()), int(ego["timestamp_ns"].max())
    t0 = max(int(ts.min()), ego_start)  # sweeps before the first ego pose cannot be placed in the world
    num_frames = int(np.floor((min(int(ts.max()), ego_end) - t0) * 1e-9 / DT + 0.5)) + 1
    grid_ns = t0 + np.rint(np.arange(num_frames) * DT * 1e9).astype(np.int64)
    grid_ns = np.minimum(grid_ns, ego_end)

    # 2. Ego: rear axle -> box centre, on the grid.
    spec = EgoSpec()
    rots, trans = _ego_poses_at(grid_ns, ego, ego_file)
    ego_heading = _yaw(rots)
    ego_center = rear_axle_to_center(trans[:, :2], ego_heading, spec.rear_axle_to_center)

    # 3. Boxes: ego frame -> city frame with the ego pose of the same timestamp, then snapped.
    #    The ego's own cuboid (scenario-mining files) is the ego, not an agent: dropped.
    frame = grid_index((ts - t0) * 1e-9, 0.0, c.snap_tolerance)
    is_ego = ann["category"].astype(str) == EGO_CATEGORY
    ok = (frame >= 0) & (frame < num_frames) & (ts >= ego_start) & (ts <= ego_end) & ~is_ego
    r_ego, t_ego = _ego_poses_at(ts[ok], ego, ego_file)
    box_t = np.stack([ann[k][ok] for k in ("tx_m", "ty_m", "tz_m")], -1)  # (M, 3)
    world_xy = (np.einsum("mij,mj->mi", r_ego, box_t) + t_ego)[:, :2]
    r_box = _quat_to_matrix(ann["qw"][ok], ann["qx"][ok], ann["qy"][ok], ann["qz"][ok])
    world_heading = _yaw(r_ego @ r_box)
    agents = _tracks_from_rows(
        ids=ann["track_uuid"][ok],
        frame=frame[ok],
        xy=world_xy,
        heading=world_heading,
        num_frames=num_frames,
        type_of=lambda cat: SENSOR_TYPES.get(str(cat), AgentType.STATIC),
        categories=ann["category"][ok],
        sizes=np.stack([ann["length_m"][ok], ann["width_m"][ok]], -1),
        cfg=c,
    )

    log_id = _log_id(map_file, folder)
    city = map_file.stem.split("____")[-1].split("_")[0] if "____" in map_file.stem else "unknown"
    meta = {
        "name": f"av2-sensor-{log_id[:8]}",
        "description": f"Argoverse 2 sensor log {log_id} ({city}), {num_frames * DT:.1f} s at 10 Hz",
        "source": f"argoverse2-sensor:{log_id}",
        "license": LICENSE,
        "dataset": "argoverse2-sensor",
        "dataset_id": log_id,
        "city": city,
        "missing": ["traffic_lights", "speed_limits", "stop_lines", "route"],
        "defaults": _defaults(c, sizes=False),
        "derived": ["centerlines (boundary midlines)", "route (lanes along the logged ego path)", "velocities"],
        "dropped": {EGO_CATEGORY: int(len(np.unique(ann["track_uuid"][is_ego].astype(str))))} if is_ego.any() else {},
    }
    return assemble_scene(ann_file.parent, map_data, ego_center, ego_heading, agents, meta, spec=spec, cfg=c)


def _log_id(map_file: Path, folder: Path) -> str:
    stem = map_file.stem.removeprefix("log_map_archive_")
    return stem.split("____")[0] if stem else folder.name


def _defaults(c: ImportConfig, sizes: bool) -> dict:
    out = {
        "speed_limit_lane_mps": c.lane_speed_limit,
        "speed_limit_connector_mps": c.connector_speed_limit,
        "ego": "EgoSpec (nuPlan Pacifica); AV2 ego poses are rear-axle, shifted to the box centre",
    }
    if sizes:
        out["sizes_m"] = {k: list(v) for k, v in c.type_sizes.items()}
    return out


def _tracks_from_rows(ids, frame, xy, heading, num_frames, type_of, categories, sizes, cfg, velocity=None):
    """Group per-row samples (M,) into agents on the grid; frames without a row are invalid."""
    uniq, inverse = np.unique(ids.astype(str), return_inverse=True)
    agents = []
    for k, agent_id in enumerate(uniq):
        rows = np.flatnonzero(inverse == k)
        rows = rows[np.unique(frame[rows], return_index=True)[1]]  # one row per frame
        f = frame[rows]
        track_xy = np.zeros((num_frames, 2))
        track_h = np.zeros(num_frames)
        valid = np.zeros(num_frames, bool)
        track_xy[f], track_h[f], valid[f] = xy[rows], heading[rows], True
        vel = None
        if velocity is not None:
            vel = np.zeros((num_frames, 2))
            vel[f] = velocity[rows]
        length, width = np.median(sizes[rows], axis=0)
        agents.append(
            Agent(
                id=str(agent_id),
                type=type_of(categories[rows[0]]),
                length=float(length),
                width=float(width),
                track=make_track(track_xy, track_h, valid, vel, cfg.velocity_smoothing_frames),
            )
        )
    return agents


# ------------------------------------------------------------------- forecasting scenario


def _import_forecasting(folder: Path, cfg: Av2Config):
    c = cfg.common
    file = sorted(folder.glob("scenario_*.parquet"))[0]
    cols = ("track_id", "object_type", "timestep", "position_x", "position_y", "heading", "velocity_x", "velocity_y")
    t = _read_table(file, cols + ("scenario_id", "city"))
    map_data = read_map(_find_map(folder), cfg)
    if len(t["timestep"]) == 0:
        raise ImporterError(file, "no track rows")
    step = t["timestep"].astype(int)
    # timesteps are already the 10 Hz grid (exactly 0.1 s apart): they index frames directly
    ids = t["track_id"].astype(str)
    xy = np.stack([t["position_x"], t["position_y"]], -1).astype(float)
    vel = np.stack([t["velocity_x"], t["velocity_y"]], -1).astype(float)
    heading = t["heading"].astype(float)

    # 1. Ego: the AV track, rear axle -> box centre; it must cover every frame.
    is_ego = ids == cfg.ego_track_id
    if not is_ego.any():
        raise ImporterError(file, f"the ego is missing: no track {cfg.ego_track_id!r}")
    ego_steps = step[is_ego]
    order = np.argsort(ego_steps)
    lo, hi = int(ego_steps.min()), int(ego_steps.max())
    grid = np.arange(lo, hi + 1)
    ego_xy, ego_h = interpolate_poses(ego_steps[order].astype(float), xy[is_ego][order], heading[is_ego][order], grid)
    spec = EgoSpec()
    ego_center = rear_axle_to_center(ego_xy, ego_h, spec.rear_axle_to_center)

    # 2. Agents: source headings and velocities, per-category default sizes (the file has none).
    rows = ~is_ego & (step >= lo) & (step <= hi)
    types = t["object_type"].astype(str)
    size_cat = np.array([FORECAST_TYPES.get(o, (AgentType.STATIC, "static"))[1] for o in types[rows]])
    sizes = np.array([c.size_for(s) for s in size_cat]).reshape(-1, 2)
    agents = _tracks_from_rows(
        ids=ids[rows],
        frame=step[rows] - lo,
        xy=xy[rows],
        heading=heading[rows],
        num_frames=len(grid),
        type_of=lambda o: FORECAST_TYPES.get(str(o), (AgentType.STATIC, "static"))[0],
        categories=types[rows],
        sizes=sizes,
        cfg=c,
        velocity=vel[rows],
    )
    scenario_id = str(t["scenario_id"][0])
    city = str(t["city"][0])
    meta = {
        "name": f"av2-forecasting-{scenario_id[:8]}",
        "description": f"Argoverse 2 motion-forecasting scenario {scenario_id} ({city}), {len(grid) * DT:.1f} s",
        "source": f"argoverse2-forecasting:{scenario_id}",
        "license": LICENSE,
        "dataset": "argoverse2-forecasting",
        "dataset_id": scenario_id,
        "city": city,
        "source_current_frame": 49 - lo,  # AV2's "now" (end of the 5 s past); ours is frame 20
        "missing": ["traffic_lights", "speed_limits", "stop_lines", "route", "box_sizes"],
        "defaults": _defaults(c, sizes=True),
        "derived": ["route (lanes along the logged ego path)", "ego velocity"],
    }
    return assemble_scene(file, map_data, ego_center, ego_h, agents, meta, spec=spec, cfg=c)
