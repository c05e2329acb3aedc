"""Family "lane_change": the ego changes lanes to overtake a slow leader; a car in the target lane
alongside it either lets it in or speeds up and passes first.

Decision (kind "yield_or_go", agent "rear"): the target-lane car slows below the slow leader's speed (by at
least 1.5 m/s; the ego merges in front of it) or speeds up by 2-3.5 m/s (the ego merges behind it).
p(yield) = sigmoid(0.3 (gap - 7) - (dv - 1)) with gap = the ego's rear bumper ahead of that car's front
bumper (m) and dv = its speed minus the ego's (m/s), both at the start frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..datatypes import AgentType
from . import scaffold
from .common import EGO, START_FRAME, Chooser, FamilyOutput, agent, speed_at, vehicle_size
from .expert import LaneChange, plan_expert
from .motion import SpeedChange, integrate, speed_profile, track_on_ref
from .outcomes import sigmoid

KIND = "yield_or_go"
OUTCOMES = ("yield", "go")


@dataclass(frozen=True)
class Params(scaffold.RoadParams):
    v_ego: float  # [m/s] cruise speed
    slow_dv: float  # [m/s] how much slower the leader is
    slow_gap: float  # [m] bumper gap to the slow leader at the start frame
    rear_gap: float  # [m] ego rear bumper ahead of the target-lane car's front bumper at the start frame
    rear_dv: float  # [m/s] target-lane car speed minus the ego's
    yield_dv: float  # [m/s] speed drop of a yielding car
    go_dv: float  # [m/s] speed gain of a car that goes
    decision_delay_s: float  # [s]
    lc_duration_s: float  # [s]
    n_ahead: int  # cars far ahead in the target lane
    bg_seed: int


def sample(rng: np.random.Generator) -> Params:
    limit = float(rng.choice([13.4, 15.6, 17.9, 20.1]))
    v = float(rng.uniform(10.0, limit - 1.0))
    return Params(
        **scaffold.road_draws(rng, limit, (3.4, 3.8), 1 / 300),
        v_ego=v,
        slow_dv=float(rng.uniform(2.5, 5.0)),
        slow_gap=float(rng.uniform(40.0, 60.0)),
        rear_gap=float(rng.uniform(2.0, 12.0)),
        rear_dv=float(rng.uniform(0.0, min(2.0, limit - 0.3 - v))),
        yield_dv=float(rng.uniform(1.5, 2.5)),
        go_dv=float(rng.uniform(2.0, 3.5)),
        decision_delay_s=float(rng.uniform(0.5, 2.0)),
        lc_duration_s=float(rng.uniform(4.0, 5.0)),
        **scaffold.background(rng, n_ahead=(0, 3)),
    )


def probability(f: dict) -> float:
    return sigmoid(0.3 * (f["rear_gap_m"] - 7.0) - 1.0 * (f["rear_rel_speed_mps"] - 1.0))


def build(p: Params, choose: Chooser, num_frames: int) -> FamilyOutput:
    rng = np.random.default_rng(p.bg_seed)
    F, S = num_frames, START_FRAME
    w = p.lane_width
    ref, road = scaffold.bent_road(rng, p, (100, 250, 300), 2, [210, 210, 230])
    s_ego_start, s0 = scaffold.ego_start(p.v_ego)
    slow_size = vehicle_size(rng, 0.35)
    v_slow = p.v_ego - p.slow_dv
    s_slow = s_ego_start + EGO.length / 2 + p.slow_gap + slow_size[0] / 2
    slow = agent(
        "slow", AgentType.VEHICLE, slow_size, track_on_ref(ref, integrate(np.full(F, v_slow), S, s_slow), np.zeros(F))
    )
    rear = scaffold.KeyAgent("rear", AgentType.VEHICLE, vehicle_size(rng, 0.1))
    rear_size = rear.size
    v_rear = p.v_ego + p.rear_dv
    s_rear = s_ego_start - EGO.length / 2 - p.rear_gap - rear_size[0] / 2
    dec = scaffold.decision_frame(p.decision_delay_s)
    tracks = {}
    for o in OUTCOMES:
        # yielding: fall back to the slow lane's speed, opening a gap; going: pull clearly ahead
        target = (
            min(v_slow - 1.0, v_rear - p.yield_dv)
            if o == "yield"
            else min(max(v_rear, p.v_ego) + p.go_dv, p.speed_limit)
        )
        v = speed_profile(F, S, v_rear, 0.0, (SpeedChange(dec, target, 2.0 if o == "yield" else 1.5),))
        tracks[o] = track_on_ref(ref, integrate(v, S, s_rear), np.full(F, w))
    others = [slow]
    s = s_ego_start + float(rng.uniform(45, 70))
    for j in range(p.n_ahead):  # target-lane traffic ahead, a little faster than the ego
        v = min(p.v_ego + float(rng.uniform(0.5, 2.0)), p.speed_limit)
        others.append(
            agent(
                f"ahead{j}",
                AgentType.VEHICLE,
                vehicle_size(rng, 0.15),
                track_on_ref(ref, integrate(np.full(F, v), S, s), np.full(F, w)),
            )
        )
        s += float(rng.uniform(35, 60))
    # a follower far behind the deciding car, so that the ego's merge behind it needs a real gap check
    v_f = p.v_ego - float(rng.uniform(0.0, 1.5))
    others.append(
        agent(
            "follower",
            AgentType.VEHICLE,
            vehicle_size(rng, 0.15),
            track_on_ref(ref, integrate(np.full(F, v_f), S, s_rear - float(rng.uniform(60, 90))), np.full(F, w)),
        )
    )
    limit = np.full_like(ref.s, p.speed_limit)
    # the ego starts its lane change only once the deciding car has shown its choice
    s_reveal = s_ego_start + p.v_ego * ((dec - S) * 0.1 + 0.5)
    lc = LaneChange(offset=w, s_min=s_reveal, duration_s=p.lc_duration_s, lane_half_width=w / 2, need_slow_leader=True)
    task = scaffold.ego_tasks(ref, s0, p.v_ego, limit, rear, others, lane_change=lc, cruise=p.v_ego)

    pre = plan_expert(task(tracks["go"], S + 1))
    v_e = float(pre.v[S])
    feats = {
        "rear_gap_m": float(pre.s[S]) - EGO.length / 2 - s_rear - rear_size[0] / 2,
        "rear_rel_speed_mps": speed_at(tracks["go"], S) - v_e,
        "slow_gap_m": s_slow - float(pre.s[S]) - (EGO.length + slow_size[0]) / 2,
        "ego_speed_mps": v_e,
    }
    prob = probability(feats)
    outcome, decision = scaffold.decide(choose, prob, KIND, rear, tracks, feats)
    runs = {o: plan_expert(task(tracks[o], F)) for o in OUTCOMES}
    problems = scaffold.unfinished(runs, num_frames, "ego never changed lanes")
    hint = (
        road.lane_id(0, 0),
        road.lane_id(0, 1),
        road.lane_id(1, 0),
        road.lane_id(1, 1),
        road.lane_id(2, 0),
        road.lane_id(2, 1),
    )
    return FamilyOutput(
        lanes=road.lanes,
        route_hint=hint,
        description=(
            f"Two-lane road ({p.speed_limit:.1f} m/s limit): the ego changes lanes to pass a leader "
            f"{p.slow_dv:.1f} m/s slower; the car beside it in the left lane "
            f"{'slows and lets it in' if outcome == 'yield' else 'speeds up, so the ego merges behind it'} "
            f"(p(yield) = {prob:.2f})."
        ),
        **scaffold.outcome_fields(p, rear, tracks, others, runs, outcome, decision, problems),
    )
