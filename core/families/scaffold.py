"""The frame every family builds on: shared Params fields and their draws, the road, the decision frame,
the expert's task per outcome and the outcome-dependent fields of the FamilyOutput.

Each family keeps only what makes it that family. The helpers consume the random streams in exactly the
order the families drew them before, so scenes stay bitwise the same (tests/test_families_golden.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from ..datatypes import Agent, AgentType, Track
from .common import EGO, FULL_LOG_FRAMES, START_FRAME, Chooser, Road, agent, build_road, truncate
from .expert import EgoTask, ExpertResult
from .outcomes import make_decision
from .roads import Intersection, IntersectionSpec, RoadRef, make_ref

MIN_DECISION_FRAMES = 5  # [frames] a decision is revealed at least 0.5 s after the start frame


@dataclass(frozen=True)
class RoadParams:
    """Leading fields of a road family's Params (a dataclass base puts them first in asdict, as before)."""

    lane_width: float  # [m]
    curvature: float  # [1/m] of the middle section
    speed_limit: float  # [m/s]


@dataclass(frozen=True)
class CrossroadsParams:
    """Leading fields of an intersection family's Params."""

    half_size: float  # [m] centre to stop line
    lane_width: float  # [m]
    speed_limit: float  # [m/s]


def road_draws(rng: np.random.Generator, limit: float, width: tuple[float, float], max_curvature: float) -> dict:
    """RoadParams' values: the width, then a bend in half of the scenes."""
    return {
        "lane_width": float(rng.uniform(*width)),
        "curvature": float(rng.choice([0.0, 1.0]) * rng.uniform(-max_curvature, max_curvature)),
        "speed_limit": limit,
    }


def crossroads_draws(rng: np.random.Generator, limit: float, half_size: tuple[float, float]) -> dict:
    """CrossroadsParams' values, on a 0.5 m / 0.1 m grid so that the maps are cached."""
    return {
        "half_size": round(float(rng.uniform(*half_size)) * 2) / 2,
        "lane_width": round(float(rng.uniform(3.3, 3.7)), 1),
        "speed_limit": limit,
    }


def bent_road(
    rng: np.random.Generator,
    p: RoadParams,
    sections: tuple[float, float, float],
    n_lanes: int,
    seg_lengths: list[float],
    n_oncoming: int = 0,
) -> tuple[RoadRef, Road]:
    """A road at a random heading: straight, a bend of p.curvature, straight (section lengths in m)."""
    a, b, c = sections
    ref = make_ref((0.0, 0.0), float(rng.uniform(-np.pi, np.pi)), [(a, 0.0), (b, p.curvature), (c, 0.0)])
    return ref, build_road(ref, n_lanes, p.lane_width, seg_lengths, p.speed_limit, n_oncoming=n_oncoming)


def ego_start(v: float) -> tuple[float, float]:
    """(s at the start frame, s at frame 0) of an ego that drove at v through the history from s = 60 m."""
    s_start = 60.0 + v * START_FRAME * 0.1
    return s_start, s_start - v * START_FRAME * 0.1


def decision_frame(delay_s: float) -> int:
    return START_FRAME + max(int(round(delay_s * 10)), MIN_DECISION_FRAMES)


@dataclass(frozen=True)
class KeyAgent:
    """The agent that takes the scene's decision: one id, type and size, a track per outcome."""

    id: str
    type: AgentType
    size: tuple[float, float]

    def on(self, track: Track) -> Agent:
        return agent(self.id, self.type, self.size, track)


def ego_tasks(
    path: RoadRef, s0: float, v0: float, limit: np.ndarray, key: KeyAgent, others: list[Agent], **options
) -> Callable[[Track, int], EgoTask]:
    """task(key_track, n): the expert's task over the first n frames with the key agent on key_track.

    Its runs (the causal pre-run and one per outcome) share one conflict cache, so the agents that
    do not depend on the outcome are rasterised once.
    """
    cache: dict = {}

    def task(track: Track, n: int) -> EgoTask:
        ags = [key.on(track)] + others
        return EgoTask(
            path, s0, v0, limit, truncate(ags, n), EGO.length, EGO.width, num_frames=n, cache=cache, **options
        )

    return task


def outcome_fields(
    p,
    key: KeyAgent,
    tracks: dict[str, Track],
    others: list[Agent],
    egos: dict[str, Track | ExpertResult],
    outcome: str,
    decision: dict,
    problems: dict[str, list[str]] | None = None,
) -> dict:
    """The FamilyOutput fields that follow the decision: the chosen outcome's ego and agents, the others
    as alternatives (every outcome's expert is validated), the decision and the parameters."""
    problems = problems or {o: [] for o in tracks}
    egos = {o: e.track if isinstance(e, ExpertResult) else e for o, e in egos.items()}
    agents = {o: [key.on(tracks[o])] + others for o in tracks}
    return {
        "ego": egos[outcome],
        "agents": agents[outcome],
        "decisions": [decision],
        "params": asdict(p),
        "problems": problems[outcome],
        "alternatives": {o: (egos[o], agents[o], problems[o]) for o in tracks if o != outcome},
    }


def crossroads_spec(p: CrossroadsParams) -> IntersectionSpec:
    return IntersectionSpec(p.half_size, 120.0, p.lane_width, p.speed_limit, None)


def crossroads_map(inter: Intersection) -> dict:
    """The FamilyOutput map fields of an intersection (its prebuilt MapData keeps the polygon caches)."""
    return {
        "lanes": inter.lanes,
        "crosswalks": inter.crosswalks,
        "drivable_areas": inter.drivable_areas,
        "stop_lines": inter.stop_lines,
        "map_data": inter.map_data,
    }


def unfinished(runs: dict[str, ExpertResult], num_frames: int, problem: str) -> dict[str, list[str]]:
    """Per outcome, ``problem`` where a full-length log does not show the ego's lane change (shorter logs
    may end before it)."""
    done = {o: r.lane_change_frame is not None or num_frames < FULL_LOG_FRAMES for o, r in runs.items()}
    return {o: [] if done[o] else [problem] for o in runs}


def background(rng: np.random.Generator, **counts: tuple[int, int]) -> dict:
    """The last Params draws: background agent counts (integers in [lo, hi), in the order given), then
    the seed of the stream that places the background (its own stream: the agents never shift the
    parameters)."""
    out = {name: int(rng.integers(*bounds)) for name, bounds in counts.items()}
    out["bg_seed"] = int(rng.integers(2**31))
    return out


def decide(choose: Chooser, prob: float, kind: str, key: KeyAgent, tracks: dict[str, Track], feats: dict):
    """(outcome, the decision's metadata record) for p(first outcome) = prob; tracks in OUTCOMES order."""
    outcome = choose(prob)
    return outcome, make_decision(key.id, kind, tuple(tracks), prob, outcome, tracks, feats)
