"""Family "cut_in": a car in the neighbouring lane, slightly ahead, may cut in front of the ego.

Decision (kind "cut_in_or_stay"): the car crosses into the ego lane (2.5-4 s lane change) or drifts
back to its lane centre. p(cut_in) = sigmoid(5 (drift - 0.35) + 1.5 (thw - 1.8) + 0.4 (dv - 1)) with
drift = its lateral offset towards the ego lane at the start frame (m), thw = the bumper gap from the
ego's front to its rear divided by the ego speed (s), dv = its speed minus the ego's (m/s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..datatypes import AgentType
from . import scaffold
from .common import EGO, START_FRAME, Chooser, FamilyOutput, agent, shoulder_cyclists, speed_at, vehicle_size
from .expert import plan_expert
from .motion import LateralMove, integrate, lateral_profile, smoothstep, speed_profile, track_on_ref
from .outcomes import sigmoid

KIND = "cut_in_or_stay"
OUTCOMES = ("cut_in", "stay")


@dataclass(frozen=True)
class Params(scaffold.RoadParams):
    v_ego: float  # [m/s] at frame 0
    dv: float  # [m/s] cutter speed - ego speed
    gap_s: float  # [s] nominal bumper gap ahead of the ego / ego speed at the start frame
    drift_m: float  # [m] lateral drift towards the ego lane during the history
    decision_delay_s: float  # [s]
    lc_duration_s: float  # [s] of the cut-in
    far_leader: bool  # a car far ahead in the ego lane
    n_behind: int  # cars behind the cutter in its lane
    n_cyclists: int  # on the shoulder beside the ego lane
    bg_seed: int


def sample(rng: np.random.Generator) -> Params:
    limit = float(rng.choice([13.4, 15.6, 17.9, 20.1]))
    return Params(
        **scaffold.road_draws(rng, limit, (3.4, 3.8), 1 / 300),
        v_ego=float(rng.uniform(8.0, limit - 1.0)),
        dv=float(rng.uniform(0.0, 3.0)),
        gap_s=float(rng.uniform(1.1, 2.6)),
        drift_m=float(rng.uniform(0.0, 0.7)),
        decision_delay_s=float(rng.uniform(0.5, 2.5)),
        lc_duration_s=float(rng.uniform(2.5, 4.0)),
        far_leader=bool(rng.random() < 0.5),
        n_behind=int(rng.integers(0, 3)),
        n_cyclists=int(rng.random() < 0.3),
        **scaffold.background(rng),
    )


def probability(f: dict) -> float:
    return sigmoid(5.0 * (f["drift_m"] - 0.35) + 1.5 * (f["thw_s"] - 1.8) + 0.4 * (f["rel_speed_mps"] - 1.0))


def build(p: Params, choose: Chooser, num_frames: int) -> FamilyOutput:
    rng = np.random.default_rng(p.bg_seed)
    F, S = num_frames, START_FRAME
    w = p.lane_width
    ref, road = scaffold.bent_road(rng, p, (100, 250, 300), 2, [210, 210, 230])
    cutter = scaffold.KeyAgent("cutter", AgentType.VEHICLE, vehicle_size(rng, 0.1))
    size = cutter.size
    s_ego_start, s0 = scaffold.ego_start(p.v_ego)
    v_c = min(p.v_ego + p.dv, p.speed_limit - 0.3)
    s_c = s_ego_start + EGO.length / 2 + p.gap_s * p.v_ego + size[0] / 2
    dec = scaffold.decision_frame(p.decision_delay_s)
    s_track = integrate(np.full(F, v_c), S, s_c)
    hist = w - p.drift_m * smoothstep(np.arange(F) / S)
    tracks = {}
    for o in OUTCOMES:
        move = LateralMove(dec, 0.0, p.lc_duration_s) if o == "cut_in" else LateralMove(dec, w, 2.0)
        d = np.where(np.arange(F) < dec, hist, lateral_profile(F, hist[dec], (move,)))
        tracks[o] = track_on_ref(ref, s_track, d)
    agents = []
    if p.far_leader:
        v = float(rng.uniform(p.v_ego - 1.0, p.speed_limit - 0.5))
        s = s_ego_start + float(rng.uniform(3.5, 5.0)) * max(p.v_ego, v) + 30
        agents.append(
            agent(
                "lead",
                AgentType.VEHICLE,
                vehicle_size(rng, 0.2),
                track_on_ref(ref, integrate(speed_profile(F, S, v), S, s), np.zeros(F)),
            )
        )
    for j in range(p.n_behind):  # followers of the cutter in its lane, a little slower
        s = s_c - (j + 1) * float(rng.uniform(22, 32))
        track = track_on_ref(ref, integrate(np.full(F, v_c - 0.3), S, s), np.full(F, w))
        agents.append(agent(f"adj{j}", AgentType.VEHICLE, vehicle_size(rng, 0.15), track))
    agents += shoulder_cyclists(rng, ref, p.n_cyclists, -w / 2 - 0.9, s_ego_start, F)
    limit = np.full_like(ref.s, p.speed_limit)
    task = scaffold.ego_tasks(ref, s0, p.v_ego, limit, cutter, agents, cruise=p.v_ego)
    pre = plan_expert(task(tracks["stay"], S + 1))
    v_e = float(pre.v[S])
    feats = {
        "drift_m": float(w - hist[S]),
        "gap_m": s_c - float(pre.s[S]) - (EGO.length + size[0]) / 2,
        "rel_speed_mps": speed_at(tracks["stay"], S) - v_e,
        "thw_s": (s_c - float(pre.s[S]) - (EGO.length + size[0]) / 2) / max(v_e, 0.1),
        "ego_speed_mps": v_e,
    }
    prob = probability(feats)
    outcome, decision = scaffold.decide(choose, prob, KIND, cutter, tracks, feats)
    egos = {o: plan_expert(task(tracks[o], F)).track for o in OUTCOMES}
    return FamilyOutput(
        lanes=road.lanes,
        route_hint=road.lane_chain(),
        description=(
            f"Two-lane road ({p.speed_limit:.1f} m/s limit): a car {feats['gap_m']:.0f} m ahead in the left lane, "
            f"drifting {feats['drift_m']:.2f} m towards the ego lane, "
            f"{'cuts in front of the ego' if outcome == 'cut_in' else 'stays in its lane'} (p(cut_in) = {prob:.2f})."
        ),
        **scaffold.outcome_fields(p, cutter, tracks, agents, egos, outcome, decision),
    )
