"""Family "signalised_intersection": the ego drives straight through a signalised crossroads behind a
lead car while the lights change (green -> yellow -> red -> cross traffic -> green again).

Phase A (connectors from S and N) starts green and turns yellow at the decision frame; phase B (E, W)
gets green after an all-red, queued cross traffic then drives off. Decision (kind "stop_or_go", agent
"lead"): at the yellow the lead car brakes to a stop at the line, or drives through.
p(go) = sigmoid(2.5 (3.7 - t_lead)) with t_lead the lead car's time to its stop line at the start frame (s).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..datatypes import AgentType, LightState
from . import scaffold
from .common import EGO, START_FRAME, Chooser, FamilyOutput, agent, speed_at, vehicle_size
from .expert import StopPoint, plan_expert
from .motion import SpeedChange, integrate, speed_profile, track_on_ref
from .outcomes import sigmoid
from .pedestrians import corner_pedestrians
from .roads import ARMS, IntersectionSpec, build_intersection, path_through

KIND = "stop_or_go"
OUTCOMES = ("go", "stop")
EGO_ROUTE = ("S_in", "S_N", "N_out")
B_YELLOW_FRAMES = 25  # [frames] yellow of the cross phase (2.5 s)


@dataclass(frozen=True)
class Params(scaffold.CrossroadsParams):
    v_lead: float  # [m/s]
    t_lead: float  # [s] lead time to its stop line at the yellow onset
    headway_s: float  # [s] ego bumper gap behind the lead / speed
    decision_delay_s: float  # [s] start frame -> yellow
    yellow_s: float  # [s]
    all_red_s: float  # [s]
    cross_green_s: float  # [s] phase B green
    lead_decel: float  # [m/s^2] peak when stopping
    n_cross: int  # queued cars on each cross arm
    n_pedestrians: int
    bg_seed: int


def sample(rng: np.random.Generator) -> Params:
    limit = float(rng.choice([11.2, 13.4]))
    return Params(
        **scaffold.crossroads_draws(rng, limit, (9.0, 13.0)),
        v_lead=float(rng.uniform(8.0, limit - 0.8)),
        t_lead=float(rng.uniform(2.0, 3.0)),
        headway_s=float(rng.uniform(1.6, 2.6)),
        decision_delay_s=float(rng.uniform(0.5, 1.5)),
        yellow_s=float(rng.uniform(3.0, 3.5)),
        all_red_s=float(rng.uniform(1.5, 2.0)),
        cross_green_s=float(rng.uniform(3.0, 4.0)),
        lead_decel=float(rng.uniform(3.5, 4.5)),
        **scaffold.background(rng, n_cross=(0, 3), n_pedestrians=(0, 4)),
    )


def probability(f: dict) -> float:
    return sigmoid(2.5 * (3.7 - f["lead_time_to_line_s"]))


def _phases(p: Params, dec: int, num_frames: int) -> dict[str, tuple[LightState, ...]]:
    """Light states per frame for phase A (N-S) and B (E-W)."""
    fr = np.arange(num_frames)
    y0 = dec
    r0 = y0 + int(round(p.yellow_s * 10))
    b_green = r0 + int(round(p.all_red_s * 10))
    b_yellow = b_green + int(round(p.cross_green_s * 10))
    b_red = b_yellow + B_YELLOW_FRAMES
    a_green = b_red + int(round(p.all_red_s * 10))
    G, Y, R = LightState.GREEN, LightState.YELLOW, LightState.RED
    a = np.where(fr < y0, 0, np.where(fr < r0, 1, np.where(fr < a_green, 2, 0)))
    b = np.where(fr < b_green, 2, np.where(fr < b_yellow, 0, np.where(fr < b_red, 1, 2)))
    names = (G, Y, R)
    return {"A": tuple(names[i] for i in a), "B": tuple(names[i] for i in b), "b_green": b_green}


@lru_cache(maxsize=256)
def _geometry(spec: IntersectionSpec, crosswalk_width: float):
    """Map, the ego path and the straight cross-traffic paths from E and W, cached per spec."""
    inter = build_intersection(spec, crosswalk_width=crosswalk_width)
    cross = {}
    for arm in ("E", "W"):
        opposite = ARMS[(ARMS.index(arm) + 2) % 4]
        cross[arm] = path_through(inter.lanes, (f"{arm}_in", f"{arm}_{opposite}", f"{opposite}_out"))
    return inter, path_through(inter.lanes, EGO_ROUTE), cross


def build(p: Params, choose: Chooser, num_frames: int) -> FamilyOutput:
    rng = np.random.default_rng(p.bg_seed)
    F, S = num_frames, START_FRAME
    spec = scaffold.crossroads_spec(p)
    inter, path, cross_paths = _geometry(spec, float(rng.choice([3.0, 3.5, 4.0])))
    s_line = spec.arm_length
    dec = scaffold.decision_frame(p.decision_delay_s)
    ph = _phases(p, dec, F)
    lights = {}
    for lane_id, lane in inter.lanes.items():
        if lane.is_connector:
            lights[lane_id] = ph["A"] if lane_id[0] in "SN" else ph["B"]
    lead = scaffold.KeyAgent("lead", AgentType.VEHICLE, vehicle_size(rng, 0.1))
    lead_size = lead.size
    # lead front bumper reaches the line t_lead after the yellow onset
    s_lead = s_line - lead_size[0] / 2 - p.v_lead * (p.t_lead + (dec - S) * 0.1)
    tracks = {}
    for o in OUTCOMES:
        if o == "stop":
            room = p.t_lead * p.v_lead - 1.0  # stop 1 m before the line
            peak = min(max(1.5 * 0.75 * p.v_lead**2 / room, 2.0), p.lead_decel)
            ch = (SpeedChange(dec, 0.0, peak), SpeedChange(ph["b_green"] + 200, p.v_lead, 1.0))
        else:
            ch = ()
        v = speed_profile(F, S, p.v_lead, 0.0, ch)
        tracks[o] = track_on_ref(path, integrate(v, S, s_lead), np.zeros(F))
    # cross traffic queued at the E and W lines, leaving on phase B green
    others = []
    for arm in ("E", "W"):
        for q in range(p.n_cross):
            size = vehicle_size(rng, 0.1)
            cpath = cross_paths[arm]
            s_q = s_line - 1.5 - size[0] / 2 - q * (size[0] + 2.5)
            start = ph["b_green"] + 10 + 15 * q  # reaction time, then the queue dissolves
            v = speed_profile(F, S, 0.0, 0.0, (SpeedChange(start, float(rng.uniform(8, 10)), 1.6),))
            others.append(
                agent(
                    f"cross_{arm}{q}", AgentType.VEHICLE, size, track_on_ref(cpath, integrate(v, S, s_q), np.zeros(F))
                )
            )
    others += corner_pedestrians(rng, p.n_pedestrians, spec, F)
    limit = np.full_like(path.s, p.speed_limit)
    v_e = p.v_lead
    s_ego_start = s_lead - p.v_lead * (dec - S) * 0.1 * 0 - (lead_size[0] + EGO.length) / 2 - p.headway_s * v_e
    s0 = s_ego_start - v_e * S * 0.1
    stops = (StopPoint(s_line, ph["A"]),)
    task = scaffold.ego_tasks(
        path, s0, v_e, limit, lead, others, stops=stops, cruise=v_e + 0.3, path_frame_prediction=False
    )

    pre = plan_expert(task(tracks["go"], S + 1))
    lead_front = s_lead + lead_size[0] / 2
    feats = {
        "lead_time_to_line_s": (s_line - lead_front) / p.v_lead,
        "lead_speed_mps": speed_at(tracks["go"], S),
        "ego_headway_s": (s_lead - lead_size[0] / 2 - float(pre.s[S]) - EGO.length / 2) / max(float(pre.v[S]), 0.1),
    }
    prob = probability(feats)
    outcome, decision = scaffold.decide(choose, prob, KIND, lead, tracks, feats)
    runs = {o: plan_expert(task(tracks[o], F)) for o in OUTCOMES}
    return FamilyOutput(
        **scaffold.crossroads_map(inter),
        route_hint=EGO_ROUTE,
        lights=lights,
        description=(
            f"Signalised crossroads: the ego follows a car towards a green light that turns yellow "
            f"{(dec - S) / 10:.1f} s after the start; the lead car "
            f"{'drives through on yellow' if outcome == 'go' else 'stops at the line'} (p(go) = {prob:.2f}); "
            f"the ego stops for the red, cross traffic goes, then the ego's light turns green again."
        ),
        **scaffold.outcome_fields(p, lead, tracks, others, runs, outcome, decision),
    )
