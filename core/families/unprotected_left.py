"""Family "unprotected_left": the ego turns left at an unsignalised crossroads with oncoming traffic.

Map: 4-arm intersection (``build_intersection``); the ego drives S_in -> S_W -> W_out, the oncoming
car N_in -> N_S -> S_out. Decision (kind "yield_or_go", agent "oncoming"): the oncoming car stops at
its stop line to let the ego turn, or drives straight through (the ego waits inside the box).
p(yield) = sigmoid(t_onc - t_ego - 3.3 - 0.15 (v_onc - 9)) with t_onc, t_ego the oncoming car's and
the ego's times to the crossing point of their paths at the start frame (s), v_onc its speed (m/s).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..datatypes import AgentType
from . import scaffold
from .common import EGO, START_FRAME, Chooser, FamilyOutput, speed_at, vehicle_size
from .expert import plan_expert
from .motion import SpeedChange, integrate, speed_profile, track_on_ref
from .outcomes import sigmoid
from .pedestrians import corner_pedestrians
from .roads import IntersectionSpec, build_intersection, crossing_point, path_through

KIND = "yield_or_go"
OUTCOMES = ("yield", "go")
EGO_ROUTE = ("S_in", "S_W", "W_out")
ONC_ROUTE = ("N_in", "N_S", "S_out")


@dataclass(frozen=True)
class Params(scaffold.CrossroadsParams):
    v_ego: float  # [m/s] approach speed
    t_ego: float  # [s] nominal ego time to its stop line at the start frame
    v_onc: float  # [m/s]
    onc_slack_s: float  # [s] oncoming car's time margin beyond the least distance that still lets it stop
    yield_decel: float  # [m/s^2] mean deceleration of a yielding oncoming car
    decision_delay_s: float  # [s]
    hold_s: float  # [s] a yielding car waits this long at its line before it goes
    n_pedestrians: int
    bg_seed: int


def sample(rng: np.random.Generator) -> Params:
    limit = float(rng.choice([11.2, 13.4]))
    return Params(
        **scaffold.crossroads_draws(rng, limit, (9.0, 14.0)),
        v_ego=float(rng.uniform(6.0, limit - 1.5)),
        t_ego=float(rng.uniform(2.0, 4.5)),
        v_onc=float(rng.uniform(7.0, limit - 0.5)),
        onc_slack_s=float(rng.uniform(0.0, 3.0)),
        yield_decel=float(rng.uniform(1.6, 2.5)),
        decision_delay_s=float(rng.uniform(0.5, 2.0)),
        hold_s=float(rng.uniform(7.0, 10.0)),
        **scaffold.background(rng, n_pedestrians=(0, 4)),
    )


def probability(f: dict) -> float:
    return sigmoid(1.0 * (f["oncoming_time_s"] - f["ego_time_s"] - 3.3) - 0.15 * (f["oncoming_speed_mps"] - 9.0))


@lru_cache(maxsize=256)
def _geometry(spec: IntersectionSpec, crosswalk_width: float):
    """Map, ego and oncoming paths and where they cross (path s of each), cached per spec."""
    inter = build_intersection(spec, crosswalk_width=crosswalk_width)
    path, onc_path = path_through(inter.lanes, EGO_ROUTE), path_through(inter.lanes, ONC_ROUTE)
    return inter, path, onc_path, crossing_point(path, onc_path)


def build(p: Params, choose: Chooser, num_frames: int) -> FamilyOutput:
    rng = np.random.default_rng(p.bg_seed)
    F, S = num_frames, START_FRAME
    spec = scaffold.crossroads_spec(p)
    inter, path, onc_path, (s_ego_x, s_onc_x) = _geometry(spec, float(rng.choice([3.0, 3.5, 4.0])))
    s_line = spec.arm_length  # both in-lanes end at their stop line
    s_ego_start = s_line - EGO.length / 2 - p.t_ego * p.v_ego
    dec = scaffold.decision_frame(p.decision_delay_s)
    onc = scaffold.KeyAgent("oncoming", AgentType.VEHICLE, vehicle_size(rng, 0.1))
    onc_size = onc.size
    stop_at = s_line - onc_size[0] / 2 - 1.0
    room = 0.75 * p.v_onc**2 / p.yield_decel  # cubic ease to a stop: distance = 0.75 v^2 / mean decel
    s_onc = stop_at - room - p.v_onc * p.onc_slack_s - p.v_onc * (dec - S) * 0.1
    tracks = {}
    for o in OUTCOMES:
        if o == "yield":
            stop_frames = int(round(1.5 * p.v_onc / (1.5 * p.yield_decel) * 10))
            go = dec + stop_frames + int(round(p.hold_s * 10))
            ch = (SpeedChange(dec, 0.0, 1.5 * p.yield_decel), SpeedChange(go, p.v_onc, 1.2))
        else:
            ch = ()
        v = speed_profile(F, S, p.v_onc, 0.0, ch)
        tracks[o] = track_on_ref(onc_path, integrate(v, S, s_onc), np.zeros(F))
    others = corner_pedestrians(rng, p.n_pedestrians, spec, F)
    limit = np.full_like(path.s, p.speed_limit)
    s0 = s_ego_start - p.v_ego * S * 0.1
    task = scaffold.ego_tasks(path, s0, p.v_ego, limit, onc, others, cruise=p.v_ego, path_frame_prediction=False)

    pre = plan_expert(task(tracks["go"], S + 1))
    feats = {
        "ego_time_s": (s_ego_x - float(pre.s[S])) / max(float(pre.v[S]), 0.1),
        "oncoming_time_s": (s_onc_x - s_onc) / p.v_onc,
        "oncoming_speed_mps": speed_at(tracks["go"], S),
        "ego_speed_mps": float(pre.v[S]),
    }
    prob = probability(feats)
    outcome, decision = scaffold.decide(choose, prob, KIND, onc, tracks, feats)
    runs = {o: plan_expert(task(tracks[o], F)) for o in OUTCOMES}
    return FamilyOutput(
        **scaffold.crossroads_map(inter),
        route_hint=EGO_ROUTE,
        description=(
            f"Unprotected left turn at a {2 * p.half_size:.0f} m crossroads without signals; the oncoming car "
            f"({p.v_onc:.1f} m/s) {'stops and lets the ego turn' if outcome == 'yield' else 'goes first while the ego waits'} "
            f"(p(yield) = {prob:.2f})."
        ),
        **scaffold.outcome_fields(p, onc, tracks, others, runs, outcome, decision),
    )
