"""Family "hesitant_crossing" (the ``hard`` split only): a pedestrian hesitates at the kerb of a zebra
crossing and decides late, close to the ego.

The pedestrian stands at the kerb (a constant-velocity forecast says "stays") for the history and
3-5 s more, then steps out and crosses or keeps waiting. The decision (kind "cross_or_wait")
falls when an ego holding its speed would be only ``t_reveal`` (1.3-2.0 s) from the crossing: too late
to stop comfortably once the step-out is visible. p(cross) = sigmoid(2 (0.6 - kerb gap) - 0.15 (t_ego -
5)), with the pedestrian's gap to the kerb line (0.3-0.9 m) and the ego's time to the crossing at the
start frame, stays within ~[0.35, 0.65], so neither outcome can be assumed.

The expert hedges: approaching a zebra crossing with a pedestrian at the kerb it slows to a caution
speed (4-6 m/s from ZONE_BEFORE before the crossing, a speed-limit zone on its path that it anticipates
at HEDGE.anticipation_decel; the same under both outcomes), from which it stops comfortably if the
pedestrian goes, and drives on if it waits. The ego starts ``lead_s`` before it begins to slow, so the
history is steady driving. A planner that commits to the
constant-velocity "stays" (PDM-Closed) arrives at the limit and brakes too late.

Episodes are short (``NUM_FRAMES`` = 2 s history + 8 s): the decision and its consequence fall within
the first ~5 s, and shorter episodes keep the split's benchmark cheap.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from . import scaffold
from .common import EGO, START_FRAME, Chooser, FamilyOutput, build_road
from .expert import ExpertConfig, plan_expert
from .motion import SpeedChange, integrate, speed_profile, track_from_xy
from .outcomes import sigmoid
from .pedestrian_crossing import pedestrian, street_life
from .roads import make_ref

KIND = "cross_or_wait"
OUTCOMES = ("cross", "wait")
NUM_FRAMES = START_FRAME + 80 + 1  # 2 s history, now, 8 s
ZONE_BEFORE = 10.0  # [m] the expert's caution zone starts this far before the crossing
HEDGE = replace(ExpertConfig(), anticipation_decel=1.2)  # [m/s^2] it slows this gently before the zone


@dataclass(frozen=True)
class Params:
    lane_width: float  # [m]
    speed_limit: float  # [m/s]
    v_ego: float  # [m/s] speed at the start frame
    v_caution: float  # [m/s] the expert's speed near the crossing while the pedestrian stands at the kerb
    t_reveal: float  # [s] an ego at the limit would be this far from the crossing at the decision
    lead_s: float  # [s] the expert drives on steadily this long after the start frame before slowing
    kerb_gap: float  # [m] how far behind the kerb line it stands
    crosswalk_width: float  # [m]
    v_cross: float  # [m/s] walking speed across
    child: bool
    n_oncoming: int
    n_sidewalk: int
    bg_seed: int


def sample(rng: np.random.Generator) -> Params:
    limit = float(rng.choice([11.2, 13.4]))
    return Params(
        lane_width=float(rng.uniform(3.3, 3.7)),
        speed_limit=limit,
        v_ego=float(limit - rng.uniform(0.3, 1.2)),
        v_caution=float(rng.uniform(4.0, 6.0)),
        t_reveal=float(rng.uniform(1.3, 2.0)),
        lead_s=float(rng.uniform(0.3, 1.0)),
        kerb_gap=float(rng.uniform(0.3, 0.9)),
        crosswalk_width=float(rng.uniform(3.0, 4.5)),
        v_cross=float(rng.uniform(1.1, 1.5)),
        child=bool(rng.random() < 0.15),
        **scaffold.background(rng, n_oncoming=(0, 3), n_sidewalk=(0, 3)),
    )


def probability(f: dict) -> float:
    return sigmoid(2.0 * (0.6 - f["ped_to_kerb_m"]) - 0.15 * (f["ego_time_to_crossing_s"] - 5.0))


def build(p: Params, choose: Chooser, num_frames: int) -> FamilyOutput:
    rng = np.random.default_rng(p.bg_seed)
    F, S = num_frames, START_FRAME
    w = p.lane_width
    ref = make_ref((0.0, 0.0), float(rng.uniform(-np.pi, np.pi)), [(520, 0.0)])
    road = build_road(ref, 1, w, [170, 170, 180], p.speed_limit, n_oncoming=1)
    s_ego_start, s0 = scaffold.ego_start(p.v_ego)
    slow = (p.v_ego**2 - p.v_caution**2) / (2 * HEDGE.anticipation_decel)  # [m] the expert's slowing
    s_near = s_ego_start + EGO.length / 2 + p.v_ego * p.lead_s + slow + ZONE_BEFORE  # the crossing's near edge
    # the decision: an ego holding its speed from the start frame is t_reveal from the crossing
    dec = S + int(round(10 * ((s_near - s_ego_start - EGO.length / 2) / p.v_ego - p.t_reveal)))
    s_cw = s_near + p.crosswalk_width / 2
    kerb = -w / 2 - p.kerb_gap  # the pedestrian's centre while it stands at the kerb
    v_cross = p.v_cross * (0.8 if p.child else 1.0)
    d_far = 1.5 * w + 1.5
    s_ped = s_cw + float(rng.uniform(-0.25, 0.25)) * p.crosswalk_width
    ped = pedestrian(rng, p.child)
    tracks = {}
    for o in OUTCOMES:
        changes = (SpeedChange(dec, v_cross, 1.5),) if o == "cross" else ()
        d = np.minimum(integrate(speed_profile(F, S, 0.0, 0.0, changes), S, kerb), d_far)
        tracks[o] = track_from_xy(ref.to_world(np.full(F, s_ped), d), ref.heading_at(s_ped) + np.pi / 2)
    crosswalk, agents = street_life(rng, ref, road, p, s_cw, s_ego_start, F)
    # the expert's hedge: a caution speed from CAUTION_REACH before the crossing to its far edge
    limit = np.full_like(ref.s, p.speed_limit)
    zone = (ref.s >= s_near - ZONE_BEFORE) & (ref.s <= s_cw + p.crosswalk_width / 2 + EGO.length)
    limit[zone] = p.v_caution
    task = scaffold.ego_tasks(ref, s0, p.v_ego, limit, ped, agents, cruise=p.v_ego)

    pre = plan_expert(task(tracks["wait"], S + 1), HEDGE)
    v_e = float(pre.v[S])
    dist = s_near - float(pre.s[S]) - EGO.length / 2
    feats = {
        "ego_time_to_crossing_s": dist / max(v_e, 0.1),
        "ego_distance_m": dist,
        "ped_to_kerb_m": p.kerb_gap,
        "reveal_time_s": p.t_reveal,
        "hesitate_s": (dec - S) * 0.1,
    }
    prob = probability(feats)
    outcome, decision = scaffold.decide(choose, prob, KIND, ped, tracks, feats)
    egos = {o: plan_expert(task(tracks[o], F), HEDGE).track for o in OUTCOMES}
    return FamilyOutput(
        lanes=road.lanes,
        route_hint=road.lane_chain(),
        crosswalks=(crosswalk,),
        description=(
            f"Two-way street ({p.speed_limit:.1f} m/s limit), zebra crossing {dist:.0f} m ahead; a "
            f"{'child' if p.child else 'pedestrian'} stands at the kerb for {(dec - S) * 0.1:.1f} s, then "
            f"{'steps out and crosses' if outcome == 'cross' else 'keeps waiting'} when an ego holding its speed "
            f"would be {p.t_reveal:.1f} s away (p(cross) = {prob:.2f}); the expert slows to "
            f"{p.v_caution:.1f} m/s near the crossing."
        ),
        **scaffold.outcome_fields(p, ped, tracks, agents, egos, outcome, decision),
    )
