"""Write the curated scenario library (scenarios/*.json) from the procedural families.

Every file is ``core.families.generate_scene`` with a fixed seed, hand-chosen parameters and a
forced outcome, renamed and re-described. Re-running this script reproduces the files byte for
byte (tests/test_scenarios.py checks that).

    python scenarios/make_curated.py [out_dir]     # default: the folder of this script
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.families import check_expert, generate_scene  # noqa: E402
from core.scenario import save_scene  # noqa: E402


@dataclass(frozen=True)
class Curated:
    name: str  # file stem and scene name
    family: str
    seed: int
    outcome: str
    description: str
    params: dict = field(default_factory=dict)


LIBRARY = (
    Curated(
        "merge",
        "merge",
        11,
        "yield",
        "On-ramp merge into a dense main lane (~1.7-3 s gaps at 12 m/s). The ego comes up a 15 deg ramp onto a "
        "200 m acceleration lane; the main-lane car beside it (agent 'key') may yield or not (p(yield) in "
        "metadata). Here it slows by ~3 m/s and the ego merges in front of it, behind 'main_ahead0'.",
        {
            "main_speed": 12.0,
            "ramp_angle": 0.26,
            "aux_length": 200.0,
            "lead_m": 1.0,
            "front_gap_s": 1.8,
            "rear_gap_s": 3.2,
            "yield_dv": 3.2,
            "n_left": 2,
        },
    ),
    Curated(
        "unprotected_left",
        "unprotected_left",
        5,
        "go",
        "Unprotected left turn at an unsignalised crossroads. An oncoming car approaches at ~10 m/s and could "
        "stop at its line to let the ego turn; here it drives straight through, so the ego stops at the edge "
        "of the conflict zone, waits ~3 s for it to pass and then completes the turn. Pedestrians walk on the "
        "sidewalks.",
        {"v_onc": 10.0, "onc_slack_s": 0.2, "t_ego": 3.0, "n_pedestrians": 3},
    ),
    Curated(
        "cut_in",
        "cut_in",
        3,
        "cut_in",
        "Two-lane road: a car in the left lane, slightly ahead and drifting towards the ego lane, cuts in "
        "front of the ego about 2 s after the start (a 3 s lane change, ~12 m ahead). The ego brakes gently to "
        "rebuild its headway. A cyclist rides on the right shoulder.",
        {"gap_s": 1.2, "drift_m": 0.45, "dv": 0.6, "lc_duration_s": 3.0, "n_cyclists": 1, "far_leader": True},
    ),
    Curated(
        "lead_brake",
        "lead_brake",
        2,
        "brake",
        "Car following at ~2.5 s headway on a curving two-lane road; the lead vehicle, already coasting in the "
        "history, brakes hard (3.8 m/s^2) to a full stop 1.5 s after the start. The ego stops behind it "
        "within comfort limits. Cars pass in the left lane, pedestrians walk on the sidewalk.",
        {
            "brake_decel": 3.8,
            "brake_to": 0.0,
            "gap_s": 2.5,
            "history_accel": -0.6,
            "decision_delay_s": 1.5,
            "curvature": 0.003,
            "n_adjacent": 2,
            "n_pedestrians": 2,
        },
    ),
    Curated(
        "pedestrian_crossing",
        "pedestrian_crossing",
        4,
        "cross",
        "Two-way street with a zebra crossing ~45 m ahead. A pedestrian walks up to the kerb and, 1 s after the "
        "start, steps onto the crossing; the ego yields, slowing from 10 m/s to walking pace before the "
        "crossing, and speeds up again once the pedestrian has cleared its lane. Oncoming cars have already "
        "passed the crossing.",
        {"t_ego": 3.4, "v_approach": 1.0, "v_cross": 1.3, "decision_delay_s": 1.0, "n_oncoming": 2},
    ),
    Curated(
        "lane_change",
        "lane_change",
        6,
        "yield",
        "Two-lane road: the ego closes in on a leader 4 m/s slower and changes to the left lane to overtake. The "
        "car just behind it in the left lane slows down and lets it in; more traffic follows further back.",
        {"slow_dv": 4.0, "rear_gap": 6.0, "rear_dv": 0.5, "n_ahead": 1},
    ),
    Curated(
        "signalised_intersection",
        "signalised_intersection",
        8,
        "go",
        "Signalised crossroads with lights changing during the log: the ego's light turns yellow 0.5 s after "
        "the start; the lead car drives through on yellow, the ego stops at the line for the red, queued cross "
        "traffic leaves on its green, then the ego's light turns green again and it moves off into the "
        "intersection (yielding to the last crossing car) before the end of the log.",
        {
            "decision_delay_s": 0.5,
            "yellow_s": 3.0,
            "all_red_s": 1.2,
            "cross_green_s": 2.5,
            "t_lead": 2.2,
            "headway_s": 1.6,
            "n_cross": 2,
            "n_pedestrians": 2,
        },
    ),
    Curated(
        "narrow_passing",
        "narrow_passing",
        9,
        "yield",
        "Narrow two-way street: a car parked on the right sticks ~1.1 m into the ego lane, so the ego must "
        "nudge into the oncoming lane (a parking strip is drivable area). The oncoming car stops short of the "
        "narrow section and lets the ego pass first.",
        {"protrusion": 1.1, "t_ego": 4.5, "onc_slack_s": 0.8, "n_parked": 2, "n_sidewalk": 2},
    ),
)


def build(entry: Curated):
    sc = generate_scene(entry.family, entry.seed, outcome=entry.outcome, params=entry.params)
    meta = dict(
        sc.metadata,
        name=entry.name,
        description=entry.description,
        source=f"curated:procedural/{entry.family}",
        curated_params=entry.params,
    )
    return replace(sc, name=entry.name, metadata=meta)


def main(out_dir: str | Path | None = None) -> list[Path]:
    out = Path(out_dir) if out_dir else Path(__file__).resolve().parent
    paths = []
    for entry in LIBRARY:
        sc = build(entry)
        problems = check_expert(sc)
        if problems:
            raise RuntimeError(f"{entry.name}: {problems}")
        path = out / f"{entry.name}.json"
        save_scene(sc, path)
        paths.append(path)
    return paths


if __name__ == "__main__":
    for p in main(sys.argv[1] if len(sys.argv) > 1 else None):
        print(p)
