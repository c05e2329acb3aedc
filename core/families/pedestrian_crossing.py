"""Family "pedestrian_crossing": a pedestrian walks up to a zebra crossing ahead of the ego.

Decision (kind "cross_or_wait"): the pedestrian steps onto the crossing and walks across, or stops
at the kerb and waits. p(cross) = sigmoid(0.8 (t_ego - 7) + 2 (v_ped - 0.5)) with t_ego the ego's
time to reach the crossing at the start frame (s) and v_ped the pedestrian's approach speed (m/s).
The ego yields when the pedestrian's constant-velocity prediction enters its path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..datatypes import Agent, AgentType, Crosswalk
from . import scaffold
from .common import EGO, SIZES, START_FRAME, Chooser, FamilyOutput, Road, lane_vehicles, sidewalk_pedestrians
from .expert import plan_expert
from .motion import SpeedChange, integrate, speed_profile, track_from_xy
from .outcomes import sigmoid
from .roads import RoadRef, crosswalk_on_ref

KIND = "cross_or_wait"
OUTCOMES = ("cross", "wait")


@dataclass(frozen=True)
class Params(scaffold.RoadParams):
    v_ego: float  # [m/s] cruise speed
    t_ego: float  # [s] nominal ego time to the crossing at the decision frame (stopping stays comfortable)
    crosswalk_width: float  # [m]
    v_approach: float  # [m/s] pedestrian walking towards the kerb
    v_cross: float  # [m/s] walking speed across
    decision_delay_s: float  # [s]
    child: bool  # smaller, slower pedestrian
    n_oncoming: int  # cars in the other lane (already past the crossing)
    n_sidewalk: int  # other pedestrians walking along the sidewalks
    bg_seed: int


def sample(rng: np.random.Generator) -> Params:
    limit = float(rng.choice([11.2, 13.4, 15.6]))
    return Params(
        **scaffold.road_draws(rng, limit, (3.3, 3.7), 1 / 300),
        v_ego=float(rng.uniform(7.0, limit - 0.8)),
        t_ego=float(rng.uniform(3.2, 8.0)),
        crosswalk_width=float(rng.uniform(3.0, 5.0)),
        v_approach=float(rng.choice([0.0, 1.0]) * rng.uniform(0.3, 1.4)),
        v_cross=float(rng.uniform(1.0, 1.6)),
        decision_delay_s=float(rng.uniform(0.5, 2.0)),
        child=bool(rng.random() < 0.15),
        **scaffold.background(rng, n_oncoming=(0, 3), n_sidewalk=(0, 3)),
    )


def probability(f: dict) -> float:
    return sigmoid(0.8 * (f["ego_time_to_crossing_s"] - 7.0) + 2.0 * (f["ped_approach_speed_mps"] - 0.5))


def pedestrian(rng: np.random.Generator, child: bool) -> scaffold.KeyAgent:
    """The deciding pedestrian (a child is smaller)."""
    size = (0.45, 0.45) if child else (float(rng.uniform(*SIZES.pedestrian_size)),) * 2
    return scaffold.KeyAgent("pedestrian", AgentType.PEDESTRIAN, size)


def street_life(
    rng: np.random.Generator, ref: RoadRef, road: Road, p, s_cw: float, s_ego_start: float, num_frames: int
) -> tuple[Crosswalk, list[Agent]]:
    """The zebra crossing at s_cw on the two-way street, the oncoming cars already past it and the
    walkers on the far sidewalk (also used by hesitant_crossing)."""
    w = p.lane_width
    crosswalk = crosswalk_on_ref(ref, "crosswalk", s_cw, p.crosswalk_width, -w / 2 - 0.5, 1.5 * w + 0.5)
    onc_speed = (p.speed_limit - 3, p.speed_limit - 0.5)
    agents = lane_vehicles(
        rng, ref, "onc", p.n_oncoming, road.offset(-1), s_cw - 15, (-40, -10), onc_speed, num_frames, -1
    )
    agents += sidewalk_pedestrians(rng, ref, p.n_sidewalk, 1.5 * w + 2.5, s_ego_start, num_frames, "walker")
    return crosswalk, agents


def build(p: Params, choose: Chooser, num_frames: int) -> FamilyOutput:
    rng = np.random.default_rng(p.bg_seed)
    F, S = num_frames, START_FRAME
    w = p.lane_width
    ref, road = scaffold.bent_road(rng, p, (80, 200, 240), 1, [170, 170, 180], n_oncoming=1)
    s_ego_start, s0 = scaffold.ego_start(p.v_ego)
    dec = scaffold.decision_frame(p.decision_delay_s)
    s_cw = s_ego_start + EGO.length / 2 + p.crosswalk_width / 2 + (p.t_ego + (dec - S) * 0.1) * p.v_ego
    kerb = -w / 2 - 0.6  # the pedestrian's centre never passes this while waiting
    v_app = p.v_approach * (0.7 if p.child else 1.0)
    d_dec = kerb - 0.5 * v_app - 0.2  # where it is at the decision frame (it stops within ~0.5 v m)
    d_start = d_dec - v_app * (dec - S) * 0.1
    d_far = 1.5 * w + 1.5
    s_ped = s_cw + float(rng.uniform(-0.3, 0.3)) * p.crosswalk_width
    ped = pedestrian(rng, p.child)
    tracks = {}
    for o in OUTCOMES:
        ch = SpeedChange(dec, p.v_cross, 1.0) if o == "cross" else SpeedChange(dec, 0.0, max(1.5 * v_app, 0.3))
        d = np.minimum(integrate(speed_profile(F, S, v_app, 0.0, (ch,)), S, d_start), d_far)
        xy = ref.to_world(np.full(F, s_ped), d)
        tracks[o] = track_from_xy(xy, ref.heading_at(s_ped) + np.pi / 2)
    crosswalk, agents = street_life(rng, ref, road, p, s_cw, s_ego_start, F)
    limit = np.full_like(ref.s, p.speed_limit)
    task = scaffold.ego_tasks(ref, s0, p.v_ego, limit, ped, agents, cruise=p.v_ego)

    pre = plan_expert(task(tracks["wait"], S + 1))
    v_e = float(pre.v[S])
    dist = s_cw - p.crosswalk_width / 2 - float(pre.s[S]) - EGO.length / 2
    feats = {
        "ego_time_to_crossing_s": dist / max(v_e, 0.1),
        "ego_distance_m": dist,
        "ped_approach_speed_mps": v_app,
        "ped_to_kerb_m": float(kerb - d_start),  # d_start is where it is at the start frame
    }
    prob = probability(feats)
    outcome, decision = scaffold.decide(choose, prob, KIND, ped, tracks, feats)
    egos = {o: plan_expert(task(tracks[o], F)).track for o in OUTCOMES}
    return FamilyOutput(
        lanes=road.lanes,
        route_hint=road.lane_chain(),
        crosswalks=(crosswalk,),
        description=(
            f"Two-way street ({p.speed_limit:.1f} m/s limit) with a zebra crossing {dist:.0f} m ahead; a "
            f"{'child' if p.child else 'pedestrian'} approaching the kerb at {v_app:.1f} m/s "
            f"{'crosses, and the ego stops for it' if outcome == 'cross' else 'waits at the kerb'} "
            f"(p(cross) = {prob:.2f})."
        ),
        **scaffold.outcome_fields(p, ped, tracks, agents, egos, outcome, decision),
    )
