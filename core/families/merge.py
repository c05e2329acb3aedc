"""Family "merge": the ego comes up an on-ramp and merges into a dense main lane.

Map: a two-lane main road (lanes ``<seg>0`` right, ``<seg>1`` left), an on-ramp ``ramp`` joining an
acceleration lane ``Baux`` that runs beside ``B0`` (same roadblock) and ends. Decision (kind
"yield_or_go", agent "key"): the main-lane car nearest the ego slows by 2.5-4 m/s for ~3 s to let the
ego in ahead of it, or keeps its speed (the ego merges behind it).
p(yield) = sigmoid(0.2 (lead - 1) + 0.5 dv) with lead = how far the ego is ahead of that car along the
road at the start frame (m; negative: behind) and dv = the ego's speed minus its speed (m/s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..datatypes import AgentType
from . import scaffold
from .common import (
    START_FRAME,
    Chooser,
    FamilyOutput,
    agent,
    build_road,
    speed_at,
    vehicle_size,
)
from .expert import LaneChange, StopPoint, plan_expert
from .motion import SpeedChange, integrate, speed_profile, track_on_ref
from .outcomes import sigmoid
from .roads import bezier, lane_from_centerline, lane_on_ref, link, make_ref, ref_from_polyline

KIND = "yield_or_go"
OUTCOMES = ("yield", "go")
YIELD_ROOM_M = 15.0  # [m] a yielding key car falls back this far behind the ego before it speeds up again


@dataclass(frozen=True)
class Params:
    lane_width: float  # [m]
    curvature: float  # [1/m] of the main road
    main_speed: float  # [m/s] main-lane traffic
    limit_margin: float  # [m/s] speed limit above the traffic speed
    ramp_angle: float  # [rad] between ramp and main road where the ramp starts
    ramp_length: float  # [m]
    aux_length: float  # [m] acceleration lane
    ego_dv: float  # [m/s] ego speed on the ramp minus the main speed
    lead_m: float  # [m] ego ahead of the key car along the road at the start frame
    reach_s: float  # [s] ego time from the start frame to the acceleration lane, after the decision
    front_gap_s: float  # [s] bumper gap of the key car's leader ahead of it / main speed
    rear_gap_s: float  # [s] gap behind the key car / main speed
    platoon_gap_s: tuple[float, float]  # [s] range of the other main-lane gaps
    yield_dv: float  # [m/s] speed drop of a yielding key car
    decision_delay_s: float  # [s]
    n_left: int  # cars in the left main lane
    bg_seed: int


def sample(rng: np.random.Generator) -> Params:
    v = float(rng.uniform(9.0, 14.0))
    return Params(
        lane_width=float(rng.uniform(3.5, 3.8)),
        curvature=float(rng.choice([0.0, 1.0]) * rng.uniform(-1 / 500, 1 / 500)),
        main_speed=v,
        limit_margin=float(rng.uniform(1.5, 3.5)),
        ramp_angle=float(rng.uniform(np.radians(8), np.radians(22))),
        ramp_length=float(rng.uniform(70, 100)),
        aux_length=float(rng.uniform(170, 230)),
        ego_dv=float(rng.uniform(-1.5, 1.5)),
        lead_m=float(rng.uniform(-14.0, 8.0)),
        reach_s=float(rng.uniform(0.8, 2.0)),
        front_gap_s=float(rng.uniform(1.5, 2.0)),
        rear_gap_s=float(rng.uniform(2.9, 3.6)),
        platoon_gap_s=(1.2, 2.2),
        yield_dv=float(rng.uniform(2.5, 4.0)),
        decision_delay_s=float(rng.uniform(0.5, 2.0)),
        **scaffold.background(rng, n_left=(0, 4)),
    )


def probability(f: dict) -> float:
    return sigmoid(0.2 * (f["ego_lead_m"] - 1.0) + 0.5 * f["rel_speed_mps"])


def build(p: Params, choose: Chooser, num_frames: int) -> FamilyOutput:
    rng = np.random.default_rng(p.bg_seed)
    F, S = num_frames, START_FRAME
    w = p.lane_width
    limit = p.main_speed + p.limit_margin
    ref = make_ref((0.0, 0.0), float(rng.uniform(-np.pi, np.pi)), [(200, 0.0), (300, p.curvature), (200, 0.0)])
    s_a0 = 160.0  # acceleration lane start on the main road
    s_a1 = s_a0 + p.aux_length
    road = build_road(ref, 2, w, [s_a0, p.aux_length, ref.length - s_a1], limit)
    lanes = dict(road.lanes)
    lanes["Baux"] = lane_on_ref(ref, "Baux", s_a0, s_a1, -w, w, limit, "rbB")
    # ramp: leaves at ramp_angle to the right of the road and ends tangent at the acceleration lane
    end = ref.to_world(s_a0, -w)
    h_end = float(ref.heading_at(s_a0))
    chord = p.ramp_length
    h0 = h_end + p.ramp_angle  # heading towards the road (the ramp comes from the right)
    start = end - chord * np.array([np.cos(h_end + p.ramp_angle / 2), np.sin(h_end + p.ramp_angle / 2)])
    ramp_c = bezier(start, h0, end, h_end, chord / 3, chord / 3, n=int(chord / 2))
    lanes["ramp"] = lane_from_centerline("ramp", ramp_c, w, limit, "rbramp")
    pairs = [(a, b) for a in lanes for b in lanes[a].successors] + [("ramp", "Baux")]
    lanes = link(lanes, pairs)
    # ego path: ramp, then the acceleration lane extended along the road
    ramp_ref = ref_from_polyline(ramp_c)
    path = ref_from_polyline(np.concatenate([ramp_c, ref.polyline(s_a0, ref.length, -w, 1.0)[1:]]))
    L_ramp = ramp_ref.length
    v_e = p.main_speed + p.ego_dv
    dec = scaffold.decision_frame(p.decision_delay_s)
    # ego at the start frame: it reaches the acceleration lane reach_s after the decision
    to_aux = v_e * ((dec - S) * 0.1 + p.reach_s)
    s_ego_path = L_ramp - to_aux  # path s at the start frame
    s_equiv = s_a0 - to_aux  # the same point measured along the main road
    key = scaffold.KeyAgent("key", AgentType.VEHICLE, vehicle_size(rng, 0.1))
    key_size = key.size
    s_key = s_equiv - p.lead_m
    v_m = p.main_speed
    tracks = {}
    for o in OUTCOMES:
        # a yielding car slows for a while, then resumes the traffic speed
        # ... long enough to drop ~15 m behind the ego's position (ramp time 1.5 dv / peak 1.5 m/s^2)
        ramp_s = 1.5 * p.yield_dv / 1.5
        hold_s = max(3.0, (YIELD_ROOM_M + max(-p.lead_m, 0.0)) / p.yield_dv - ramp_s)
        back = dec + int(round((ramp_s + hold_s) * 10))
        ch = (SpeedChange(dec, v_m - p.yield_dv, 1.5), SpeedChange(back, v_m, 1.0)) if o == "yield" else ()
        tracks[o] = track_on_ref(ref, integrate(speed_profile(F, S, v_m, 0.0, ch), S, s_key), np.zeros(F))
    others = []
    t = np.arange(F)
    # main-lane platoon: the key car's leader and follower at the sampled gaps, then denser traffic
    ahead, behind = [], []
    s_front = s_key + key_size[0] / 2
    for j in range(4):
        size = vehicle_size(rng, 0.15)
        gap = (p.front_gap_s if j == 0 else float(rng.uniform(*p.platoon_gap_s))) * v_m
        s = s_front + gap + size[0] / 2
        ahead.append(
            agent(f"main_ahead{j}", AgentType.VEHICLE, size, track_on_ref(ref, s + v_m * (t - S) * 0.1, np.zeros(F)))
        )
        s_front = s + size[0] / 2
    s_back = s_key - key_size[0] / 2
    for j in range(3):
        size = vehicle_size(rng, 0.15)
        gap = (p.rear_gap_s if j == 0 else float(rng.uniform(*p.platoon_gap_s))) * v_m
        s = s_back - gap - size[0] / 2
        behind.append(
            agent(f"main_behind{j}", AgentType.VEHICLE, size, track_on_ref(ref, s + v_m * (t - S) * 0.1, np.zeros(F)))
        )
        s_back = s - size[0] / 2
    others += ahead + behind
    s = s_equiv + float(rng.uniform(-60, 20))
    for j in range(p.n_left):
        v = min(v_m + float(rng.uniform(0.5, 2.5)), limit)
        others.append(
            agent(
                f"left{j}",
                AgentType.VEHICLE,
                vehicle_size(rng, 0.2),
                track_on_ref(ref, s + v * (t - S) * 0.1, np.full(F, w)),
            )
        )
        s += float(rng.uniform(35, 60))
    s0 = s_ego_path - v_e * S * 0.1
    lc = LaneChange(offset=w, s_min=L_ramp + 8.0, duration_s=4.0, lane_half_width=w / 2)
    stops = (StopPoint(L_ramp + p.aux_length - 3.0, until_lane_change=True),)
    speed_limit = np.full_like(path.s, limit)
    task = scaffold.ego_tasks(
        path, s0, v_e, speed_limit, key, others, stops=stops, lane_change=lc, cruise=v_m + 0.5, anticipate_cut_ins=False
    )

    pre = plan_expert(task(tracks["go"], S + 1))
    ego_equiv = s_a0 - (L_ramp - float(pre.s[S]))
    feats = {
        "ego_lead_m": ego_equiv - s_key,
        "rel_speed_mps": float(pre.v[S]) - speed_at(tracks["go"], S),
        "ego_to_merge_m": L_ramp - float(pre.s[S]),
        "front_gap_s": p.front_gap_s,
        "rear_gap_s": p.rear_gap_s,
    }
    prob = probability(feats)
    outcome, decision = scaffold.decide(choose, prob, KIND, key, tracks, feats)
    runs = {o: plan_expert(task(tracks[o], F)) for o in OUTCOMES}
    problems = scaffold.unfinished(runs, num_frames, "ego never merged")
    return FamilyOutput(
        lanes=lanes,
        route_hint=("ramp", "Baux", "B0", "C0"),
        description=(
            f"On-ramp merge ({np.degrees(p.ramp_angle):.0f} deg ramp, {p.aux_length:.0f} m acceleration lane) into "
            f"a dense main lane at {v_m:.1f} m/s; the main-lane car beside the ego "
            f"{'slows down and lets it in' if outcome == 'yield' else 'keeps going, so the ego merges behind it'} "
            f"(p(yield) = {prob:.2f})."
        ),
        **scaffold.outcome_fields(p, key, tracks, others, runs, outcome, decision, problems),
    )
