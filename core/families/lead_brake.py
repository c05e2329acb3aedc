"""Family "lead_brake": the ego follows a lead vehicle that may brake hard.

Decision (kind "brake_or_not"): the lead brakes hard (2.5-4 m/s^2, to a crawl or a stop) or keeps
its speed. p(brake) = sigmoid(4 (c - 0.3) + 0.8 (thw - 2.4)) with c = the lead's deceleration over
the last second of history (brake lights are on; m/s^2) and thw the ego's time headway (s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..datatypes import AgentType
from . import scaffold
from .common import EGO, START_FRAME, Chooser, FamilyOutput, agent, shoulder_cyclists, speed_at, vehicle_size
from .expert import plan_expert
from .motion import SpeedChange, integrate, speed_profile, track_on_ref
from .outcomes import sigmoid

KIND = "brake_or_not"
OUTCOMES = ("brake", "keep")


@dataclass(frozen=True)
class Params(scaffold.RoadParams):
    v_lead: float  # [m/s] lead speed at the start frame
    v_ego: float  # [m/s] ego speed at frame 0
    gap_s: float  # [s] nominal bumper gap / ego speed at the start frame
    history_accel: float  # [m/s^2] lead acceleration during the history (negative: slowing)
    decision_delay_s: float  # [s] after the start frame
    brake_decel: float  # [m/s^2] peak deceleration of a braking lead
    brake_to: float  # [m/s] speed the braking lead ends at
    lead_truck: bool
    n_adjacent: int  # vehicles in the neighbouring lane
    n_pedestrians: int  # on the sidewalk
    n_cyclists: int  # on the shoulder beside the ego lane
    bg_seed: int


def sample(rng: np.random.Generator) -> Params:
    limit = float(rng.choice([13.4, 15.6, 17.9]))
    v_lead = float(rng.uniform(8.0, limit - 1.5))
    return Params(
        **scaffold.road_draws(rng, limit, (3.4, 3.8), 1 / 250),
        v_lead=v_lead,
        v_ego=float(min(v_lead + rng.uniform(-0.5, 1.0), limit - 0.6)),
        gap_s=float(rng.uniform(1.7, 3.2)),
        history_accel=float(rng.uniform(-0.9, 0.3)),
        decision_delay_s=float(rng.uniform(0.5, 3.0)),
        brake_decel=float(rng.uniform(2.5, 4.0)),
        brake_to=float(rng.uniform(0.0, 0.4) * v_lead),
        lead_truck=bool(rng.random() < 0.2),
        n_adjacent=int(rng.integers(0, 4)),
        n_pedestrians=int(rng.integers(0, 3)),
        n_cyclists=int(rng.random() < 0.3),
        **scaffold.background(rng),
    )


def probability(features: dict) -> float:
    return sigmoid(4.0 * (features["lead_decel_mps2"] - 0.3) + 0.8 * (features["thw_s"] - 2.4))


def build(p: Params, choose: Chooser, num_frames: int) -> FamilyOutput:
    rng = np.random.default_rng(p.bg_seed)
    F, S = num_frames, START_FRAME
    w = p.lane_width
    ref, road = scaffold.bent_road(rng, p, (120, 200, 260), 2, [190, 190, 200])
    ego_len = EGO.length
    lead = scaffold.KeyAgent("lead", AgentType.VEHICLE, vehicle_size(rng, 1.0 if p.lead_truck else 0.0))
    lead_size = lead.size
    s_ego_start, s0 = scaffold.ego_start(p.v_ego)
    s_lead = s_ego_start + p.gap_s * p.v_ego + (ego_len + lead_size[0]) / 2
    dec = scaffold.decision_frame(p.decision_delay_s)
    tracks = {}
    for o in OUTCOMES:
        changes = (SpeedChange(dec, p.brake_to, p.brake_decel),) if o == "brake" else ()
        v = speed_profile(F, S, p.v_lead, p.history_accel, changes)
        tracks[o] = track_on_ref(ref, integrate(v, S, s_lead), np.zeros(F))
    agents = []
    for j in range(p.n_adjacent):
        size = vehicle_size(rng, 0.15)
        v = float(rng.uniform(p.speed_limit - 4.0, p.speed_limit - 0.5))
        s = float(s_ego_start + rng.uniform(-50, 100) + 40 * j)
        agents.append(
            agent(
                f"adj{j}", AgentType.VEHICLE, size, track_on_ref(ref, s + v * (np.arange(F) - S) * 0.1, np.full(F, w))
            )
        )
    for j in range(p.n_pedestrians):
        direction = rng.choice([-1.0, 1.0])
        v = float(rng.uniform(0.9, 1.5)) * direction
        s = float(s_ego_start + rng.uniform(0, 150))
        sz = float(rng.uniform(0.5, 0.7))
        agents.append(
            agent(
                f"ped{j}",
                AgentType.PEDESTRIAN,
                (sz, sz),
                track_on_ref(ref, s + v * (np.arange(F) - S) * 0.1, np.full(F, -w / 2 - 2.5), int(direction)),
            )
        )
    agents += shoulder_cyclists(rng, ref, p.n_cyclists, -w / 2 - 0.9, s_ego_start, F)
    limit = np.full_like(ref.s, p.speed_limit)
    task = scaffold.ego_tasks(ref, s0, p.v_ego, limit, lead, agents, cruise=p.v_ego)
    pre = plan_expert(task(tracks["keep"], S + 1))
    lead_keep = tracks["keep"]
    gap = s_lead - float(pre.s[S]) - (ego_len + lead_size[0]) / 2
    v_e = float(pre.v[S])
    feats = {
        "lead_speed_mps": speed_at(lead_keep, S),
        "lead_decel_mps2": -(speed_at(lead_keep, S) - speed_at(lead_keep, S - 10)),
        "gap_m": gap,
        "ego_speed_mps": v_e,
        "thw_s": gap / max(v_e, 0.1),
    }
    prob = probability(feats)
    outcome, decision = scaffold.decide(choose, prob, KIND, lead, tracks, feats)
    egos = {o: plan_expert(task(tracks[o], F)).track for o in OUTCOMES}
    return FamilyOutput(
        lanes=road.lanes,
        route_hint=road.lane_chain(),
        description=(
            f"Ego follows a {'truck' if p.lead_truck else 'car'} at {feats['thw_s']:.1f} s headway on a two-lane road "
            f"({p.speed_limit:.1f} m/s limit); {decision['decision_frame'] - S} frames after the start the lead "
            f"{'brakes hard' if outcome == 'brake' else 'keeps its speed'} (p(brake) = {prob:.2f})."
        ),
        **scaffold.outcome_fields(p, lead, tracks, agents, egos, outcome, decision),
    )
