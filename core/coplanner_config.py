"""CoPlannerConfig: every CoPlanner knob with its help, unit and range (core.knobs), grouped by the
stage that reads it: sampling (Steps A / B), scoring (pre-filter, Stage 2, selection), refine.

Callers build it flat (``CoPlannerConfig(K=5, refine=True)``: the CLI, the panel and the benchmark's
variants name knobs flat); each stage reads its own concern's view, ``cfg.sampling``, ``cfg.scoring``,
``cfg.refining``.

The CLI options of run / simulate / benchmark and the viser panel's controls are generated from
``KNOBS``; ``__post_init__`` checks the same ranges. Torch-free, so ``--help`` loads no model.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from .datatypes import DT
from .knobs import Knob, knob, knobs_of

STRATEGIES = ("pivot", "direct", "regular")
AGGREGATORS = ("mean", "min", "cvar")
PLAN_OUTPUTS = ("tracked", "reference")
GUIDANCE_MAX = 10.0  # = core.plausibility.GUIDANCE_MAX (tests/test_knobs.py checks it; that module imports torch)
SAMPLING, SCORING, REFINE, RUN = "sampling", "scoring", "refine", "run"


@dataclass(frozen=True)
class SamplingConfig:
    """What Steps A and B read."""

    K: int
    N: int
    tb_frames: int
    steps: int
    strategy: str
    continuity: bool
    guidance: float  # collision-guidance strength, 0 = off (core.strategies.guidance_of builds the Guidance)
    carry_anchor: bool


@dataclass(frozen=True)
class ScoringConfig:
    """What the pre-filter, Stage 2 and the selection read."""

    aggregator: str
    cvar_alpha: float
    window: int  # [frames] Stage-2 PDM window T
    two_stage: bool
    plan_output: str  # without refine: tracked | reference


@dataclass(frozen=True)
class RefiningConfig:
    """What the refine stage reads (``enabled``: coplanner-refine)."""

    enabled: bool
    offsets: tuple[float, ...]
    centerline: bool
    centerline_offsets: tuple[float, ...]
    observed: bool
    observed_weight: float | None


@dataclass(frozen=True)
class CoPlannerConfig:
    # ---- sampling (Steps A and B)
    K: int = knob(3, "short-term anchors", lo=1, hi=16, concern=SAMPLING, panel="K anchors", step=1)
    N: int = knob(3, "branches per anchor", lo=1, hi=16, concern=SAMPLING, panel="N branches", step=1)
    tb: float = knob(
        4.0, "branching time t_b", unit="s", lo=1.0, hi=6.0, note="(and below the 8 s horizon)",
        concern=SAMPLING, panel="t_b [s]", step=0.5,
    )  # fmt: skip
    steps: int = knob(
        10, "denoising solver steps per stage", lo=1, hi=100, concern=SAMPLING, panel="solver steps", step=1
    )
    strategy: str = knob(
        "pivot", "branch sampling strategy (Table II): pivot = Algorithm 1, direct = overwrite the known frames "
        "with the clean anchor, regular = K x N independent samples", choices=STRATEGIES, concern=SAMPLING,
        panel="strategy",
    )  # fmt: skip
    # pivot / direct: move each branch after t_b so that it continues from its anchor's last frame
    # (G_full's continuation follows its own estimate of the anchor, ~0.2 m off at t_b); see docs/design.md
    continuity: bool = knob(
        False, "pivot / direct: move each branch after t_b to continue from its anchor's last frame",
        concern=SAMPLING, panel="continuity at t_b",
    )  # fmt: skip
    # collision guidance of every solver step's x0 estimate (core.plausibility.Guidance) at this strength;
    # 0 = off (the paper's sampler; Tables I and II ran without it)
    guidance: float = knob(
        0.0, "collision guidance of the sampler's x0 estimates at this strength (1 = the default Guidance; "
        "0 = off, as in Tables I and II)", lo=0.0, hi=GUIDANCE_MAX, note="(0 = off)", concern=SAMPLING,
        panel="collision guidance", step=0.25,
    )  # fmt: skip
    # ---- scoring (pre-filter, Stage 2, selection)
    aggregator: str = knob(
        "mean", "score aggregation over a group's futures (mean = the paper)", choices=AGGREGATORS,
        concern=SCORING, panel="aggregator",
    )  # fmt: skip
    cvar_alpha: float = knob(
        0.5, "CVaR level: mean of the worst ceil(alpha * N) futures", lo=0.0, hi=1.0, lo_open=True,
        concern=SCORING, panel="CVaR alpha", step=0.05,
    )  # fmt: skip
    score_window: float = knob(
        8.0, "Stage-2 PDM window T (ablation: 4 s)", unit="s", lo=1.0, hi=8.0, concern=SCORING,
        panel="score window T [s]", step=0.5,
    )  # fmt: skip
    two_stage: bool = True  # False: single-stage diffusion baseline (no anchors, CV forecasts); the planner's name
    # ---- refine (PDM-Closed-style refinement of the chosen plan)
    refine: bool = False  # on for coplanner-refine (the planner's name)
    # [m] lateral offsets of the refine variants around the plan's own path. Offsets relative to the plan
    # accumulate tick after tick (the ego drifts off the lane), so by default only speed variants compete.
    refine_offsets: tuple[float, ...] = (0.0,)
    # Hybrid refine (PDM-Hybrid style): PDM-Closed's 15 route-centreline IDM proposals compete too ...
    refine_centerline: bool = knob(
        True, "refine: PDM-Closed's route-centreline proposals compete too", concern=REFINE,
        panel="refine: centreline proposals",
    )  # fmt: skip
    # [m] lateral offsets of those centreline paths (PDM-Closed's are 0, -1, +1 m)
    refine_centerline_offsets: tuple[float, ...] = (0.0, -1.0, 1.0)
    # ... and every candidate is also scored against the observed world (CV forecast, PDM-Closed's 4 s
    # window) as one more future beside the group's generated futures.
    refine_observed: bool = knob(
        True, "refine: also score against the observed world (CV forecast over 4 s)", concern=REFINE,
        panel="refine: score vs observed world",
    )  # fmt: skip
    # Weight of that observed-world score in the refine's aggregate: None = one future among the E + 1
    # (weight 1 / (E + 1), the mean); w in [0, 1] = w * observed + (1 - w) * aggregator(generated futures).
    refine_observed_weight: float | None = knob(
        None, "refine: weight w of the observed-world score, w * observed + (1 - w) * aggregate of the "
        "generated futures (unset: one future among E + 1)", kind=float, lo=0.0, hi=1.0, optional=True,
        note="(or None: one future of E + 1)", concern=REFINE,
    )  # fmt: skip
    # pivot / direct: the previous tick's chosen anchor, one tick on, replaces one of the K fresh anchors and
    # is scored with them (core/carry.py; issue 34's consistency variant, off unless measured better)
    carry_anchor: bool = knob(
        False, "pivot / direct: the previous tick's chosen anchor, one tick on, replaces one fresh anchor",
        concern=SAMPLING, panel="carry last tick's anchor",
    )  # fmt: skip
    # without refine, the plan output: "tracked" = the chosen candidate's LQR + bicycle rollout (which the
    # simulator's tracker then tracks a second time), "reference" = the candidate's generated ego branch, whose
    # rollout from the current state is what Stage 2 scored (as the refine outputs; issue 34, docs/design.md)
    plan_output: str = knob(
        "tracked", "without refine, the plan output: the chosen candidate's rollout (tracked) or its generated "
        "ego branch (reference)", choices=PLAN_OUTPUTS, concern=SCORING, panel="plan output",
    )  # fmt: skip
    # ---- the run
    seed: int = knob(0, "random seed of the sampler", concern=RUN, panel="seed", step=1)
    record_denoising: bool = False  # keep every denoising step in the TickRecord (the debugger)
    brake_decel: float = knob(
        4.0, "emergency stop deceleration, just inside PDM's comfort bound 4.05", unit="m/s^2", lo=0.5, hi=10.0,
        concern=RUN, panel="brake deceleration [m/s^2]", step=0.5,
    )  # fmt: skip
    checkpoint: str | None = knob(
        None, "generator checkpoint folder (unset: the shipped one)", kind=str, optional=True, concern=RUN
    )
    device: str = knob("cpu", "where the generator runs: cpu, cuda or cuda:N (core.device)", kind=str, concern=RUN)

    def __post_init__(self):
        for k in KNOBS.values():
            k.check(getattr(self, k.name))

    # ---- the views by concern
    @property
    def sampling(self) -> SamplingConfig:
        return SamplingConfig(
            self.K, self.N, self.tb_frames, self.steps, self.strategy, self.continuity, float(self.guidance),
            self.carry_anchor,
        )  # fmt: skip

    @property
    def scoring(self) -> ScoringConfig:
        return ScoringConfig(
            self.aggregator, float(self.cvar_alpha), self.score_frames, self.two_stage, self.plan_output
        )

    @property
    def refining(self) -> RefiningConfig:
        weight = None if self.refine_observed_weight is None else float(self.refine_observed_weight)
        return RefiningConfig(
            self.refine,
            tuple(self.refine_offsets),
            self.refine_centerline,
            tuple(float(x) for x in self.refine_centerline_offsets),
            self.refine_observed,
            weight,
        )

    @property
    def tb_frames(self) -> int:
        return int(round(self.tb / DT))

    @property
    def score_frames(self) -> int:
        """The Stage-2 window T in frames."""
        return int(round(self.score_window / DT))


KNOBS: dict[str, Knob] = knobs_of(CoPlannerConfig)
FIELDS = tuple(f.name for f in fields(CoPlannerConfig))
