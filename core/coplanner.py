"""CoPlanner: contingency-aware diffusion planning (paper Sec. IV), one tick as a numbered pipeline.

    1. features, context encoded once (``_begin``)
    2. Step A: K joint short-term segments from G_shared (``strategy.sample_anchors``); PDM over
       [0, t_b] of each ego segment against that segment's agents; keep score > 0, else emergency brake
    3. Step B: N long-term branches per kept segment from G_full (``strategy.branches``)
    4. Step C: the ego branches of a group are its candidates, tracked through LQR + bicycle (``_track``);
       Stage 2: PDM over [0, T] of every candidate against every future of its group, aggregated (``_score``)
    5. the best candidate of the (K, N) set by its aggregate (``select``); output the tracked 8 s plan
    6. with refine: PDM-Closed-style refinement of the chosen plan (``_refine``)

The strategies of Table II (pivot / direct / regular) are objects in core.strategies. The single-stage
``diffusion`` baseline (Diffusion Planner style) samples K x N full futures and picks the best ego
sample by PDM against constant-velocity forecasts. The knobs are core.coplanner_config's; each stage
reads its concern (``self.sampling``, ``self.scoring``, ``self.refining``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from functools import partial

import numpy as np

from .brake import brake_poses, stop_distances
from .carry import carried_anchor
from .coplanner_config import AGGREGATORS, CoPlannerConfig, SamplingConfig
from .datatypes import DT, FUTURE_FRAMES, AgentType, Observation, PlanResult, Scene, SimLog, StateIndex
from .errors import ConfigError, NonFiniteOutputError
from .features import from_world
from .forecast import Forecast
from .noise import Noise
from .pdm_closed import PDMClosedConfig, PDMClosedPlanner
from .planners import make_planner
from .proposals import ProposalConfig
from .records import DenoiseStep, TickRecord
from .refine import RefineConfig, refine
from .route import Path, route_path
from .runtime import GraphRuntime, load_generator
from .scorer import ScoreResult, ScoringContext, score_against_futures, score_candidates, score_groups
from .strategies import independent_samples, strategy_named
from .tracking import simulate_plans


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


class Timer:
    """Wall time [ms] of a tick's named stages: ``with timer("score"): ...`` (TickRecord.timings_ms)."""

    def __init__(self):
        self.ms: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] = (time.perf_counter() - t0) * 1e3


@dataclass
class Tick:
    """One tick's state, shared by its stages: the observation, the sampling knobs, features, encoded
    context, scoring context, the sampler's rng and denoising callback, the stage timer and the recorded
    denoising steps."""

    obs: Observation
    sampling: SamplingConfig
    gen: object  # what samples this tick: core.runtime.GraphRuntime, or core.generator.Generator (CoPlanner._sampler)
    feats: object
    ctx: object
    sctx: ScoringContext
    rng: Noise  # torch's CPU stream of the tick's seed
    callback: Callable | None
    timer: Timer = field(default_factory=Timer)
    denoise: list[DenoiseStep] = field(default_factory=list)
    carried: Callable = lambda: None  # () -> the previous tick's chosen anchor one tick on (carry_anchor), or None

    def world(self, x) -> np.ndarray:
        """Samples (..., A, T, D) -> world poses (..., A, T + 1, 3) with the current poses as frame 0."""
        world = self.gen.to_world(x, self.feats)
        now = _current_poses(self.obs, self.feats)
        return np.concatenate([np.broadcast_to(now[:, None], (*world.shape[:-2], 1, 3)), world], -2)


def select(
    scores: list[ScoreResult | None], ok: np.ndarray, how: str, alpha: float = 0.5
) -> tuple[np.ndarray, tuple[int, int]]:
    """Stage-2 choice: aggregate each group's (N, E) totals over its futures (``None``: a dropped group)
    and take the argmax over the whole (K, N) set (ties: lowest index). ok (K, N): candidates allowed to
    win. Returns (agg (K, N), (k, n))."""
    agg = np.full(ok.shape, np.nan)
    for k, res in enumerate(scores):
        if res is not None:
            agg[k] = np.where(ok[k], aggregate(res.total, how, alpha), -np.inf)
    flat = np.where(np.isfinite(agg), agg, -np.inf)
    k, n = np.unravel_index(int(np.argmax(flat)), flat.shape)
    return agg, (int(k), int(n))


def output_plan(tracked: np.ndarray, reference: np.ndarray, how: str, refine: bool) -> np.ndarray:
    """The chosen candidate's plan (T + 1, 3): its tracked rollout, or (plan_output "reference", without refine)
    its generated ego branch, whose rollout from the current state is what Stage 2 scored."""
    return (reference if how == "reference" and not refine else tracked[:, :3]).copy()


class CoPlanner:
    """The planner; ``plan`` returns a PlanResult whose info["record"] is the tick's TickRecord."""

    def __init__(self, cfg: CoPlannerConfig = CoPlannerConfig(), generator=None, name: str | None = None):
        self.cfg = cfg
        self._gen = generator
        self.name = name or ("coplanner" if cfg.two_stage else "diffusion") + ("-refine" if cfg.refine else "")
        self.strategy = strategy_named(cfg.strategy)  # Table II: how Steps A and B sample
        # the knobs by concern, as each stage reads them
        self.sampling, self.scoring, self.refining = cfg.sampling, cfg.scoring, cfg.refining
        self._history: list[TickRecord] = []
        self._cv_memo: tuple[Observation, dict[int, Forecast]] | None = None  # see _cv
        self._gen_memo: tuple | None = None  # see _generated
        # per episode (reset): the route centreline, the brake's path along it, the refine's PDM-Closed
        self._centerline: np.ndarray | None = None
        self._brake_path = None
        self._pdm = None

    # ------------------------------------------------------------------ set-up
    @property
    def generator(self):
        """The checkpoint's GraphRuntime (torch-free) where one serves, else its torch Generator (``load_generator``);
        or the generator this planner was given."""
        if self._gen is None:
            self._gen = load_generator(self.cfg.checkpoint, device=self.cfg.device)
        return self._gen

    def _sampler(self):
        """What samples a tick with this planner's knobs: the generator's GraphRuntime where it serves them (the same
        samples as the torch Generator's graph path, without torch's dispatch), else the torch Generator."""
        gen = self.generator
        if isinstance(gen, GraphRuntime):
            return gen if gen.serves(self.sampling) else gen.torch()
        rt = gen.runtime()
        return rt if rt is not None and rt.serves(self.sampling) else gen

    def with_config(self, **changes) -> CoPlanner:
        """A planner with changed knobs sharing the loaded generator (the panel re-plans with it)."""
        return CoPlanner(replace(self.cfg, **changes), self._gen)

    def reset(self, scene: Scene) -> None:
        if self.cfg.tb_frames > self.generator.max_tb_frames:
            raise ConfigError(
                f"tb: {self.cfg.tb} s is beyond what G_shared was trained for ({self.generator.max_tb_frames * DT:.0f} s)"
            )

        self._centerline = route_path(scene.map, scene.route)
        self._brake_path = Path.from_polyline(self._centerline, 0.5) if len(self._centerline) >= 2 else None
        self._history = []
        self._pdm = None
        if self.refining.enabled and self.refining.centerline:
            self._pdm = self._refine_pdm()

    def _refine_pdm(self):
        """The per-episode PDM-Closed whose centreline paths and collided tokens the hybrid refine uses."""
        offsets = self.refining.centerline_offsets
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
        return self._explicit_forecasts(obs, poses[None], feats)[0]

    def _explicit_forecasts(self, obs: Observation, poses: np.ndarray, feats) -> list[Forecast]:
        """``_explicit_forecast`` of each of M joint futures (M, A, F, 3), built together."""
        sel, ids, sizes, types = self._generated(feats)
        frames = poses.shape[-2]
        return Forecast.with_explicit_many(
            obs, ids, poses[:, sel], frames, sizes=sizes, types=types, cv=self._cv(obs, frames)
        )

    def _generated(self, feats) -> tuple:
        """The generated agents' rows, ids, sizes (A', 2) and types, read once per tick's features (its 12
        forecasts share them; reading torch tensors agent by agent cost ~0.3 ms per forecast)."""
        memo = self._gen_memo
        if memo is None or memo[0] is not feats:
            ids = feats.gen_ids[0]
            sel = [j for j in range(1, len(ids)) if ids[j]]
            sizes = np.asarray(feats.gen_sizes[0, sel], float)
            memo = self._gen_memo = (
                feats,
                sel,
                [ids[j] for j in sel],
                sizes,
                [_agent_type(int(t)) for t in feats.gen_types[0, sel]],
            )
        return memo[1:]

    def _carried(self, obs: Observation, feats) -> np.ndarray | None:
        """The previous tick's chosen anchor one tick on, in model units (1, A, tb, D); None when the
        previous tick chose none (a brake, the first tick)."""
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
        return np.asarray(x, np.float32)[None]

    # ------------------------------------------------------------------ the tick (Sec. IV)
    def plan(self, obs: Observation) -> PlanResult:
        t = self._begin(obs)  # 1. features, context encoded once
        if not self.scoring.two_stage:
            return self._single_stage(t)
        try:
            anchors = self.strategy.sample_anchors(t)  # 2. Step A: K short-term joint segments
            prefilter, kept = self._prefilter(t, anchors.world)  # PDM over [0, t_b], keep score > 0
            if not kept.any():
                reason = "every short-term segment scores 0 on [0, t_b]"
                return self._brake(t, reason, anchors.world, prefilter, kept)
            branches, competes = self.strategy.branches(t, anchors, kept)  # 3. Step B: N branches per anchor
        except NonFiniteOutputError as err:
            return self._brake(t, f"non-finite model output ({err})", kept=np.zeros(self.sampling.K, bool))
        groups = np.flatnonzero(competes.any(1))
        states = self._track(t, branches, groups)  # 4. Step C: the ego branches tracked (LQR + bicycle)
        futures, scores = self._score(t, branches, states, groups)  # Stage 2 against every future
        agg, chosen = select(scores, competes, self.scoring.aggregator, self.scoring.cvar_alpha)  # 5. the best
        plan = output_plan(states[chosen], branches[chosen][0], self.scoring.plan_output, self.refining.enabled)
        refined = None
        if self.refining.enabled:  # 6. refine the chosen plan
            group_futures = futures[int(np.flatnonzero(groups == chosen[0])[0])]  # built for Stage 2 already
            with t.timer("refine"):
                plan, refined = self._refine(t, plan, group_futures)
        return self._finish(
            t, anchors=anchors.world, prefilter=prefilter, kept=kept, branches=branches, candidates=states,
            scores=tuple(scores), aggregate=agg, chosen=chosen, plan=plan, refined=refined,
        )  # fmt: skip

    # ------------------------------------------------------------------ stages
    def _begin(self, obs: Observation) -> Tick:
        """The tick's state: scoring context, features, the context encoded once, rng, denoising recorder."""
        cfg, gen = self.cfg, self._sampler()
        timer = Timer()
        rng = Noise(cfg.seed * 100_003 + obs.tick)
        sctx = ScoringContext.from_observation(obs, self._centerline)
        with timer("encode"):
            feats = gen.build_features(obs)
            ctx = gen.encode(feats)
        denoise: list[DenoiseStep] = []
        callback = self._recorder(denoise, feats) if cfg.record_denoising else None
        return Tick(
            obs, self.sampling, gen, feats, ctx, sctx, rng, callback, timer, denoise, lambda: self._carried(obs, feats)
        )  # fmt: skip

    def _prefilter(self, t: Tick, anchors: np.ndarray) -> tuple[ScoreResult, np.ndarray]:
        """PDM_tb of every ego segment against its own segment's agents (the diagonal of a (K, K) scoring)."""
        with t.timer("prefilter"):
            n = anchors.shape[2]
            states = simulate_plans(t.obs.ego_state, anchors[:, 0])  # (K, tb+1, STATE_DIM)
            forecasts = self._explicit_forecasts(t.obs, anchors, t.feats)
            res = score_against_futures(states, forecasts, t.sctx, window=n - 1)
            diag = _diagonal(res)
            return diag, diag.total > 0.0

    def _track(self, t: Tick, branches: np.ndarray, groups: np.ndarray) -> np.ndarray:
        """(K, N, T + 1, STATE_DIM) the competing groups' ego branches tracked through LQR + bicycle (NaN else)."""
        cfg, ego = self.sampling, t.obs.ego_state
        with t.timer("track"):
            poses = branches[groups, :, 0]  # (G, N, T+1, 3)
            states = np.full((cfg.K, cfg.N, FUTURE_FRAMES + 1, ego.shape[0]), np.nan)
            tracked = simulate_plans(ego, poses.reshape(-1, *poses.shape[2:]))
            states[groups] = tracked.reshape(len(groups), cfg.N, FUTURE_FRAMES + 1, -1)
            return states

    def _score(self, t: Tick, branches, states, groups) -> tuple[list, list[ScoreResult | None]]:
        """Stage 2: PDM over [0, T] of every candidate against every future of its group. Returns the
        groups' futures (Forecasts) and, per group k, its (N cand, N fut) result (None: dropped)."""
        (K, N), sc = (self.sampling.K, self.sampling.N), self.scoring
        with t.timer("score"):
            scores: list[ScoreResult | None] = [None] * K
            flat = self._explicit_forecasts(t.obs, branches[groups].reshape(-1, *branches.shape[2:]), t.feats)
            futures = [flat[i * N : (i + 1) * N] for i in range(len(groups))]
            for k, res in zip(groups, score_groups(states[groups], futures, t.sctx, window=sc.window)):
                scores[k] = res
            return futures, scores

    def _single_stage(self, t: Tick) -> PlanResult:
        """The diffusion baseline: K x N full samples, the best ego sample by PDM against CV forecasts."""
        world = independent_samples(t)  # (M, A, T+1, 3)
        with t.timer("track"):
            states = simulate_plans(t.obs.ego_state, world[:, 0])  # (M, T+1, STATE_DIM)
        with t.timer("score"):
            res = score_candidates(states, self._cv(t.obs, FUTURE_FRAMES + 1), t.sctx, window=self.scoring.window)
        best = res.best
        plan = output_plan(states[best], world[best, 0], self.scoring.plan_output, self.refining.enabled)
        refined = None
        if self.refining.enabled:
            with t.timer("refine"):
                plan, refined = self._refine(t, plan, None)
        return self._finish(
            t, anchors=np.zeros((0, world.shape[1], t.sampling.tb_frames + 1, 3)), prefilter=None, kept=np.zeros(0, bool),
            branches=world[None], candidates=states[None], scores=(res,), aggregate=res.total[None], chosen=(0, best),
            plan=plan, refined=refined,
        )  # fmt: skip

    def _refine(self, t: Tick, plan, futures, brake: bool = False):
        """Refinement: the plan competes with IDM speed / lateral variants along its path (and, by
        default, PDM-Closed's centreline proposals), scored against the group's futures (and the
        observed world). futures: the group's Forecasts (None: single stage). ``brake``: the plan is the
        emergency stop and only the observed world scores."""
        rc, sc, obs = self.refining, self.scoring, t.obs
        observed = None
        if brake:  # no executable generated future: PDM-Closed's view of the world decides
            forecasts, observed = [], self._cv(obs, FUTURE_FRAMES + 1)
        elif futures is None:  # single stage: its candidates were scored on the CV forecast already
            forecasts = [self._cv(obs, FUTURE_FRAMES + 1)]
        else:
            forecasts = list(futures)
            if rc.observed:
                observed = self._cv(obs, FUTURE_FRAMES + 1)
        paths, names, collided = [], (), ()
        if rc.centerline:
            if self._pdm is None:
                self._pdm = self._refine_pdm()
            paths, names = self._pdm.refine_paths(obs)
            collided = self._pdm.collided_ids
        result = refine(
            obs,
            plan,
            forecasts,
            t.sctx,
            window=sc.window,
            aggregator=lambda s: aggregate(s, sc.aggregator, sc.cvar_alpha),
            cfg=RefineConfig(proposals=ProposalConfig(lateral_offsets=rc.offsets)),
            collided_ids=collided,
            extra_paths=paths,
            extra_names=names,
            observed=observed,
            plan_label="emergency brake" if brake else "plan",
            observed_weight=rc.observed_weight,
        )
        return result.candidates[result.chosen].copy(), result

    def _brake(self, t: Tick, reason: str, anchors=None, prefilter=None, kept=None) -> PlanResult:
        """The emergency stop along the lane (core.brake). With refine (and its observed-world score) on,
        the refine stage post-processes the brake as any plan: PDM-Closed's proposals scored against the
        observed world compete with it, and one that beats it replaces it (the tick is then not an
        emergency brake)."""
        cfg = self.sampling
        state = t.obs.ego_state
        plan = brake_poses(state, stop_distances(state[StateIndex.VX], self.cfg.brake_decel), path=self._brake_path)
        a = self.generator.num_agents
        refined, braking = None, True
        if self.refining.enabled and self.refining.observed:
            with t.timer("refine"):
                plan, refined = self._refine(t, plan, None, brake=True)
            if refined.chosen != 0:
                braking = False
                reason = f"{reason}; the refine replaced the brake with {refined.labels[refined.chosen]}"
        return self._finish(
            t, anchors=anchors if anchors is not None else np.zeros((0, a, cfg.tb_frames + 1, 3)), prefilter=prefilter,
            kept=kept, branches=np.zeros((0, cfg.N, a, FUTURE_FRAMES + 1, 3)),
            candidates=np.zeros((0, cfg.N, FUTURE_FRAMES + 1, t.obs.ego_state.shape[0])), scores=(),
            aggregate=np.zeros((0, cfg.N)), chosen=None, plan=plan, emergency_brake=braking, reason=reason,
            refined=refined,
        )  # fmt: skip

    def _finish(self, t: Tick, **fields) -> PlanResult:
        """Wrap the tick's intermediates in a TickRecord, remember it, and return the plan."""
        record = TickRecord(
            config=asdict(self.cfg), agent_ids=t.feats.gen_ids[0], denoise=tuple(t.denoise), timings_ms=t.timer.ms,
            **fields,
        )  # fmt: skip
        if self._history and self._history[-1].denoise:  # only the latest tick keeps its steps (~3 MB a tick)
            self._history[-1] = replace(self._history[-1], denoise=())
        self._history.append(record)
        info = {"record": record}
        if record.chosen is not None:
            info["score"] = float(record.aggregate[record.chosen])
        return PlanResult(record.plan, info=info, emergency_brake=record.emergency_brake, reason=record.reason)

    def _recorder(self, out: list, feats):
        convert = partial(self.generator.to_world, feats=feats)  # one per tick: denoise_xy checks steps share it

        def callback(ev: dict) -> None:
            x_t, x0 = ev["x_t"], ev["x0"]
            out.append(
                DenoiseStep(
                    stage=ev.get("stage", ""),
                    step=int(ev["step"]),
                    num_steps=int(ev["num_steps"]),
                    h=float(ev["h"]),
                    sigma=float(ev["sigma"]),
                    samples=tuple(_model_units(x) for x in (x_t, x0)),
                    to_world=convert,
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


def _model_units(x) -> np.ndarray:
    """A sampler state (..., A, T, D) (numpy, or a torch tensor) as its own float32 array (B, A, T, D) (the
    sampler's arrays move on)."""
    if hasattr(x, "detach"):  # torch, perhaps on a GPU
        x = x.detach().cpu().numpy()
    return np.array(x.reshape(-1, *x.shape[-3:]), np.float32)


def _agent_type(index: int):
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
    """Planners 'coplanner', 'coplanner-refine' and 'diffusion' with flat knobs (K, N, tb, steps, ...)."""
    return make_planner(name, **knobs)
