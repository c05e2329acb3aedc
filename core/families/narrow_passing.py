"""Family "narrow_passing": a parked car sticks out into the ego lane of a two-way street.

The ego nudges left around it, into the oncoming lane. Decision (kind "yield_or_go"): the oncoming
car stops short of the narrow section to let the ego through, or drives on (then the ego waits).
p(yield) = sigmoid(1.2 (t_onc - t_ego - 4.1) + 1.5 (protrusion - 0.9)) with t_onc, t_ego the oncoming
car's and the ego's times to reach the parked car at the start frame (s) and the protrusion (m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..datatypes import AgentType, DrivableArea
from . import scaffold
from .common import (
    EGO,
    FULL_LOG_FRAMES,
    START_FRAME,
    Chooser,
    FamilyOutput,
    agent,
    sidewalk_pedestrians,
    speed_at,
    vehicle_size,
)
from .expert import plan_expert
from .motion import SpeedChange, integrate, quintic, speed_profile, static_track, track_on_ref
from .outcomes import sigmoid
from .roads import strip_polygon

KIND = "yield_or_go"
OUTCOMES = ("yield", "go")


@dataclass(frozen=True)
class Params(scaffold.RoadParams):
    v_ego: float  # [m/s] cruise speed
    t_ego: float  # [s] nominal ego time to the parked car at the start frame
    protrusion: float  # [m] how far the parked car reaches into the ego lane
    v_onc: float  # [m/s] oncoming car speed
    onc_slack_s: float  # [s] oncoming car's time margin beyond the least distance that still lets it yield
    yield_decel: float  # [m/s^2] mean deceleration of a yielding oncoming car
    decision_delay_s: float  # [s]
    strip_width: float  # [m] parking strip on the right
    clearance: float  # [m] lateral clearance the ego keeps to the parked car
    n_parked: int  # other cars parked properly on the strip
    n_sidewalk: int
    bg_seed: int


def sample(rng: np.random.Generator) -> Params:
    limit = float(rng.choice([8.9, 11.2, 13.4]))
    return Params(
        **scaffold.road_draws(rng, limit, (3.2, 3.6), 1 / 400),
        v_ego=float(rng.uniform(6.0, limit - 0.6)),
        t_ego=float(rng.uniform(3.5, 5.5)),
        protrusion=float(rng.uniform(0.5, 1.3)),
        v_onc=float(rng.uniform(7.0, limit - 0.3)),
        onc_slack_s=float(rng.uniform(0.0, 2.5)),
        yield_decel=float(rng.uniform(1.6, 2.5)),
        decision_delay_s=float(rng.uniform(0.5, 2.0)),
        strip_width=float(rng.uniform(2.2, 2.6)),
        clearance=float(rng.uniform(0.5, 0.7)),
        **scaffold.background(rng, n_parked=(0, 4), n_sidewalk=(0, 3)),
    )


def probability(f: dict) -> float:
    return sigmoid(1.2 * (f["oncoming_time_s"] - f["ego_time_s"] - 4.1) + 1.5 * (f["protrusion_m"] - 0.9))


def build(p: Params, choose: Chooser, num_frames: int) -> FamilyOutput:
    rng = np.random.default_rng(p.bg_seed)
    F, S = num_frames, START_FRAME
    w = p.lane_width
    ref, road = scaffold.bent_road(rng, p, (80, 160, 200), 1, [150, 140, 150], n_oncoming=1)
    strip = DrivableArea("parking_strip", strip_polygon(ref, 0.0, ref.length, -w / 2 - p.strip_width, -w / 2 + 0.05))
    s_ego_start, s0 = scaffold.ego_start(p.v_ego)
    park_size = vehicle_size(rng)
    s_park = s_ego_start + EGO.length / 2 + park_size[0] / 2 + p.t_ego * p.v_ego
    d_park = -w / 2 + p.protrusion - park_size[1] / 2
    parked = agent(
        "parked",
        AgentType.STATIC,
        park_size,
        static_track(F, ref.to_world(s_park, d_park), float(ref.heading_at(s_park))),
    )
    others = []
    for j in range(p.n_parked):  # parked properly, behind or beyond the protruding one
        sz = vehicle_size(rng)
        s = s_park + (-1) ** j * (park_size[0] + 2.0 + float(rng.uniform(0, 8)) + 12.0 * (j // 2))
        others.append(
            agent(
                f"parked{j}",
                AgentType.STATIC,
                sz,
                static_track(F, ref.to_world(s, -w / 2 - p.strip_width / 2), float(ref.heading_at(s))),
            )
        )
    # ego nudge: quintic ramps around the parked car
    nudge_d = max(-w / 2 + p.protrusion + p.clearance + EGO.width / 2, 0.0)
    ramp = max(2.2 * p.v_ego, 14.0)
    a0, a1 = s_park - park_size[0] / 2 - EGO.length / 2 - 1.0, s_park + park_size[0] / 2 + EGO.length / 2 + 1.0
    nudge = nudge_d * (quintic((ref.s - (a0 - ramp)) / ramp) - quintic((ref.s - a1) / ramp))
    # oncoming car (drives against the reference in the oncoming lane)
    onc = scaffold.KeyAgent("oncoming", AgentType.VEHICLE, vehicle_size(rng, 0.1))
    onc_size = onc.size
    dec = scaffold.decision_frame(p.decision_delay_s)
    s_stop = a1 + ramp + onc_size[0] / 2 + 4.0  # a yielding car stops before the narrow section
    room = 0.75 * p.v_onc**2 / p.yield_decel  # cubic ease to a stop: distance = 0.75 v^2 / mean decel
    s_onc = s_stop + room + p.v_onc * ((dec - S) * 0.1 + p.onc_slack_s)
    d_onc = road.offset(-1)
    tracks = {}
    for o in OUTCOMES:
        changes = (SpeedChange(dec, 0.0, p.yield_decel * 1.5),) if o == "yield" else ()
        v = speed_profile(F, S, p.v_onc, 0.0, changes)
        s = 2 * s_onc - integrate(v, S, s_onc)  # moving towards -s
        tracks[o] = track_on_ref(ref, s, np.full(F, d_onc), -1)
    others += sidewalk_pedestrians(rng, ref, p.n_sidewalk, -w / 2 - p.strip_width - 1.5, s_ego_start, F)
    limit = np.full_like(ref.s, p.speed_limit)
    others = [parked] + others
    task = scaffold.ego_tasks(ref, s0, p.v_ego, limit, onc, others, nudge=nudge, cruise=p.v_ego)

    pre = plan_expert(task(tracks["go"], S + 1))
    v_e = float(pre.v[S])
    ego_dist = s_park - park_size[0] / 2 - float(pre.s[S]) - EGO.length / 2
    onc_dist = s_onc - s_park - (park_size[0] + onc_size[0]) / 2
    feats = {
        "ego_time_s": ego_dist / max(v_e, 0.1),
        "oncoming_time_s": onc_dist / max(speed_at(tracks["go"], S), 0.1),
        "protrusion_m": p.protrusion,
        "ego_speed_mps": v_e,
    }
    prob = probability(feats)
    outcome, decision = scaffold.decide(choose, prob, KIND, onc, tracks, feats)
    runs = {o: plan_expert(task(tracks[o], F)) for o in OUTCOMES}
    # the ego must at least reach the parked car within the log (it may still be waiting there)
    reached = {o: runs[o].s[-1] > a0 - ramp or num_frames < FULL_LOG_FRAMES for o in OUTCOMES}
    problems = {o: [] if reached[o] else ["ego never reached the parked car"] for o in OUTCOMES}
    return FamilyOutput(
        lanes=road.lanes,
        route_hint=road.lane_chain(),
        drivable_areas=(strip,),
        description=(
            f"Narrow two-way street ({p.speed_limit:.1f} m/s limit): a car parked {p.protrusion:.1f} m into the ego "
            f"lane forces the ego to nudge {nudge_d:.1f} m into the oncoming lane; the oncoming car "
            f"{'stops to let the ego pass' if outcome == 'yield' else 'drives on and the ego gives way'} "
            f"(p(yield) = {prob:.2f})."
        ),
        **scaffold.outcome_fields(p, onc, tracks, others, runs, outcome, decision, problems),
    )
