"""CoPlanner: contingency-aware diffusion planning (paper Sec. IV), one tick as a numbered pipeline.

    1. features, context encoded once
    2. Step A: K joint short-term segments from G_shared; PDM over [0, t_b] of each ego segment
       against that segment's agents; keep score > 0, else emergency brake
    3. Step B: N long-term branches per kept segment from G_full (pivot / direct / regular)
    4. Step C: the ego branches of a group are its candidates, tracked through LQR + bicycle;
       Stage 2: PDM over [0, T] of every candidate against every future of its group, aggregated
    5. the best candidate of the whole set (groups scored as one set, ``select``); output the tracked 8 s plan

Strategies (Table II): *pivot* = Algorithm 1, *direct* = overwrite the known frames with the clean
anchor, *regular* = K x N independent full samples with no shared segment: each sample is
pre-filtered on its own [0, t_b] (each is its own anchor) and the samples are grouped K x N by
index, so Stage 2 scores each candidate against N futures exactly as for the other strategies.
The single-stage ``diffusion`` baseline (Diffusion Planner style) samples K x N full futures and
picks the best ego sample by PDM against constant-velocity forecasts.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch

from .datatypes import DT, FUTURE_FRAMES, Observation, PlanResult, Scene, SimLog, StateIndex
from .errors import ConfigError
from .forecast import Forecast
from .geometry import wrap_angle
from .plausibility import GUIDANCE_MAX, Guidance
from .records import DenoiseStep, TickRecord
from .route import route_path
from .scorer import ScoreResult, ScoringContext, score_against_futures, score_candidates, score_groups
from .tracking import simulate_plans

STRATEGIES = ("pivot", "direct", "regular")
BRAKE_PATH_OFFSET = 2.0  # [m] the emergency stop follows the route centreline within this lateral offset ...
BRAKE_PATH_HEADING = np.deg2rad(30.0)  # [rad] ... and this heading difference, else it is straight
AGGREGATORS = ("mean", "min", "cvar")


@dataclass(frozen=True)
class CoPlannerConfig:
    K: int = 3  # short-term anchors
    N: int = 3  # branches per anchor
    tb: float = 4.0  # [s] branching time t_b
    steps: int = 10  # denoising solver steps per stage
    strategy: str = "pivot"  # pivot | direct | regular
    # pivot / direct: move each branch after t_b so that it continues from its anchor's last frame
    # (G_full's continuation follows its own estimate of the anchor, ~0.2 m off at t_b); see docs/design.md
    continuity: bool = False
    # collision guidance of every solver step's x0 estimate (core.plausibility.Guidance) at this strength;
    # 0 = off (the paper's sampler; Tables I and II ran without it)
    guidance: float = 0.0
    aggregator: str = "mean"  # over the futures of a group: mean (paper) | min | cvar
    cvar_alpha: float = 0.5  # CVaR level: mean of the worst ceil(alpha * N) futures
    score_window: float = 8.0  # [s] Stage-2 PDM window T (ablation: 4 s)
    two_stage: bool = True  # False: single-stage diffusion baseline (no anchors, CV forecasts)
    refine: bool = False  # PDM-Closed-style refinement of the chosen plan
    # [m] lateral offsets of the refine variants around the plan's own path. Offsets relative to the plan
    # accumulate tick after tick (the ego drifts off the lane), so by default only speed variants compete.
    refine_offsets: tuple[float, ...] = (0.0,)
    # Hybrid refine (PDM-Hybrid style): PDM-Closed's 15 route-centreline IDM proposals compete too ...
    refine_centerline: bool = True
    # [m] lateral offsets of those centreline paths (PDM-Closed's are 0, -1, +1 m)
    refine_centerline_offsets: tuple[float, ...] = (0.0, -1.0, 1.0)
    # ... and every candidate is also scored against the observed world (CV forecast, PDM-Closed's 4 s
    # window) as one more future beside the group's generated futures.
    refine_observed: bool = True
    # Weight of that observed-world score in the refine's aggregate: None = one future among the E + 1
    # (weight 1 / (E + 1), the mean); w in [0, 1] = w * observed + (1 - w) * aggregator(generated futures).
    refine_observed_weight: float | None = None
    # pivot / direct: the previous tick's chosen anchor, one tick on, replaces one of the K fresh anchors and
    # is scored with them (core/carry.py; issue 34's consistency variant, off unless measured better)
    carry_anchor: bool = False
    # without refine, the plan output: "tracked" = the chosen candidate's LQR + bicycle rollout (which the
    # simulator's tracker then tracks a second time), "reference" = the candidate's generated ego branch, whose
    # rollout from the current state is what Stage 2 scored (as the refine outputs; issue 34, docs/design.md)
    plan_output: str = "tracked"
    seed: int = 0
    record_denoising: bool = False  # keep every denoising step in the TickRecord (the debugger)
    brake_decel: float = 4.0  # [m/s^2] emergency stop, just inside PDM's comfort bound 4.05
    checkpoint: str | None = None  # generator checkpoint folder; None = shipped
    device: str = "cpu"  # where the generator runs: cpu | cuda | cuda:N (core.device)

    def __post_init__(self):
        def check(name, ok, rng):
            if not ok:
                raise ConfigError(f"{name}: {getattr(self, name)!r} is outside its valid range {rng}")

        check("K", isinstance(self.K, int) and 1 <= self.K <= 16, "1..16")
        check("N", isinstance(self.N, int) and 1 <= self.N <= 16, "1..16")
        check("tb", 1.0 <= float(self.tb) <= 6.0, "1..6 s (and below the 8 s horizon)")
        check("steps", isinstance(self.steps, int) and 1 <= self.steps <= 100, "1..100")
        check("guidance", 0.0 <= float(self.guidance) <= GUIDANCE_MAX, f"0..{GUIDANCE_MAX:g} (0 = off)")
        check("strategy", self.strategy in STRATEGIES, "pivot | direct | regular")
        check("aggregator", self.aggregator in AGGREGATORS, "mean | min | cvar")
        check("plan_output", self.plan_output in ("tracked", "reference"), "tracked | reference")
        check("cvar_alpha", 0.0 < float(self.cvar_alpha) <= 1.0, "(0, 1]")
        check("score_window", 1.0 <= float(self.score_window) <= FUTURE_FRAMES * DT, "1..8 s")
        check("brake_decel", 0.5 <= float(self.brake_decel) <= 10.0, "0.5..10 m/s^2")
        w = self.refine_observed_weight
        check("refine_observed_weight", w is None or 0.0 <= float(w) <= 1.0, "0..1 (or None: one future of E + 1)")

    @property
    def tb_frames(self) -> int:
        return int(round(self.tb / DT))

    @property
    def sampling_guidance(self) -> Guidance | None:
        return Guidance(strength=float(self.guidance)) if self.guidance > 0 else None


def aggregate(scores: np.ndarray, how: str, alpha: float = 0.5) -> np.ndarray:
    """Aggregate (C, E) scores over futures E -> (C,): mean, min, or CVaR (mean of the worst share alpha)."""
    if how == "mean":
        return scores.mean(-1)
    if how == "min":
        return scores.min(-1)
    if how == "cvar":
        k = max(1, int(np.ceil(alpha * scores.shape[-1])))
        return np.sort(scores, -1)[..., :k].mean(-1)
    raise ConfigError(f"aggregator: unknown value {how!r} (allowed: {', '.join(AGGREGATORS)})")


def select(
    scores: list[ScoreResult | None], ok: np.ndarray, how: str, alpha: float = 0.5
) -> tuple[np.ndarray, tuple[int, int]]:
    """Stage-2 choice: aggregate each group's (N, E) totals over its futures (``None``: a dropped group)
    and take the argmax over the whole (K, N) set. ``scores`` must come from one ``score_groups`` call
    (one progress scale). ok (K, N): candidates allowed to win. Returns (agg (K, N), (k, n))."""
    agg = np.full(ok.shape, np.nan)
    for k, res in enumerate(scores):
        if res is not None:
            agg[k] = np.where(ok[k], aggregate(res.total, how, alpha), -np.inf)
    flat = np.where(np.isfinite(agg), agg, -np.inf)
    k, n = np.unravel_index(int(np.argmax(flat)), flat.shape)
    return agg, (int(k), int(n))


def brake_poses(state: np.ndarray, decel: float, horizon: int = FUTURE_FRAMES, path=None) -> np.ndarray:
    """(horizon + 1, 3) rear-axle poses of a stop at constant deceleration.

    Along ``path`` (a pdm_closed.Path, e.g. the route centreline) at the ego's current lateral offset when
    the ego is on it (offset <= BRAKE_PATH_OFFSET, heading within BRAKE_PATH_HEADING of the path's), so a
    stop in a bend stays in its lane; otherwise straight along the heading."""
    t = np.arange(horizon + 1) * DT
    v0 = max(float(state[StateIndex.VX]), 0.0)
    t_stop = v0 / decel
    s = np.where(t < t_stop, v0 * t - 0.5 * decel * t**2, 0.5 * v0 * t_stop)
    h = state[StateIndex.HEADING]
    if path is not None:
        s0 = float(path.project(state[None, :2])[0])
        ref = path.interpolate(np.array([s0]))[0]
        normal = np.array([-np.sin(ref[2]), np.cos(ref[2])])
        offset = float((state[:2] - ref[:2]) @ normal)
        along = abs(wrap_angle(h - ref[2])) <= BRAKE_PATH_HEADING
        if along and abs(offset) <= BRAKE_PATH_OFFSET and s0 + s[-1] <= path.length:
            poses = path.interpolate(s0 + s)  # (horizon + 1, 3)
            poses[:, :2] += offset * np.stack([-np.sin(poses[:, 2]), np.cos(poses[:, 2])], -1)
            poses[0] = state[:3]
            poses[:, 2] = h + np.unwrap(wrap_angle(poses[:, 2] - h))
            return poses
    return np.stack([state[0] + s * np.cos(h), state[1] + s * np.sin(h), np.full_like(t, h)], -1)


class CoPlanner:
    """The planner; ``plan`` returns a PlanResult whose info["record"] is the tick's TickRecord."""

    def __init__(self, cfg: CoPlannerConfig = CoPlannerConfig(), generator=None, name: str | None = None):
        self.cfg = cfg
        self._gen = generator
        self.name = name or ("coplanner" if cfg.two_stage else "diffusion") + ("-refine" if cfg.refine else "")
        self._scene_key = None
        self._history: list[TickRecord] = []
        self._cv_memo: tuple[Observation, dict[int, Forecast]] | None = None  # see _cv

    # ------------------------------------------------------------------ set-up
    @property
    def generator(self):
        if self._gen is None:
            from .generator import Generator

            self._gen = Generator.load(self.cfg.checkpoint, device=self.cfg.device)
        return self._gen

    def with_config(self, **changes) -> CoPlanner:
        """A planner with changed knobs sharing the loaded generator (the panel re-plans with it)."""
        return CoPlanner(replace(self.cfg, **changes), self._gen)

    def reset(self, scene: Scene) -> None:
        if self.cfg.tb_frames > self.generator.max_tb_frames:
            raise ConfigError(
                f"tb: {self.cfg.tb} s is beyond what G_shared was trained for ({self.generator.max_tb_frames * DT:.0f} s)"
            )
        from .route import Path

        self._centerline = route_path(scene.map, scene.route)
        self._brake_path = Path.from_polyline(self._centerline, 0.5) if len(self._centerline) >= 2 else None
        self._history = []
        self._pdm = None
        if self.cfg.refine and self.cfg.refine_centerline:
            self._pdm = self._refine_pdm()

    def _refine_pdm(self):
        """The per-episode PDM-Closed whose centreline paths and collided tokens the hybrid refine uses."""
        from .pdm_closed import PDMClosedConfig, PDMClosedPlanner
        from .proposals import ProposalConfig

        offsets = tuple(float(x) for x in self.cfg.refine_centerline_offsets)
        return PDMClosedPlanner(PDMClosedConfig(proposals=ProposalConfig(lateral_offsets=offsets)))

    # ------------------------------------------------------------------ helpers
    def _cv(self, obs: Observation, num_frames: int) -> Forecast:
        """The observation's constant-velocity forecast over num_frames, built once per observation (every
        future of a tick shares it: the explicit forecasts override only the generated agents)."""
        memo = self._cv_memo
        if memo is None or memo[0] is not obs:
            memo = self._cv_memo = (obs, {})
        if num_frames not in memo[1]:
            memo[1][num_frames] = Forecast.constant_velocity(obs, num_frames)
        return memo[1][num_frames]

    def _explicit_forecast(self, obs: Observation, poses: np.ndarray, feats) -> Forecast:
        """Forecast with the generated agents' futures (A, F, 3) (ego row 0 ignored), CV for the rest."""
        ids = feats.gen_ids[0]
        sel = [j for j in range(1, len(ids)) if ids[j]]
        return Forecast.with_explicit(
            obs,
            [ids[j] for j in sel],
            poses[sel],
            poses.shape[1],
            sizes=feats.gen_sizes[0, sel].numpy().astype(float),
            types=[_agent_type(int(t)) for t in feats.gen_types[0, sel]],
            cv=self._cv(obs, poses.shape[1]),
        )

    def _carried(self, obs: Observation, feats) -> torch.Tensor | None:
        """The previous tick's chosen anchor one tick on, in model units (1, A, tb, D); None when the
        previous tick chose none (a brake, the first tick)."""
        from .carry import carried_anchor
        from .features import from_world

        prev = self._history[-1] if self._history else None
        if prev is None or prev.chosen is None or len(prev.anchors) <= prev.chosen[0]:
            return None
        ids = feats.gen_ids[0]
        index = {a: i for i, a in enumerate(obs.agents.ids)}
        vel = np.zeros((len(ids), 2))
        vel[0] = obs.ego_state[StateIndex.VX] * np.array([np.cos(obs.ego_state[2]), np.sin(obs.ego_state[2])])
        for j, a in enumerate(ids[1:], start=1):
            if a in index:
                vel[j] = obs.agents.velocity[-1, index[a]]
        world = carried_anchor(
            prev.anchors[prev.chosen[0]], prev.agent_ids, ids, _current_poses(obs, feats), vel, self.cfg.tb_frames
        )
        x = from_world(world[:, 1:], feats, self.generator.feature_config)
        return torch.from_numpy(x)[None]

    def _with_now(self, world: np.ndarray, obs: Observation, feats) -> np.ndarray:
        """Prepend the current poses (A, 1, 3) to world futures (..., A, T, 3) -> (..., A, T + 1, 3)."""
        now = _current_poses(obs, feats)
        return np.concatenate([np.broadcast_to(now[:, None], (*world.shape[:-2], 1, 3)), world], -2)

    # ------------------------------------------------------------------ the tick
    def plan(self, obs: Observation) -> PlanResult:
        cfg, gen = self.cfg, self.generator
        tb = cfg.tb_frames
        timings: dict[str, float] = {}
        denoise: list[DenoiseStep] = []
        rng = torch.Generator().manual_seed(cfg.seed * 100_003 + obs.tick)
        t0 = time.perf_counter()
        ego = obs.ego_state
        sctx = ScoringContext.from_observation(obs, self._centerline)

        def lap(name: str) -> None:
            nonlocal t0
            now = time.perf_counter()
            timings[name] = (now - t0) * 1e3
            t0 = now

        # 1. features, context encoded once
        feats = gen.build_features(obs)
        ctx = gen.encode(feats)
        lap("encode")
        callback = self._recorder(denoise, feats) if cfg.record_denoising else None
        guide = cfg.sampling_guidance

        from .generator import NonFiniteOutputError

        try:
            if not cfg.two_stage:
                return self._single_stage(obs, feats, ctx, sctx, rng, callback, timings, denoise, lap)
            # 2. Step A: K short-term joint segments, pre-filter on [0, t_b]
            if cfg.strategy == "regular":
                samples = gen.sample_full(
                    ctx, None, cfg.K * cfg.N, tb, cfg.steps, "regular", rng, callback, guidance=guide
                )[0]
                full_world = self._with_now(gen.to_world(samples, feats), obs, feats)  # (KN, A, T+1, 3)
                anchors = full_world[:, :, : tb + 1]  # each sample is its own anchor
                lap("sample")
            else:
                carried = self._carried(obs, feats) if cfg.carry_anchor else None  # (1, A, tb, D) or None
                fresh = cfg.K - (carried is not None)
                anchors_x = gen.sample_shared(ctx, fresh, tb, cfg.steps, rng, callback, guide) if fresh else None
                if carried is not None:  # anchor 0: last tick's executed segment (K, A, tb, D)
                    anchors_x = carried if anchors_x is None else torch.cat([carried, anchors_x])
                anchors = self._with_now(gen.to_world(anchors_x, feats), obs, feats)  # (K, A, tb+1, 3)
                lap("sample_shared")
            prefilter, kept = self._prefilter(obs, feats, sctx, anchors)
            lap("prefilter")
            if not kept.any():
                return self._brake(
                    obs,
                    feats,
                    anchors,
                    prefilter,
                    kept,
                    timings,
                    denoise,
                    "every short-term segment scores 0 on [0, t_b]",
                    sctx,
                )

            # 3. Step B: N branches per kept segment
            if cfg.strategy == "regular":
                branches = full_world.reshape(cfg.K, cfg.N, *full_world.shape[1:])  # groups of N samples
                group_ok = kept.reshape(cfg.K, cfg.N)  # candidates that passed their own pre-filter
            else:
                keep_idx = np.flatnonzero(kept)
                x = gen.sample_full(
                    ctx,
                    anchors_x[keep_idx],
                    cfg.N,
                    tb,
                    cfg.steps,
                    cfg.strategy,
                    rng,
                    callback,
                    cfg.continuity,
                    guidance=guide,
                )
                world = self._with_now(gen.to_world(x, feats), obs, feats)  # (K', N, A, T+1, 3)
                branches = np.full((cfg.K, cfg.N, *world.shape[2:]), np.nan)
                branches[keep_idx] = world
                group_ok = np.repeat(kept[:, None], cfg.N, 1)
                lap("sample_full")
        except NonFiniteOutputError as err:
            return self._brake(
                obs,
                feats,
                None,
                None,
                np.zeros(cfg.K, bool),
                timings,
                denoise,
                f"non-finite model output ({err})",
                sctx,
            )

        # 4. Step C: ego branches are the candidates; track them; Stage 2 against every future of the group
        groups = np.flatnonzero(group_ok.any(1))
        cand_poses = branches[groups, :, 0]  # (G, N, T+1, 3)
        states = np.full((cfg.K, cfg.N, FUTURE_FRAMES + 1, ego.shape[0]), np.nan)
        states[groups] = simulate_plans(ego, cand_poses.reshape(-1, *cand_poses.shape[2:])).reshape(
            len(groups), cfg.N, FUTURE_FRAMES + 1, -1
        )
        lap("track")
        window = int(round(cfg.score_window / DT))
        scores: list[ScoreResult | None] = [None] * cfg.K
        futures = [[self._explicit_forecast(obs, branches[k, n], feats) for n in range(cfg.N)] for k in groups]
        for k, res in zip(groups, score_groups(states[groups], futures, sctx, window=window)):  # one set
            scores[k] = res  # (N cand, N fut)
        lap("score")

        # 5. the best candidate of the whole set (one progress scale, so groups compare; ties: lowest index)
        agg, (k_best, n_best) = select(scores, group_ok, cfg.aggregator, cfg.cvar_alpha)
        plan = states[k_best, n_best, :, :3].copy()
        refined = None
        if not cfg.refine and cfg.plan_output == "reference":
            plan = branches[k_best, n_best, 0].copy()  # the simulator's tracking reproduces the scored rollout
        if cfg.refine:
            best_futures = futures[int(np.flatnonzero(groups == k_best)[0])]  # built for Stage 2 already
            plan, refined = self._refine(obs, sctx, plan, best_futures, feats, window)
            lap("refine")
        return self._finish(
            feats,
            denoise,
            timings,
            anchors=anchors,
            prefilter=prefilter,
            kept=kept,
            branches=branches,
            candidates=states,
            scores=tuple(scores),
            aggregate=agg,
            chosen=(int(k_best), int(n_best)),
            plan=plan,
            refined=refined,
        )

    # ------------------------------------------------------------------ stages
    def _prefilter(self, obs, feats, sctx, anchors: np.ndarray) -> tuple[ScoreResult, np.ndarray]:
        """PDM_tb of every ego segment against its own segment's agents (the diagonal of a (K, K) scoring)."""
        ego = obs.ego_state
        n = anchors.shape[2]
        states = simulate_plans(ego, anchors[:, 0])  # (K, tb+1, STATE_DIM)
        forecasts = [self._explicit_forecast(obs, a, feats) for a in anchors]
        res = score_against_futures(states, forecasts, sctx, window=n - 1)
        diag = _diagonal(res)
        return diag, diag.total > 0.0

    def _single_stage(self, obs, feats, ctx, sctx, rng, callback, timings, denoise, lap) -> PlanResult:
        cfg, gen = self.cfg, self.generator
        samples = gen.sample_full(
            ctx, None, cfg.K * cfg.N, cfg.tb_frames, cfg.steps, "regular", rng, callback, guidance=cfg.sampling_guidance
        )[0]
        world = self._with_now(gen.to_world(samples, feats), obs, feats)  # (M, A, T+1, 3)
        lap("sample")
        states = simulate_plans(obs.ego_state, world[:, 0])  # (M, T+1, STATE_DIM)
        lap("track")
        window = int(round(cfg.score_window / DT))
        res = score_candidates(states, self._cv(obs, FUTURE_FRAMES + 1), sctx, window=window)
        lap("score")
        best = res.best
        plan = states[best, :, :3].copy()
        if not cfg.refine and cfg.plan_output == "reference":
            plan = world[best, 0].copy()
        refined = None
        if cfg.refine:
            plan, refined = self._refine(obs, sctx, plan, None, feats, window)
            lap("refine")
        return self._finish(
            feats,
            denoise,
            timings,
            anchors=np.zeros((0, world.shape[1], cfg.tb_frames + 1, 3)),
            prefilter=None,
            kept=np.zeros(0, bool),
            branches=world[None],
            candidates=states[None],
            scores=(res,),
            aggregate=res.total[None],
            chosen=(0, best),
            plan=plan,
            refined=refined,
        )

    def _refine(self, obs, sctx, plan, futures, feats, window, brake: bool = False):
        """Refinement: the plan competes with IDM speed / lateral variants along its path (and, by
        default, PDM-Closed's centreline proposals), scored against the group's futures (and the
        observed world). futures: the group's Forecasts (None: single stage). ``brake``: the plan is the
        emergency stop and only the observed world scores."""
        from .proposals import ProposalConfig
        from .refine import RefineConfig, refine

        cfg = self.cfg
        observed = None
        if brake:  # no executable generated future: PDM-Closed's view of the world decides
            forecasts, observed = [], self._cv(obs, FUTURE_FRAMES + 1)
        elif futures is None:  # single stage: its candidates were scored on the CV forecast already
            forecasts = [self._cv(obs, FUTURE_FRAMES + 1)]
        else:
            forecasts = list(futures)
            if cfg.refine_observed:
                observed = self._cv(obs, FUTURE_FRAMES + 1)
        paths, names, collided = [], (), ()
        if cfg.refine_centerline:
            if getattr(self, "_pdm", None) is None:
                self._pdm = self._refine_pdm()
            paths, names = self._pdm.refine_paths(obs)
            collided = self._pdm.collided_ids
        result = refine(
            obs,
            plan,
            forecasts,
            sctx,
            window=window,
            aggregator=lambda s: aggregate(s, cfg.aggregator, cfg.cvar_alpha),
            cfg=RefineConfig(proposals=ProposalConfig(lateral_offsets=tuple(cfg.refine_offsets))),
            collided_ids=collided,
            extra_paths=paths,
            extra_names=names,
            observed=observed,
            plan_label="emergency brake" if brake else "plan",
            observed_weight=None if cfg.refine_observed_weight is None else float(cfg.refine_observed_weight),
        )
        return result.candidates[result.chosen].copy(), result

    def _brake(self, obs, feats, anchors, prefilter, kept, timings, denoise, reason: str, sctx=None) -> PlanResult:
        """Emergency stop along the lane. With refine (and its observed-world score) on, the refine stage
        post-processes the brake as any plan: PDM-Closed's proposals scored against the observed world
        compete with it, and one that beats it replaces it (the tick is then not an emergency brake)."""
        cfg = self.cfg
        plan = brake_poses(obs.ego_state, cfg.brake_decel, path=getattr(self, "_brake_path", None))
        a = self.generator.num_agents
        refined, braking = None, True
        if cfg.refine and cfg.refine_observed and sctx is not None:
            t0 = time.perf_counter()
            plan, refined = self._refine(obs, sctx, plan, None, feats, int(round(cfg.score_window / DT)), brake=True)
            timings["refine"] = (time.perf_counter() - t0) * 1e3
            if refined.chosen != 0:
                braking = False
                reason = f"{reason}; the refine replaced the brake with {refined.labels[refined.chosen]}"
        return self._finish(
            feats,
            denoise,
            timings,
            anchors=anchors if anchors is not None else np.zeros((0, a, cfg.tb_frames + 1, 3)),
            prefilter=prefilter,
            kept=kept,
            branches=np.zeros((0, cfg.N, a, FUTURE_FRAMES + 1, 3)),
            candidates=np.zeros((0, cfg.N, FUTURE_FRAMES + 1, obs.ego_state.shape[0])),
            scores=(),
            aggregate=np.zeros((0, cfg.N)),
            chosen=None,
            plan=plan,
            emergency_brake=braking,
            reason=reason,
            refined=refined,
        )

    def _finish(self, feats, denoise, timings, **fields) -> PlanResult:
        """Wrap the tick's intermediates in a TickRecord, remember it, and return the plan."""
        record = TickRecord(
            config=asdict(self.cfg), agent_ids=feats.gen_ids[0], denoise=tuple(denoise), timings_ms=timings, **fields
        )
        self._history.append(record)
        info = {"record": record}
        if record.chosen is not None:
            info["score"] = float(record.aggregate[record.chosen])
        return PlanResult(record.plan, info=info, emergency_brake=record.emergency_brake, reason=record.reason)

    def _recorder(self, out: list, feats):
        gen = self.generator

        def callback(ev: dict) -> None:
            x_t, x0 = ev["x_t"], ev["x0"]
            out.append(
                DenoiseStep(
                    stage=ev.get("stage", ""),
                    step=int(ev["step"]),
                    num_steps=int(ev["num_steps"]),
                    h=float(ev["h"]),
                    sigma=float(ev["sigma"]),
                    x_t=gen.to_world(x_t.reshape(-1, *x_t.shape[-3:]), feats).astype(np.float32),
                    x0=gen.to_world(x0.reshape(-1, *x0.shape[-3:]), feats).astype(np.float32),
                )
            )

        return callback

    # ------------------------------------------------------------------ temporal consistency
    def consistency(self, log: SimLog) -> dict:
        """Mean shift [m] of the executed short-term segment between ticks, and the chosen-group switch rate."""
        return temporal_consistency(self._history, self.cfg.tb_frames)


def temporal_consistency(records: list[TickRecord], tb_frames: int) -> dict:
    """From consecutive TickRecords: ``consistency_shift_m`` is the mean distance over [0, t_b] between the
    plan of tick t (advanced one tick) and the plan of tick t + 1; ``consistency_switch_rate`` the share of
    ticks whose chosen anchor is not the anchor closest to the previous tick's chosen (advanced) segment;
    ``consistency_switch_chance`` that share for a choice made at random among each tick's kept anchors
    (mean of 1 - 1 / kept), the level a switch rate must beat to show consistency."""
    shifts, switches, chance = [], [], []
    for prev, cur in zip(records[:-1], records[1:]):
        p, c = prev.plan[1 : tb_frames + 1, :2], cur.plan[:tb_frames, :2]
        m = min(len(p), len(c))
        shifts.append(float(np.linalg.norm(p[:m] - c[:m], axis=1).mean()))
        if cur.chosen is None or prev.chosen is None or len(cur.anchors) < 2:
            continue
        ref = prev.anchors[prev.chosen[0], 0, 1:, :2] if len(prev.anchors) > prev.chosen[0] else p
        cand = cur.anchors[:, 0, : len(ref), :2]
        m = min(ref.shape[0], cand.shape[1])
        nearest = int(np.argmin(np.linalg.norm(cand[:, :m] - ref[None, :m], axis=-1).mean(-1)))
        switches.append(float(nearest != cur.chosen[0]))
        chance.append(1.0 - 1.0 / max(int(np.sum(cur.kept)), 1))
    return {
        "consistency_shift_m": float(np.mean(shifts)) if shifts else 0.0,
        "consistency_switch_rate": float(np.mean(switches)) if switches else 0.0,
        "consistency_switch_chance": float(np.mean(chance)) if chance else 0.0,
    }


def _agent_type(index: int):
    from .datatypes import AgentType

    return list(AgentType)[index]


def _current_poses(obs: Observation, feats) -> np.ndarray:
    """(A, 3) current world poses of the generated agents (ego rear axle first; padding at the ego)."""
    ids = feats.gen_ids[0]
    index = {a: i for i, a in enumerate(obs.agents.ids)}
    out = np.zeros((len(ids), 3))
    out[:] = obs.ego_state[:3]
    for j, a in enumerate(ids[1:], start=1):
        if a in index:
            i = index[a]
            out[j, :2] = obs.agents.xy[-1, i]
            out[j, 2] = obs.agents.heading[-1, i]
    return out


def _diagonal(res: ScoreResult) -> ScoreResult:
    """Row c of column c of a (C, C) result: candidate c against its own forecast."""
    c = np.arange(res.total.shape[0])
    kw = {}
    for name, value in res.__dict__.items():
        if isinstance(value, np.ndarray) and value.ndim == 2 and value.shape == res.total.shape:
            kw[name] = value[c, c]
        else:
            kw[name] = value
    return replace(res, **kw)


def make_coplanner(name: str, **knobs) -> CoPlanner:
    """Planners 'coplanner', 'coplanner-refine' and 'diffusion' with CLI knobs (K, N, tb, steps, ...)."""
    base = {"coplanner": {}, "coplanner-refine": {"refine": True}, "diffusion": {"two_stage": False}}[name]
    known = {f for f in CoPlannerConfig.__dataclass_fields__}
    unknown = set(knobs) - known
    if unknown:
        raise ConfigError(f"unknown knob(s) {', '.join(sorted(unknown))} (allowed: {', '.join(sorted(known))})")
    return CoPlanner(CoPlannerConfig(**{**base, **knobs}), name=name)
