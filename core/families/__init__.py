"""Procedural scenario families with stochastic, outcome-labelled agent decisions.

    generate_scene(family, seed)   deterministic Scene (171 frames, start_frame 20) whose expert passes check_expert
    generate_scene_outcomes(...)   that scene under each outcome of its decision
    split_items(split, n)          (family, seed) pairs of the train / val / test-hard / hard splits
    classify_outcome(...)          which outcome of a decision a future agent track shows
    check_expert(scene)            problems with the logged expert (empty: good driving)

Each family lives in its own module with ``Params``, ``sample(rng)``, ``probability(features)``
and ``build(params, choose, num_frames)``; the frame they share (common Params fields and
draws, the expert's tasks, the decision record) is ``scaffold.py``. One agent per scene takes a
binary decision, revealed 0.5-3 s after the start frame, with a probability that is a logistic
function of quantities observable at the start frame (``decision["features"]``; t = time, thw = time headway):

    merge                    p(yield)   = sigmoid(0.2 (ego lead over the key car - 1 m) + 0.5 dv)
    unprotected_left         p(yield)   = sigmoid(t_onc - t_ego - 3.3 - 0.15 (v_onc - 9))
    cut_in                   p(cut_in)  = sigmoid(5 (drift - 0.35) + 1.5 (thw - 1.8) + 0.4 (dv - 1))
    lead_brake               p(brake)   = sigmoid(4 (lead decel over the last 1 s - 0.3) + 0.8 (thw - 2.4))
    pedestrian_crossing      p(cross)   = sigmoid(0.8 (t_ego to crossing - 7) + 2 (v_ped approach - 0.5))
    lane_change              p(yield)   = sigmoid(0.3 (rear gap - 7) - (dv - 1))
    signalised_intersection  p(go)      = sigmoid(2.5 (3.7 - t_lead to its line))
    narrow_passing           p(yield)   = sigmoid(1.2 (t_onc - t_ego - 4.1) + 1.5 (protrusion - 0.9))

The expert (``expert.py``) is generated after the agents and reacts causally to them, so its
history is the same under both outcomes. A parameter set is kept only if the expert of *both*
outcomes passes ``check_expert`` (rejecting on the sampled outcome alone would bias the outcome
frequencies away from the probabilities); otherwise the seed is re-sampled (``attempt``).
See scenarios/FORMAT.md for the metadata written.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from types import ModuleType

import numpy as np

from ..datatypes import DT, Agent, AgentType, EgoSpec, Scene
from . import (
    cut_in,
    hesitant_crossing,
    lane_change,
    lead_brake,
    merge,
    narrow_passing,
    pedestrian_crossing,
    signalised_intersection,
    unprotected_left,
)
from .checks import CheckConfig, check_expert
from .common import GENERATOR_VERSION, LICENSE, START_FRAME, FamilyOutput, make_map, mission_route
from .outcomes import classify_outcome, outcome_position
from .splits import FAMILIES, HARD_FAMILIES, interactivity, split_items

MODULES: dict[str, ModuleType] = {
    "merge": merge,
    "unprotected_left": unprotected_left,
    "cut_in": cut_in,
    "lead_brake": lead_brake,
    "pedestrian_crossing": pedestrian_crossing,
    "lane_change": lane_change,
    "signalised_intersection": signalised_intersection,
    "narrow_passing": narrow_passing,
    "hesitant_crossing": hesitant_crossing,
}


@dataclass(frozen=True)
class GenerationConfig:
    max_attempts: int = 40  # re-sample (deterministically) until the expert passes check_expert


GENERATION = GenerationConfig()


class GenerationError(RuntimeError):
    """No attempt produced a scene whose expert passes check_expert."""


def generate_scene(
    family: str,
    seed: int,
    num_frames: int | None = None,
    *,
    outcome: str | None = None,
    params: dict | None = None,
    validate: bool = True,
) -> Scene:
    """Deterministic scene of ``family`` for ``seed`` (start_frame 20; 171 frames = 2 s + 15 s + 1, or the
    family's ``NUM_FRAMES``: the hard families' episodes are shorter).

    outcome forces the sampled decision's outcome, params overrides sampled parameters by name
    (both for the curated library and tests). Attempts are re-sampled from (family, seed, attempt)
    until check_expert passes (validate=False skips the check: faster, no guarantee).
    """
    if family not in MODULES:
        raise ValueError(f"unknown family {family!r} (known: {', '.join(FAMILIES)})")
    mod = MODULES[family]
    num_frames = num_frames or getattr(mod, "NUM_FRAMES", 171)
    if outcome is not None and outcome not in mod.OUTCOMES:
        raise ValueError(f"{family}: unknown outcome {outcome!r} (allowed: {', '.join(mod.OUTCOMES)})")
    last: list[str] = []
    for attempt in range(GENERATION.max_attempts):
        scene, out = _build(family, seed, attempt, num_frames, outcome, params)
        last = out.problems + (check_expert(scene) if validate else [])
        if validate:
            for alt, (ego_track, agents, problems) in out.alternatives.items():
                alt_scene = replace(scene, ego=replace(scene.ego, track=ego_track), agents=tuple(agents))
                last += [f"[{alt}] {x}" for x in problems + check_expert(alt_scene)]
        if not last:
            return scene
    raise GenerationError(f"{family} seed {seed}: no valid scene in {GENERATION.max_attempts} attempts: {last}")


def generate_scene_outcomes(family: str, seed: int, num_frames: int | None = None) -> dict[str, Scene]:
    """The scene of ``generate_scene(family, seed)`` under each outcome of its decision, in ``OUTCOMES``
    order: the same parameters and attempt (every attempt is validated under all outcomes), so the
    others are built at the accepted attempt without checking them again."""
    outcomes = MODULES[family].OUTCOMES if family in MODULES else (None,)
    first = generate_scene(family, seed, num_frames, outcome=outcomes[0])
    num_frames = first.num_frames
    attempt = first.metadata["attempt"]
    rest = {o: _build(family, seed, attempt, num_frames, o, None)[0] for o in outcomes[1:]}
    return {outcomes[0]: first, **rest}


def _build(family: str, seed: int, attempt: int, num_frames: int, outcome: str | None, params: dict | None):
    """One attempt's (Scene, FamilyOutput), unchecked."""
    mod = MODULES[family]
    rng = np.random.default_rng([(FAMILIES + HARD_FAMILIES).index(family), seed, attempt])
    p = mod.sample(rng)
    if params:
        p = replace(p, **params)
    u = float(rng.random())  # drawn after the parameters: the outcome does not shift them

    def choose(prob: float) -> str:
        return outcome or (mod.OUTCOMES[0] if u < prob else mod.OUTCOMES[1])

    out = mod.build(p, choose, num_frames)
    return _assemble(family, seed, attempt, out, mod.OUTCOMES), out


def _assemble(family: str, seed: int, attempt: int, out: FamilyOutput, outcomes: tuple[str, ...] = ()) -> Scene:
    spec = EgoSpec()
    ego = Agent("ego", AgentType.VEHICLE, spec.length, spec.width, out.ego)
    name = f"{family}_{seed}"
    meta = {
        "name": name,
        "description": out.description,
        "source": f"procedural:{family}",
        "license": LICENSE,
        "family": family,
        "seed": seed,
        "attempt": attempt,
        "generator_version": GENERATOR_VERSION,
        "decisions": out.decisions,
        "params": out.params,
    }
    return Scene(
        name=name,
        dt=DT,
        start_frame=START_FRAME,
        map=make_map(out),
        route=mission_route(out, outcomes),
        ego=ego,
        agents=tuple(out.agents),
        traffic_lights=out.lights,
        ego_spec=spec,
        metadata=meta,
    )


__all__ = [
    "FAMILIES",
    "HARD_FAMILIES",
    "MODULES",
    "CheckConfig",
    "GenerationError",
    "check_expert",
    "classify_outcome",
    "outcome_position",
    "generate_scene",
    "generate_scene_outcomes",
    "interactivity",
    "split_items",
]
