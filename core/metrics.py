"""nuPlan closed-loop score (CLS, docs/spec/pdm-and-cls.md §4) on a recorded run (``SimLog``), metric by metric.

    S = prod(multipliers) * (5 EP + 5 TTC + 4 SL + 2 C) / 16,
    multipliers: no_ego_at_fault_collisions, drivable_area_compliance, ego_is_making_progress,
                 driving_direction_compliance

``compute_metrics(log) -> MetricsResult``; ``aggregate(results)`` is the plain mean over scenarios
(equal to nuPlan's type-weighted aggregation, spec §4.1). ``METRICS`` is the registry by name.

Documented simplifications:
* ego_progress_along_expert_route projects ego and expert box centres onto the expert's driven path
  polyline (expert centres over the run) instead of nuPlan's roadblock baselines with hand-over logic;
* lane assignment (corners, centre) is polygon containment on lanes and connectors (lanes first,
  connectors only where no lane holds the point; the centre picks the smallest heading error), without
  nuPlan's previous-frame candidate caching;
* connectivity for "in common or connected lane" (§4.3) accepts a successor link in either direction.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import shapely

from .collision import (
    COLLISION_TYPES,
    FRONT_ANGLE,
    REAR_ANGLE,
    bearing,
    classify,
    close_pairs,
    is_at_fault,
    obb_intersect,
)
from .comfort import NUPLAN_COMFORT, ComfortConfig, comfort_checks, is_comfortable
from .datatypes import AgentType, SimLog, StateIndex
from .geometry import arc_length, box_corners, project_to_polyline, wrap_angle


@dataclass(frozen=True)
class CLSConfig:
    drivable_tolerance: float = 0.3  # [m] an outside corner closer than this to the centre's lane is fine
    direction_window: int = 10  # [frames] past deltas in the sliding sum (plus the current one)
    direction_full: float = 2.0  # [m] |worst backwards progress| below this: 1
    direction_half: float = 6.0  # [m] below this: 0.5, else 0
    progress_threshold: float = 2.0  # [m] score_progress_threshold (config value, spec §4.2)
    making_progress_ratio: float = 0.2  # ego_is_making_progress threshold
    ttc_bound: float = 0.95  # [s] pass iff every frame's TTC exceeds this
    ttc_horizon: float = 3.0  # [s] projection horizon (steps 0.1 .. 2.9 s)
    ttc_step: float = 0.1  # [s]
    ttc_min_speed: float = 5e-3  # [m/s]
    speed_violation_scale: float = 2.23  # [m/s] max_overspeed_value_threshold
    collision_thresholds: tuple[int, int, int] = (0, 0, 1)  # VRU, vehicle, object (spec §4.2)
    comfort: ComfortConfig = NUPLAN_COMFORT
    weights: tuple[tuple[str, float], ...] = (
        ("ego_progress_along_expert_route", 5.0),
        ("time_to_collision_within_bound", 5.0),
        ("speed_limit_compliance", 4.0),
        ("ego_is_comfortable", 2.0),
    )
    multipliers: tuple[str, ...] = (
        "no_ego_at_fault_collisions",
        "drivable_area_compliance",
        "ego_is_making_progress",
        "driving_direction_compliance",
    )


@dataclass(frozen=True)
class MetricsResult:
    """metrics: name -> score in [0, 1]; score: the scenario's CLS in [0, 1]; details: per-metric
    diagnostics for the debugger (first collision frame / agent / type, worst TTC frame, ...)."""

    metrics: dict[str, float]
    score: float
    details: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------
# shared per-run geometry


class _Run:
    """Everything several metrics need, computed lazily once per log."""

    def __init__(self, log: SimLog, cfg: CLSConfig):
        st = np.asarray(log.ego_states, float)
        if st.ndim != 2 or len(st) < 2:
            raise ValueError(f"metrics: ego_states must be (n + 1 >= 2, STATE_DIM), got {st.shape}")
        if not np.isfinite(st).all():
            raise ValueError("metrics: ego_states contain NaN or infinite values")
        ag = log.agents
        if ag.xy.shape[0] != len(st):
            raise ValueError(f"metrics: agents cover {ag.xy.shape[0]} frames, ego_states {len(st)}")
        self.log, self.cfg, self.st = log, cfg, st
        self.map = log.scene.map
        self.dt = log.scene.dt
        spec = log.scene.ego_spec
        self.spec = spec
        self.heading = st[:, StateIndex.HEADING]
        self.rear = st[:, :2]
        self.centre = self.rear + spec.rear_axle_to_center * np.stack([np.cos(self.heading), np.sin(self.heading)], -1)
        self.corners = box_corners(self.centre, self.heading, spec.length, spec.width)  # (F, 4, 2)
        self.speed = np.hypot(st[:, StateIndex.VX], st[:, StateIndex.VY])
        self.lane_ids = self.map.lane_ids
        self.is_connector = np.array([self.map.lanes[i].is_connector for i in self.lane_ids], bool)

    @cached_property
    def contains(self) -> np.ndarray:
        """(L, F, 6) bool: lane l holds corner 0..3, the centre (4), the rear axle (5) at frame f."""
        pts = np.concatenate([self.corners, self.centre[:, None], self.rear[:, None]], 1).reshape(-1, 2)
        out = np.zeros((len(self.lane_ids), len(pts)), bool)
        for k, lane_id in enumerate(self.lane_ids):
            out[k] = shapely.contains_xy(self.map.lanes[lane_id].polygon, pts[:, 0], pts[:, 1])
        return out.reshape(len(self.lane_ids), len(self.st), 6)

    def point_lanes(self, f: int, j: int) -> set[str]:
        """Lanes holding point j at frame f: lanes first, connectors only where no lane holds it."""
        hold = self.contains[:, f, j]
        lanes = hold & ~self.is_connector
        pick = lanes if lanes.any() else hold
        return {self.lane_ids[i] for i in np.flatnonzero(pick)}

    @cached_property
    def centre_lane(self) -> list[str | None]:
        """Per frame, the lane/connector of the centre with the smallest heading error (None if none)."""
        out = []
        for f in range(len(self.st)):
            cands = self.point_lanes(f, 4)
            if not cands:
                out.append(None)
                continue

            def err(lane_id, f=f):
                c = self.map.lanes[lane_id].centerline
                s, _ = project_to_polyline(self.centre[f][None], c)
                k = int(np.clip(np.searchsorted(arc_length(c), s[0]) - 1, 0, len(c) - 2))
                d = c[k + 1] - c[k]
                return abs(wrap_angle(np.arctan2(d[1], d[0]) - self.heading[f]))

            out.append(min(sorted(cands), key=err))
        return out

    def _linked(self, a: set[str], b: set[str]) -> bool:
        for x in a:
            lane = self.map.lanes[x]
            if x in b or b & set(lane.successors) or b & set(lane.predecessors):
                return True
        return False

    @cached_property
    def in_common_lane(self) -> np.ndarray:
        """(F,) bool "in a common or connected lane/connector" (spec §4.3)."""
        out = np.zeros(len(self.st), bool)
        for f in range(len(self.st)):
            sets = [self.point_lanes(f, j) for j in range(4)]  # FL, RL, RR, FR
            if not all(sets):
                continue
            if set.intersection(*sets):
                out[f] = True
                continue
            fl, rl, rr, fr = sets
            out[f] = self._linked(rl, rr) and self._linked(fl, rr) and self._linked(fr, rl)
        return out

    @cached_property
    def in_intersection(self) -> np.ndarray:
        """(F,) bool: rear axle inside a lane connector (the INTERSECTION layer stand-in)."""
        return self.contains[self.is_connector, :, 5].any(0)

    @cached_property
    def agents(self):
        ag = self.log.agents
        types = list(ag.types)
        speed = np.hypot(ag.velocity[..., 0], ag.velocity[..., 1])  # (F, A)
        return {
            "ids": list(ag.ids),
            "types": types,
            "is_agent": np.array([t.is_dynamic for t in types], bool),
            "half": 0.5 * np.asarray(ag.sizes, float).reshape(-1, 2),
            "xy": np.asarray(ag.xy, float),
            "heading": np.asarray(ag.heading, float),
            "speed": speed,
            "valid": np.asarray(ag.valid, bool) & np.isfinite(ag.xy).all(-1),
        }

    @cached_property
    def collisions(self) -> list[dict]:
        """First contact of each track (spec §4.2): frame, agent, type, group, at_fault; in frame order."""
        a = self.agents
        n_a = len(a["ids"])
        if n_a == 0:
            return []
        half = a["half"]
        radius = np.hypot(half[:, 0], half[:, 1])
        e_r = 0.5 * np.hypot(self.spec.length, self.spec.width)
        close = (
            close_pairs(
                self.centre[:, None, 0], self.centre[:, None, 1], e_r, a["xy"][..., 0], a["xy"][..., 1], radius[None]
            )
            & a["valid"]
        )  # (F, A)  fmt: skip
        f, j = np.nonzero(close)
        e_half = (0.5 * self.spec.length, 0.5 * self.spec.width)
        hit = obb_intersect(self.centre[f], self.heading[f], *e_half, a["xy"][f, j], a["heading"][f, j],
                            half[j, 0], half[j, 1])  # fmt: skip
        f, j = f[hit], j[hit]
        seen, out = set(), []
        for k in np.lexsort((j, f)):
            if j[k] in seen:
                continue
            seen.add(j[k])
            fk, jk = f[k], j[k]
            code = int(classify(np.array(self.speed[fk]), self.rear[fk], self.heading[fk], self.centre[fk], e_half,
                                np.array(a["is_agent"][jk]), np.array(a["speed"][fk, jk]), a["xy"][fk, jk],
                                np.array(a["heading"][fk, jk]), half[jk]))  # fmt: skip
            fault = bool(is_at_fault(np.array(code), np.array(not self.in_common_lane[fk])))
            t = a["types"][jk]
            group = "vru" if t in (AgentType.PEDESTRIAN, AgentType.CYCLIST) else "vehicle" if t.is_dynamic else "object"
            out.append(
                {"frame": int(fk), "agent": a["ids"][jk], "index": int(jk), "type": COLLISION_TYPES[code].value,
                 "group": group, "at_fault": fault}
            )  # fmt: skip
        return out


# --------------------------------------------------------------------------------------------------
# metrics: each returns (score, details)


def no_ego_at_fault_collisions(run: _Run) -> tuple[float, dict]:
    """Prod over VRU / vehicle / object of max(0, 1 - n_g / (theta_g + 1)), each track counted once."""
    faults = [c for c in run.collisions if c["at_fault"]]
    groups = ("vru", "vehicle", "object")
    counts = {g: sum(c["group"] == g for c in faults) for g in groups}
    score = float(
        np.prod([max(0.0, 1.0 - counts[g] / (th + 1)) for g, th in zip(groups, run.cfg.collision_thresholds)])
    )
    first = faults[0] if faults else None
    return score, {
        "collisions": run.collisions,
        "at_fault_counts": counts,
        "first_collision_frame": first["frame"] if first else -1,
        "first_collision_agent": first["agent"] if first else "",
        "first_collision_type": first["type"] if first else "",
    }


def drivable_area_compliance(run: _Run) -> tuple[float, dict]:
    """0 if a corner is ever >= 0.3 m away from both the centre's lane and every drivable area (spec §4.2)."""
    m, tol = run.map, run.cfg.drivable_tolerance
    in_lane = run.contains[..., :4].any(0)  # (F, 4)
    areas = [shapely.make_valid(shapely.Polygon(d.polygon)) for d in m.drivable_areas]  # a bow-tie made valid
    if areas:
        union = shapely.union_all(areas)
        pts = run.corners.reshape(-1, 2)
        in_lane |= shapely.contains_xy(union, pts[:, 0], pts[:, 1]).reshape(in_lane.shape)
    far = np.zeros_like(in_lane)
    f_idx, c_idx = np.nonzero(~in_lane)
    for f, c in zip(f_idx, c_idx):
        p = shapely.Point(run.corners[f, c])
        lane = run.centre_lane[f]
        if lane is not None and shapely.distance(m.lanes[lane].polygon, p) < tol:
            continue
        far[f, c] = not (areas and shapely.distance(union, p) < tol)
    bad = np.flatnonzero(far.any(1))
    return (0.0 if len(bad) else 1.0), {"first_violation_frame": int(bad[0]) if len(bad) else -1}


def driving_direction_compliance(run: _Run) -> tuple[float, dict]:
    """Worst 1.1 s sliding sum of signed centre progress along the current lane's baseline (spec §4.2)."""
    lanes = run.centre_lane
    delta = np.zeros(len(lanes))
    prev_s = None
    for f, lane in enumerate(lanes):
        if lane is None:
            prev_s = None
            continue
        s = float(project_to_polyline(run.centre[f][None], run.map.lanes[lane].centerline)[0][0])
        if f > 0 and lanes[f - 1] == lane and prev_s is not None:
            delta[f] = s - prev_s
        prev_s = s
    w = run.cfg.direction_window + 1
    csum = np.concatenate([[0.0], np.cumsum(delta)])
    window = csum[1:] - csum[np.maximum(np.arange(1, len(csum)) - w, 0)]
    worst = abs(min(float(window.min()), 0.0))
    cfg = run.cfg
    score = 1.0 if worst < cfg.direction_full else 0.5 if worst < cfg.direction_half else 0.0
    return score, {"worst_backwards_progress_m": worst, "worst_frame": int(np.argmin(window))}


PATH_SPACING = 0.5  # [m] expert path points closer than this to the previous kept one are dropped


def _expert_ratio(run: _Run) -> tuple[float, dict]:
    """(ratio, details): min(1, max(E, 2) / max(X, 2)) along the expert's driven path, 0 if E < -2."""
    log, thr = run.log, run.cfg.progress_threshold
    tr = log.scene.ego.track
    sl = log.expert_frames
    xy, valid = tr.xy[sl], tr.valid[sl]
    xy = xy[valid & np.isfinite(xy).all(-1)]
    if len(xy) < 2:
        return 1.0, {"ego_progress_m": np.nan, "expert_progress_m": 0.0}
    # points at least PATH_SPACING apart: the jitter of a stopped car's localisation (real logs, ~1 cm)
    # must not set the direction that the extended end segment projects along
    keep, last = [0], xy[0]
    for i in range(1, len(xy)):
        if np.hypot(*(xy[i] - last)) >= PATH_SPACING:
            keep.append(i)
            last = xy[i]
    path = xy[keep]
    if len(path) < 2:  # the expert stood still: no route to compare with (ratio 1)
        return 1.0, {"ego_progress_m": np.nan, "expert_progress_m": 0.0}
    x_prog = float(arc_length(path)[-1])
    s, _ = project_to_polyline(run.centre[[0, -1]], path)
    e_prog = float(s[1] - s[0])
    ratio = 0.0 if e_prog < -thr else min(1.0, max(e_prog, thr) / max(x_prog, thr))
    return ratio, {"ego_progress_m": e_prog, "expert_progress_m": x_prog}


def ego_progress_along_expert_route(run: _Run) -> tuple[float, dict]:
    return _expert_ratio(run)


def ego_is_making_progress(run: _Run) -> tuple[float, dict]:
    ratio, details = _expert_ratio(run)
    return (1.0 if ratio >= run.cfg.making_progress_ratio else 0.0), {"ratio": ratio}


def time_to_collision_within_bound(run: _Run) -> tuple[float, dict]:
    """1 iff every frame's TTC (CV projection of ego and selected tracks, 0.1 .. 2.9 s) exceeds 0.95 s."""
    cfg, a = run.cfg, run.agents
    n_f, n_a = len(run.st), len(a["ids"])
    ttc = np.full(n_f, np.inf)
    first_contact = np.full(n_a, n_f)
    for c in run.collisions:
        first_contact[c["index"]] = c["frame"]
        if c["at_fault"]:
            ttc[c["frame"]] = 0.0  # spec §4.2 TTC step 2
    if n_a:
        frames = np.arange(n_f)
        ang = bearing(run.rear[:, None], run.heading[:, None], a["xy"])  # (F, A)
        risky = (~run.in_common_lane | run.in_intersection)[:, None]
        chosen = a["valid"] & (frames[:, None] < first_contact[None]) & (
            (ang < FRONT_ANGLE) | (risky & (ang <= REAR_ANGLE))
        )  # fmt: skip
        chosen &= (run.speed > cfg.ttc_min_speed)[:, None]
        f, j = np.nonzero(chosen)
        times = np.arange(1, int(round(cfg.ttc_horizon / cfg.ttc_step))) * cfg.ttc_step  # 0.1 .. 2.9
        e_dir = np.stack([np.cos(run.heading), np.sin(run.heading)], -1)
        a_dir = np.stack([np.cos(a["heading"]), np.sin(a["heading"])], -1)  # (F, A, 2)
        a_speed = np.where(a["is_agent"][None], a["speed"], 0.0)
        e_half = (0.5 * run.spec.length, 0.5 * run.spec.width)
        for t in times:
            if not len(f):
                break
            ec = run.centre[f] + (run.speed[f] * t)[:, None] * e_dir[f]
            ac = a["xy"][f, j] + (a_speed[f, j] * t)[:, None] * a_dir[f, j]
            hit = obb_intersect(ec, run.heading[f], *e_half, ac, a["heading"][f, j], a["half"][j, 0], a["half"][j, 1])
            np.minimum.at(ttc, f[hit], t)
            keep = ~np.isin(f, f[hit])  # the first overlap gives the frame's TTC
            f, j = f[keep], j[keep]
    bad = np.flatnonzero(ttc <= cfg.ttc_bound)
    return (0.0 if len(bad) else 1.0), {
        "ttc_s": ttc,
        "min_ttc_s": float(ttc.min()),
        "first_violation_frame": int(bad[0]) if len(bad) else -1,
    }


def _speed_limit(run: _Run, lane_id: str) -> float | None:
    lane = run.map.lanes[lane_id]
    if lane.speed_limit:
        return float(lane.speed_limit)
    if lane.is_connector:
        near = [run.map.lanes[i].speed_limit for i in lane.predecessors + lane.successors if i in run.map.lanes]
        near = [v for v in near if v]
        return float(max(near)) if near else None
    return None


def speed_limit_compliance(run: _Run) -> tuple[float, dict]:
    """max(0, 1 - sum(overspeed * dt) / (2.23 m/s * T_scenario)) over frames in a lane with a limit."""
    over = np.zeros(len(run.st))
    for f, lane in enumerate(run.centre_lane):
        limit = _speed_limit(run, lane) if lane is not None else None
        if limit is not None:
            over[f] = max(0.0, run.speed[f] - limit)
    duration = max((len(run.st) - 1) * run.dt, run.dt)
    score = max(0.0, 1.0 - over.sum() * run.dt / (run.cfg.speed_violation_scale * duration))
    return (1.0 if not over.any() else float(score)), {"overspeed_integral_m": float(over.sum() * run.dt)}


def ego_is_comfortable(run: _Run) -> tuple[float, dict]:
    """All six nuPlan comfort checks over the whole run (centre lon accel, SG windows 8 / 15 / 5)."""
    st = run.st
    checks = comfort_checks(
        st[None, :, StateIndex.AX], st[None, :, StateIndex.AY], st[None, :, StateIndex.HEADING],
        st[None, :, StateIndex.YAW_RATE], st[None, :, StateIndex.YAW_ACCEL], run.cfg.comfort, run.dt,
    )  # fmt: skip
    return float(is_comfortable(checks)[0]), {"checks": {k: bool(v[0]) for k, v in checks.items()}}


METRICS: dict[str, Callable[[_Run], tuple[float, dict]]] = {
    "no_ego_at_fault_collisions": no_ego_at_fault_collisions,
    "drivable_area_compliance": drivable_area_compliance,
    "driving_direction_compliance": driving_direction_compliance,
    "ego_is_making_progress": ego_is_making_progress,
    "ego_progress_along_expert_route": ego_progress_along_expert_route,
    "time_to_collision_within_bound": time_to_collision_within_bound,
    "speed_limit_compliance": speed_limit_compliance,
    "ego_is_comfortable": ego_is_comfortable,
}


def compute_metrics(log: SimLog, cfg: CLSConfig = CLSConfig()) -> MetricsResult:
    """Every CLS metric of a recorded run and the scenario score (spec §4.1). Raises ValueError on bad logs."""
    run = _Run(log, cfg)
    values, details = {}, {}
    for name, fn in METRICS.items():
        values[name], details[name] = fn(run)
    multi = float(np.prod([values[m] for m in cfg.multipliers]))
    wsum = sum(w for _, w in cfg.weights)
    score = multi * sum(w * values[m] for m, w in cfg.weights) / wsum
    return MetricsResult(values, float(score), details)


def aggregate(results) -> dict[str, float]:
    """Mean score and mean of each metric over scenarios (nuPlan's aggregation reduces to this, spec §4.1)."""
    results = list(results)
    if not results:
        return {"score": float("nan"), "num_scenarios": 0}
    out = {"score": float(np.mean([r.score for r in results])), "num_scenarios": len(results)}
    for name in METRICS:
        out[name] = float(np.mean([r.metrics[name] for r in results]))
    return out
