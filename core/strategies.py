"""The branch sampling strategies of Table II: how Step A draws the K short-term anchors and Step B the N
long-term branches of each kept anchor.

- *pivot*: Algorithm 1 (core.sampler), G_full's branches pivot on the anchor's known frames;
- *direct*: the branches' known frames are overwritten with the clean anchor at every step;
- *regular*: K x N independent full samples, no shared segment. Each sample is its own anchor (its
  [0, t_b] prefix is pre-filtered on its own) and the samples are grouped K x N by index, so Stage 2
  scores each candidate against N futures exactly as for the other strategies.

A strategy reads the tick's sampling state (``tick``: its knobs ``sampling`` (CoPlannerConfig.sampling),
generator, context, rng, denoising callback, timer, and ``world(x)`` = the samples in world poses with
the current frame prepended).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def guidance_of(cfg):
    """The sampler's collision guidance at the knobs' strength (``cfg``: CoPlannerConfig.sampling), None when off
    (core.plausibility.Guidance: torch, loaded only then)."""
    if cfg.guidance <= 0:
        return None
    from .plausibility import Guidance  # lazy: torch

    return Guidance(strength=cfg.guidance)


@dataclass(frozen=True)
class Anchors:
    """Step A's output. world (K', A, tb + 1, 3) with frame 0 = now (K' = K, or K x N for regular);
    latent: the anchors in G_shared's sample space (pivot / direct); full: regular's whole samples."""

    world: np.ndarray
    latent: object = None
    full: np.ndarray | None = None


class SharedAnchors:
    """pivot / direct: K anchors from G_shared, then N branches of each kept anchor from G_full."""

    def __init__(self, name: str):
        self.name = name

    def sample_anchors(self, tick) -> Anchors:
        cfg, gen = tick.sampling, tick.gen
        with tick.timer("sample_shared"):
            carried = tick.carried() if cfg.carry_anchor else None  # (1, A, tb, D): last tick's, one tick on
            fresh = cfg.K - (carried is not None)
            x = None
            if fresh:
                x = gen.sample_shared(
                    tick.ctx, fresh, cfg.tb_frames, cfg.steps, tick.rng, tick.callback, guidance_of(cfg)
                )
            if carried is not None:  # anchor 0: last tick's executed segment
                x = carried if x is None else np.concatenate([carried, np.asarray(x)])
            return Anchors(tick.world(x), latent=x)  # (K, A, tb, D) -> (K, A, tb + 1, 3)

    def branches(self, tick, anchors: Anchors, kept: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K, N, A, T + 1, 3) branches (NaN for dropped anchors) and (K, N) which candidates compete."""
        cfg, gen = tick.sampling, tick.gen
        with tick.timer("sample_full"):
            keep = np.flatnonzero(kept)
            x = gen.sample_full(
                tick.ctx, anchors.latent[keep], cfg.N, cfg.tb_frames, cfg.steps, self.name, tick.rng, tick.callback,
                cfg.continuity, guidance=guidance_of(cfg),
            )  # fmt: skip
            world = tick.world(x)  # (K', N, A, T + 1, 3)
            branches = np.full((cfg.K, cfg.N, *world.shape[2:]), np.nan)
            branches[keep] = world
            return branches, np.repeat(kept[:, None], cfg.N, 1)


def independent_samples(tick) -> np.ndarray:
    """(K N, A, T + 1, 3) world poses of K x N independent full samples (regular sampling, no shared
    segment): the regular strategy's samples and the single-stage baseline's."""
    cfg = tick.sampling
    with tick.timer("sample"):
        x = tick.gen.sample_full(
            tick.ctx, None, cfg.K * cfg.N, cfg.tb_frames, cfg.steps, "regular", tick.rng, tick.callback,
            guidance=guidance_of(cfg),
        )[0]  # fmt: skip
        return tick.world(x)


class Regular:
    """K x N independent full samples; each is its own anchor, grouped K x N by index."""

    name = "regular"

    def sample_anchors(self, tick) -> Anchors:
        full = independent_samples(tick)  # (KN, A, T + 1, 3)
        return Anchors(full[:, :, : tick.sampling.tb_frames + 1], full=full)

    def branches(self, tick, anchors: Anchors, kept: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cfg = tick.sampling
        groups = anchors.full.reshape(cfg.K, cfg.N, *anchors.full.shape[1:])  # groups of N samples
        return groups, kept.reshape(cfg.K, cfg.N)  # candidates that passed their own pre-filter


_BY_NAME = {"pivot": SharedAnchors("pivot"), "direct": SharedAnchors("direct"), "regular": Regular()}


def strategy_named(name: str):
    """The strategy object of a CoPlannerConfig.strategy name (validated by the config)."""
    return _BY_NAME[name]
