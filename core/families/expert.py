"""The logged expert: an IDM-style planner along a fixed path that reacts to the agents' logged tracks.

The expert is causal: at frame k it sees the agents' states at k only, extrapolated at constant
velocity (CV) for cut-ins and conflicts. So its motion before an agent's decision is the same for
every outcome, and afterwards it reacts to what the agent visibly does.

Path frame: arc length ``s`` along ``EgoTask.path`` and left-positive offset ``d``. The ego's
lateral offset is ``nudge(s)`` (a preset function of s, e.g. around a parked car) plus the
lane-change offset (a quintic in time, started when the target lane has a gap).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ..datatypes import DT, Agent, LightState, Track
from .motion import quintic, track_from_xy
from .perception import agents_in_path
from .roads import RoadRef


@dataclass(frozen=True)
class ExpertConfig:
    accel_max: float = 1.4  # [m/s^2] IDM maximum acceleration a
    decel_comf: float = 2.0  # [m/s^2] IDM comfortable deceleration b
    decel_max: float = 3.9  # [m/s^2] hard limit (nuPlan comfort bound is 4.05)
    jerk_max: float = 2.8  # [m/s^3] acceleration rate limit (nuPlan bound 4.13)
    stop_jerk: float = 2.2  # [m/s^3] brake release rate when coming to a stop
    headway_s: float = 1.6  # [s] IDM time headway T
    min_gap: float = 3.0  # [m] IDM standstill gap s0
    delta: float = 4.0  # IDM free-road exponent
    lat_accel_max: float = 2.2  # [m/s^2] curvature speed limit sqrt(a_lat / kappa)
    anticipation_decel: float = 0.8  # [m/s^2] how early the desired speed drops before a slower section
    speed_margin: float = 0.4  # [m/s] stay this far below the speed limit
    lat_margin: float = 0.5  # [m] corridor half width beyond both half widths (leaders)
    conflict_lat_margin: float = 0.45  # [m] same, for crossing / oncoming agents
    cut_in_horizon_s: float = 2.0  # [s] CV look-ahead that makes an entering agent a leader
    conflict_horizon_s: float = 12.0  # [s] CV look-ahead for crossing agents
    commit_speed: float = 3.0  # [m/s] inside a conflict zone above this speed the ego clears it
    conflict_zone_horizon_s: float = 14.0  # [s] CV look-ahead that sets the zone's extent along the path
    conflict_zone_reach: float = 160.0  # [m] ... but at most this far
    conflict_samples: int = 64  # at most this many points sampled along each agent's CV line ...
    conflict_spacing: float = 2.5  # [m] ... about this far apart
    conflict_every: int = 3  # [frames] conflict predictions are refreshed this often (cost)
    conflict_margin_s: float = 1.5  # [s] required separation in time at a conflict zone
    conflict_stop_gap: float = 1.5  # [m] stop this far before a conflict zone
    yellow_stop_decel: float = 2.8  # [m/s^2] stop for yellow if this decel suffices ...
    yellow_margin_s: float = 0.5  # [s] ... or if the line would not be passed this long before the red
    stop_line_gap: float = 0.8  # [m] front bumper stops this far before a stop line
    lc_front_headway_s: float = 1.15  # [s] gap to the target-lane leader needed to start a lane change
    lc_rear_headway_s: float = 0.6  # [s] gap to the target-lane follower (at its speed)
    lc_rear_closing_s: float = 3.0  # [s] extra rear gap per m/s the follower is faster (~ the manoeuvre)
    lc_min_speed: float = 4.0  # [m/s] no lane change slower than this (heading would swing)
    lc_min_gap: float = 4.0  # [m]
    lc_min_window: float = 3.0  # [m] a target gap must leave the ego this much room to aim for
    lc_drop_back_speed: float = 4.0  # [m/s] to fall back into a gap, drive this much slower than its front car
    lc_drop_back_gain: float = 0.3  # [1/s] speed deficit per m the gap lies behind
    lc_predict_s: float = 2.0  # [s] CV look-ahead when choosing the target gap
    lc_yield_speed_drop: float = 0.2  # [m/s] a target-lane car this much slower than the ego, and slower
    # than the ego's own-lane leader, is yielding: wait for the gap to open instead of dropping back


@dataclass(frozen=True)
class StopPoint:
    """A point on the path the ego must not pass: always (states None) or while its light says so."""

    s: float  # [m] along the path
    states: tuple[LightState, ...] | None = None
    until_lane_change: bool = False  # e.g. the end of an acceleration lane


@dataclass(frozen=True)
class LaneChange:
    """Change lanes by ``offset`` [m] (left positive) once s >= s_min and the target lane has a gap."""

    offset: float
    s_min: float  # [m]
    duration_s: float  # [s]
    lane_half_width: float  # [m] target-lane membership: |d - offset| < this
    need_slow_leader: bool = False  # only change when the own-lane leader is slower than wanted
    slow_margin: float = 1.5  # [m/s]
    look_ahead: float = 60.0  # [m] a slow leader within this gap triggers the change
    adapt_from: float | None = None  # [m] from here on the ego adjusts its speed to the chosen gap (None: s_min)


@dataclass(frozen=True)
class EgoTask:
    """Everything the expert needs: path, initial state at frame 0, limits, agents, stops."""

    path: RoadRef
    s0: float  # [m] at frame 0
    v0: float  # [m/s] at frame 0
    speed_limit: np.ndarray  # (P,) [m/s] on path.s
    agents: tuple[Agent, ...]
    length: float  # [m] ego box
    width: float  # [m]
    stops: tuple[StopPoint, ...] = ()
    nudge: np.ndarray | None = None  # (P,) [m] preset lateral offset on path.s
    lane_change: LaneChange | None = None
    num_frames: int = 171
    cruise: float | None = None  # [m/s] the driver's preferred speed (None: the speed limit)
    anticipate_cut_ins: bool = True  # False where lanes converge (a ramp), which would look like cut-ins
    path_frame_prediction: bool = True  # CV in path coordinates (roads) or in the world (intersections)
    cache: dict | None = field(default=None, compare=False)  # conflict arrays per agent track, across runs


@dataclass(frozen=True)
class ExpertResult:
    track: Track
    s: np.ndarray  # (F,) [m]
    v: np.ndarray  # (F,) [m/s]
    d: np.ndarray  # (F,) [m] lateral offset
    lane_change_frame: int | None
    notes: list[str] = field(default_factory=list)


def desired_speed(path: RoadRef, limit: np.ndarray, cfg: ExpertConfig) -> np.ndarray:
    """(P,) speed that respects the limit and curvature ahead, braking gently (anticipation_decel) before."""
    kappa = np.abs(np.gradient(path.heading, path.s))
    kappa = np.convolve(kappa, np.ones(5) / 5, mode="same")
    allow = np.minimum(limit - cfg.speed_margin, np.sqrt(cfg.lat_accel_max / np.maximum(kappa, 1e-6)))
    q = allow**2 + 2 * cfg.anticipation_decel * path.s
    return np.sqrt(np.maximum(np.minimum.accumulate(q[::-1])[::-1] - 2 * cfg.anticipation_decel * path.s, 0.0))


def _time_to_cover(dist: float, v: float, v_cap: float, a: float) -> float:
    """Time to travel dist [m] from speed v accelerating at a up to v_cap."""
    if dist <= 0:
        return 0.0
    v_cap = max(v_cap, 0.5)
    t1 = max(v_cap - v, 0.0) / a
    d1 = v * t1 + 0.5 * a * t1 * t1
    if dist <= d1:
        return (-v + math.sqrt(v * v + 2 * a * dist)) / a
    return t1 + (dist - d1) / v_cap


def plan_expert(task: EgoTask, cfg: ExpertConfig = ExpertConfig()) -> ExpertResult:
    """Simulate the expert over all frames (F = task.num_frames); returns its box-centre track."""
    path, F = task.path, task.num_frames
    tree = cKDTree(path.xy)
    ag = agents_in_path(task, tree, cfg)
    A = len(task.agents)
    limit = task.speed_limit if task.cruise is None else np.minimum(task.speed_limit, task.cruise + cfg.speed_margin)
    v_des_grid = desired_speed(path, limit, cfg)
    v_lim_grid = desired_speed(path, task.speed_limit, cfg)
    # the desired speed on a uniform 0.5 m grid, so the loop can index it instead of calling np.interp
    ps0, ds = float(path.s[0]), 0.5
    s_uniform = np.arange(ps0, float(path.s[-1]) + ds, ds)
    v_des_list = np.interp(s_uniform, path.s, v_des_grid).tolist()
    n_grid = len(v_des_list)
    ps = path.s
    half_l, half_w = task.length / 2, task.width / 2
    lc = task.lane_change
    a_max, b, T, s0, delta = cfg.accel_max, cfg.decel_comf, cfg.headway_s, cfg.min_gap, cfg.delta
    sqrt_ab = 2 * math.sqrt(a_max * b)
    jerk = cfg.jerk_max * DT

    # frames until each stop's light next turns red (for the yellow decision)
    stop_red_in = {}
    for stop in task.stops:
        if stop.states is not None:
            red = np.array([st is LightState.RED for st in stop.states])
            idx = np.arange(len(red))
            nxt = np.where(red, idx, len(red) + 1000)
            stop_red_in[id(stop)] = (np.minimum.accumulate(nxt[::-1])[::-1] - idx).tolist()
    s_out, v_out, off_out = np.zeros(F), np.zeros(F), np.zeros(F)
    s_e, v_e, a_prev = task.s0, task.v0, 0.0
    lc_frame: int | None = None
    notes: list[str] = []
    for k in range(F):
        s_out[k], v_out[k] = s_e, v_e
        off = 0.0 if lc_frame is None else lc.offset * float(quintic((k - lc_frame) * DT / lc.duration_s))
        off_out[k] = off
        if k == F - 1:
            break
        u = min(max((s_e - ps0) / ds, 0.0), n_grid - 1.000001)  # uniform grid: interpolate by hand
        i0 = int(u)
        v0 = v_des_list[i0] + (u - i0) * (v_des_list[i0 + 1] - v_des_list[i0])
        front = s_e + half_l
        # 1. leaders: aligned agents in (or entering) the corridor ahead
        gap_best, v_lead = math.inf, 0.0  # nearest obstacle (for the lane-change trigger)
        obs: list[tuple[float, float]] = []  # (gap, speed) of every obstacle; IDM takes the most restrictive
        sk, dk, vsk, vdk, alk = ag.s[k], ag.d[k], ag.vs[k], ag.vd[k], ag.aligned[k]
        lanes = (off,) if lc_frame is None or k - lc_frame >= lc.duration_s / DT else (off, lc.offset)
        for j in range(A):
            if not alk[j] or sk[j] <= s_e:
                continue
            thr = half_w + ag.width[j] / 2 + cfg.lat_margin
            d_pred = dk[j] + vdk[j] * cfg.cut_in_horizon_s if task.anticipate_cut_ins else dk[j]
            hit = False
            for lane_off in lanes:
                lo, hi = min(dk[j], d_pred), max(dk[j], d_pred)
                if hi > lane_off - thr and lo < lane_off + thr:
                    hit = True
            if hit:
                gap = sk[j] - s_e - half_l - ag.length[j] / 2
                obs.append((gap, max(vsk[j], 0.0)))
                if gap < gap_best:
                    gap_best, v_lead = gap, max(vsk[j], 0.0)
        # 2. crossing / oncoming agents: yield unless one side clearly passes first
        for j in range(A):
            if alk[j] or ag.tin[k][j] == math.inf:
                continue
            z0, z1 = ag.z0[k][j], ag.z1[k][j]
            if s_e - half_l > z1:
                continue  # passed
            if ag.tin[k][j] == 0.0:
                if z0 < front - 0.5:
                    continue  # beside or behind the ego's front
                gap = z0 - front - cfg.conflict_stop_gap  # in the path right now: wait for it
                obs.append((gap, 0.0))
                if gap < gap_best:
                    gap_best, v_lead = gap, 0.0
                continue
            if front > z0 - 0.3 and v_e > cfg.commit_speed:
                continue  # already committed inside the zone at speed: clear it
            t_in = _time_to_cover(z0 - front, v_e, v0, a_max)
            t_out = _time_to_cover(z1 - (s_e - half_l), v_e, v0, a_max)
            if t_out + cfg.conflict_margin_s < ag.tin[k][j] or ag.tout[k][j] + cfg.conflict_margin_s < t_in:
                continue
            if front > z0 - 0.3:
                obs.append((0.1, 0.0))  # crawled into the zone: hold here
                gap_best, v_lead = min(gap_best, 0.1), 0.0
                continue
            gap = z0 - front - cfg.conflict_stop_gap
            obs.append((gap, 0.0))
            if gap < gap_best:
                gap_best, v_lead = gap, 0.0
        # 3. stop lines (red, or yellow when stopping is comfortable) and lane ends
        for stop in task.stops:
            if front > stop.s - 0.2 or (stop.until_lane_change and lc_frame is not None):
                continue
            gap = stop.s - front - cfg.stop_line_gap
            if stop.states is not None:
                st = stop.states[k]
                if st is LightState.GREEN or st is LightState.UNKNOWN:
                    continue
                if st is LightState.YELLOW:
                    # go through only if stopping would be harsh and the line is reached before the red
                    t_red = stop_red_in[id(stop)][k] * DT
                    harsh = v_e * v_e > 2 * cfg.yellow_stop_decel * max(gap, 0.01)
                    if harsh and (gap + cfg.stop_line_gap) / max(v_e, 0.1) < t_red - cfg.yellow_margin_s:
                        continue
            obs.append((gap, 0.0))
            if gap < gap_best:
                gap_best, v_lead = gap, 0.0
        # 4. lane change: choose the target-lane gap nearest to where the ego will be, start once inside it
        if lc is not None and lc_frame is None and s_e >= (lc.s_min if lc.adapt_from is None else lc.adapt_from):
            reason = not lc.need_slow_leader or (gap_best < lc.look_ahead and v_lead < v0 - lc.slow_margin)
            if reason:
                cars = sorted(
                    (j for j in range(A) if sk[j] != math.inf and abs(dk[j] - lc.offset) < lc.lane_half_width),
                    key=lambda j: -sk[j],
                )  # front to back
                tau = cfg.lc_predict_s
                s_pred = s_e + v_e * tau
                best, best_cost, inside = None, math.inf, False
                for i in range(len(cars) + 1):
                    fj = cars[i - 1] if i > 0 else None
                    rj = cars[i] if i < len(cars) else None
                    lo = hi = None
                    if rj is not None:
                        vr = max(vsk[rj], 0.0)
                        need = max(
                            cfg.lc_min_gap, cfg.lc_rear_headway_s * vr + cfg.lc_rear_closing_s * max(vr - v_e, 0.0)
                        )
                        lo = sk[rj] + ag.length[rj] / 2 + half_l + need
                    if fj is not None:
                        need = max(cfg.lc_min_gap, cfg.lc_front_headway_s * v_e)
                        hi = sk[fj] - ag.length[fj] / 2 - half_l - need
                    if (lo is None or s_e >= lo) and (hi is None or s_e <= hi):
                        inside = True
                        break
                    lo_p = -math.inf if lo is None else lo + max(vsk[rj], 0.0) * tau
                    hi_p = math.inf if hi is None else hi + max(vsk[fj], 0.0) * tau
                    if hi_p - lo_p < cfg.lc_min_window:
                        continue
                    cost = max(lo_p - s_pred, s_pred - hi_p, 0.0)
                    if cost < best_cost:
                        best, best_cost = (fj, hi, rj, lo), cost
                if inside and v_e >= cfg.lc_min_speed and s_e >= lc.s_min:
                    lc_frame = k
                elif best is not None and best[2] is not None and best[3] > s_e and gap_best > lc.look_ahead:
                    # the gap is ahead and the own lane is free: catch up with it (within the speed limit)
                    faster = min(cfg.lc_drop_back_gain * (best[3] - s_e) + 0.3, cfg.lc_drop_back_speed)
                    v0 = max(v0, min(float(np.interp(s_e, ps, v_lim_grid)), vsk[best[2]] + faster))
                elif best is not None and best[0] is not None and best[1] < s_e:
                    # the gap is behind: fall back to it, matching its speed as we get there
                    slower = min(cfg.lc_drop_back_gain * (s_e - best[1]) + 0.3, cfg.lc_drop_back_speed)
                    v0 = min(v0, max(vsk[best[0]] - slower, 0.0))
        # 5. IDM with a rate-limited acceleration
        a_free = a_max * (1 - (v_e / max(v0, 0.1)) ** delta) if v_e <= v0 else -min(b, 2.0 * (v_e - v0))
        a_cmd = a_free
        for gap, vl in obs:
            s_star = s0 + max(0.0, v_e * T + v_e * (v_e - vl) / sqrt_ab)
            a_cmd = min(a_cmd, a_max * (1 - (s_star / max(gap, 0.1)) ** 2))
        # release the brake in time to reach a = 0 exactly when v = 0: |a| <= sqrt(2 j v)
        a_cmd = max(a_cmd, -math.sqrt(2 * cfg.stop_jerk * v_e))
        a = min(max(a_cmd, a_prev - jerk, -cfg.decel_max), a_prev + jerk, a_max)
        v_next = v_e + a * DT
        if v_next < 0:
            v_next, a = 0.0, -v_e / DT
        s_e += 0.5 * (v_e + v_next) * DT
        v_e, a_prev = v_next, a
    nudge = task.nudge if task.nudge is not None else np.zeros_like(ps)
    d = np.interp(s_out, ps, nudge) + off_out
    xy = path.to_world(s_out, d)
    track = track_from_xy(xy, path.heading_at(s_out))
    return ExpertResult(track, s_out, v_out, d, lc_frame, notes)
