"""Refine: a plan competes with IDM variants along its own path (CoPlanner "w/ refine").

PDM-Closed's steps 4-7 around any plan's path: lateral offsets of the plan's path (and, optionally,
PDM-Closed's centreline paths) times IDM speed variants, tracked and scored under the caller's
(multi-future) score; the original plan wins ties.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .datatypes import Observation
from .forecast import Forecast, ForecastConfig
from .proposals import ProposalConfig, idm_unroll
from .route import Path, extend_straight, lane_under, speed_limit_at
from .scorer import (
    ScorerConfig,
    ScoreResult,
    ScoringContext,
    ego_geometry,
    score_against_futures,
    score_candidates,
)
from .tracking import simulate_plans


@dataclass(frozen=True)
class RefineConfig:
    proposals: ProposalConfig = ProposalConfig(lateral_offsets=(0.0, -0.5, 0.5))  # [m] gentler than PDM's 1 m
    forecast: ForecastConfig = ForecastConfig()
    scorer: ScorerConfig = ScorerConfig()
    min_gain: float = 0.0  # a variant replaces the plan only if its aggregate beats it by more than this


@dataclass(frozen=True)
class RefineResult:
    """plan (T + 1, 3) the winner; candidates (C, T + 1, 3) with index 0 the original plan; states
    (C, T + 1, STATE_DIM); scores: ScoreResult of (C, E) arrays; aggregate (C,); chosen; labels (C,)."""

    plan: np.ndarray
    candidates: np.ndarray
    states: np.ndarray
    scores: ScoreResult | None
    aggregate: np.ndarray
    chosen: int
    labels: tuple[str, ...] = field(default_factory=tuple)
    observed_scores: ScoreResult | None = None  # (C,) against the observed world (CV forecast), when used

    @property
    def improved(self) -> bool:
        return self.chosen != 0


def refine_candidates(
    obs: Observation,
    plan_poses: np.ndarray,
    forecast: Forecast | None = None,
    cfg: RefineConfig = RefineConfig(),
    extra_paths: Sequence[Path] = (),
    extra_names: Sequence[str] = (),
    ignore: Sequence[str] = (),
) -> tuple[np.ndarray, tuple[str, ...]]:
    """(C, T + 1, 3) rear-axle candidates: the plan itself, then IDM speed variants x lateral offsets along
    its path, then the same speed variants along ``extra_paths`` (e.g. PDM-Closed's centreline paths),
    all unrolled in one batch.

    The path is the plan's xy polyline extended straight by ``path_extension``; IDM targets are the
    speed fractions of the lane's limit and the leading agents come from ``forecast`` (CV by default),
    minus the ``ignore`` ids (PDM's collided tokens).
    """
    plan_poses = np.asarray(plan_poses, float)
    if plan_poses.ndim != 2 or plan_poses.shape[1] != 3 or len(plan_poses) < 2:
        raise ValueError(f"refine: plan must be (T + 1 >= 2, 3) rear-axle poses, got {plan_poses.shape}")
    if not np.isfinite(plan_poses).all():
        raise ValueError("refine: plan contains NaN or infinite poses")
    if len(extra_paths) != len(extra_names):
        raise ValueError(f"refine: {len(extra_paths)} extra paths but {len(extra_names)} names")
    pc, state = cfg.proposals, obs.ego_state
    steps = len(plan_poses) - 1
    if forecast is None:
        forecast = Forecast.constant_velocity(obs, steps + 1, cfg.forecast)
    xy = extend_straight(np.concatenate([state[None, :2], plan_poses[:, :2]]), state[2], pc.path_extension)
    base = Path.from_polyline(xy, pc.path_spacing)
    paths = [base.offset(d, pc.path_spacing) for d in pc.lateral_offsets] + list(extra_paths)
    names = [f"offset {d:+.1f} m" for d in pc.lateral_offsets] + list(extra_names)
    limit = speed_limit_at(obs.map, lane_under(obs.map, state[:2], state[2], obs.route), pc.fallback_speed_limit)
    path_index = np.repeat(np.arange(len(paths)), len(pc.speed_fractions))
    v_target = np.tile(np.asarray(pc.speed_fractions) * limit, len(paths))
    ctx_red = ScoringContext.build(obs.map, obs.route, obs.ego_spec, xy, obs.traffic_lights).red_lights
    variants = idm_unroll(paths, path_index, v_target, state, forecast, obs.ego_spec, steps, ctx_red, ignore, pc)
    labels = ("plan",) + tuple(f"{n}, {f:.1f} x limit" for n in names for f in pc.speed_fractions)
    return np.concatenate([plan_poses[None], variants]), labels


def refine(
    obs: Observation,
    plan_poses: np.ndarray,
    forecasts: Sequence[Forecast],
    ctx: ScoringContext,
    window: int | None = None,
    aggregator: Callable[[np.ndarray], np.ndarray] | None = None,
    cfg: RefineConfig = RefineConfig(),
    collided_ids: Sequence[str] = (),
    extra_paths: Sequence[Path] = (),
    extra_names: Sequence[str] = (),
    observed: Forecast | None = None,
    observed_window: int = 40,
    observed_weight: float | None = None,
    plan_label: str = "plan",
) -> RefineResult:
    """Let a plan (T + 1, 3) compete with IDM variants of itself (and ``extra`` candidates) under the caller's score.

    Every candidate is tracked (LQR + bicycle) and scored against each of the E ``forecasts``
    (score_against_futures, (C, E)). ``observed`` (a CV forecast of the observation) adds one more
    column: the PDM score over ``observed_window`` steps against the world as it is observed now, as
    PDM-Closed scores. ``aggregator`` maps the (C, E [+ 1]) totals to (C,) (default: mean, CoPlanner
    passes its mean / min / CVaR); with ``observed_weight`` w the aggregate is instead
    w * observed + (1 - w) * aggregator(the E forecasts' totals). ``extra_paths`` (named ``extra_names``) add the same IDM speed
    variants along more paths, e.g. PDM-Closed's centreline paths (a hybrid refine); ``collided_ids``
    are ignored as leaders and in the collision score, as PDM does. The argmax wins; ties and gains
    <= ``cfg.min_gain`` keep the original plan (index 0). Variants' IDM sees the CV forecast of ``obs``.
    """
    if len(forecasts) == 0 and observed is None:
        raise ValueError("refine: need at least one forecast to score against")
    if observed_weight is not None and not 0.0 <= observed_weight <= 1.0:
        raise ValueError(f"refine: observed_weight must be in [0, 1], got {observed_weight}")
    candidates, labels = refine_candidates(obs, plan_poses, None, cfg, extra_paths, extra_names, collided_ids)
    labels = (plan_label,) + labels[1:]
    states = simulate_plans(obs.ego_state, candidates)
    geometry = ego_geometry(states, ctx) if len(forecasts) and observed is not None else None  # scored twice
    columns, scores, seen = [], None, None
    if len(forecasts):
        scores = score_against_futures(states, forecasts, ctx, window, collided_ids, cfg.scorer, geometry)
        columns.append(scores.total)  # (C, E)
    if observed is not None:
        w = min(observed_window, states.shape[1] - 1)
        seen = score_candidates(states, observed, ctx, w, collided_ids, cfg.scorer, geometry)
        columns.append(seen.total[:, None])  # (C, 1)
    reduce = (lambda s: s.mean(-1)) if aggregator is None else aggregator
    if observed_weight is not None and observed is not None and scores is not None:
        agg = observed_weight * seen.total + (1.0 - observed_weight) * np.asarray(reduce(scores.total), float)
    else:
        agg = np.asarray(reduce(np.concatenate(columns, 1)), float)  # over the (C, E [+ 1]) totals
    best = int(np.argmax(agg))
    if agg[best] <= agg[0] + cfg.min_gain:
        best = 0
    return RefineResult(candidates[best], candidates, states, scores, agg, best, labels, seen)
