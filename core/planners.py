"""Planner registry by CLI name. Heavy planners are imported lazily."""

from __future__ import annotations

from typing import Any

from .errors import ConfigError

PLANNER_NAMES = ("expert", "constant-velocity", "idm", "pdm-closed", "diffusion", "coplanner", "coplanner-refine")


def make_planner(name: str, **knobs: Any):
    """Build a planner by name; knobs (K, N, tb, steps, strategy, aggregator, seed, ...) go to CoPlanner-like planners."""
    if name not in PLANNER_NAMES:
        raise ConfigError(f"planner: unknown name {name!r} (allowed: {', '.join(PLANNER_NAMES)})")
    if name in ("expert", "constant-velocity", "idm"):
        from .baselines import PLANNERS

        return PLANNERS[name]()
    if name == "pdm-closed":
        from .pdm_closed import PDMClosedPlanner

        return PDMClosedPlanner()
    from .coplanner import make_coplanner

    return make_coplanner(name, **knobs)
