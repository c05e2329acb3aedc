"""The planner registry: every planner by its CLI name, what it is, and which knobs it takes.

The CLI's --planner choices, its "knob not used by this planner" errors, the benchmark's model-based
planners and the panel's CoPlanner-family switch all read ``PLANNERS``. Each planner family imports
when it is built (torch only with a model-based planner).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .coplanner_config import KNOBS
from .errors import ConfigError


@dataclass(frozen=True)
class PlannerSpec:
    name: str
    help: str
    knobs: tuple[str, ...] = ()  # the CoPlanner knobs it reads (core.coplanner_config.KNOBS)
    base: tuple[tuple[str, Any], ...] = ()  # CoPlannerConfig fields that define it (refine, two_stage)

    @property
    def uses_model(self) -> bool:
        """Whether it samples the generator (its checkpoint is part of what it is)."""
        return "checkpoint" in self.knobs


_ALL = tuple(KNOBS)
_REFINE = tuple(k for k, v in KNOBS.items() if v.concern == "refine")
_COPLANNER = tuple(k for k in _ALL if k not in _REFINE)
# the single-stage baseline samples K x N full futures and scores them against CV forecasts: no
# branching strategy, no continuity at t_b, no aggregation over futures (its refine aggregates over one)
_DIFFUSION = tuple(k for k in _ALL if k not in ("strategy", "continuity", "aggregator", "cvar_alpha", "carry_anchor"))

PLANNERS: dict[str, PlannerSpec] = {
    s.name: s
    for s in (
        PlannerSpec("expert", "replays the logged ego track"),
        PlannerSpec("constant-velocity", "keeps the current speed and heading"),
        PlannerSpec("idm", "IDM along the route centreline"),
        PlannerSpec("pdm-closed", "PDM-Closed: 15 centreline IDM proposals scored by PDM"),
        PlannerSpec("diffusion", "single-stage diffusion baseline", _DIFFUSION, (("two_stage", False),)),
        PlannerSpec("coplanner", "CoPlanner (Sec. IV)", _COPLANNER),
        PlannerSpec("coplanner-refine", "CoPlanner with the hybrid PDM refine", _ALL, (("refine", True),)),
    )
}
PLANNER_NAMES = tuple(PLANNERS)
DEFAULT_PLANNER = "coplanner"
MODEL_PLANNERS = tuple(n for n, s in PLANNERS.items() if s.uses_model)


def planner_spec(name: str) -> PlannerSpec:
    if name not in PLANNERS:
        raise ConfigError(f"planner: unknown name {name!r} (allowed: {', '.join(PLANNER_NAMES)})")
    return PLANNERS[name]


def make_planner(name: str, **knobs: Any):
    """Build a planner by name; knobs (K, N, tb, steps, strategy, aggregator, seed, ...) go to CoPlanner-like
    planners (the others ignore them: the CLI reports a knob the planner does not use)."""
    spec = planner_spec(name)
    if name in ("expert", "constant-velocity", "idm"):
        from .baselines import PLANNERS as BASELINES  # lazy: scipy (core.baselines)

        return BASELINES[name]()
    if name == "pdm-closed":
        from .pdm_closed import PDMClosedPlanner  # lazy: startup (its scorer stack; the IDM start-up needs none)

        return PDMClosedPlanner()
    from .coplanner import CoPlanner, CoPlannerConfig  # lazy: torch (model planners: the torch Generator, or onnx)

    known = set(CoPlannerConfig.__dataclass_fields__)
    unknown = set(knobs) - known
    if unknown:
        raise ConfigError(f"unknown knob(s) {', '.join(sorted(unknown))} (allowed: {', '.join(sorted(known))})")
    return CoPlanner(CoPlannerConfig(**{**dict(spec.base), **knobs}), name=name)
