"""Dataset splits: (family, seed) pairs with disjoint seed ranges, and the test-hard selection.

train     seeds 0, 1, 2, ... per family, families interleaved (n required)
val       seeds 1_000_000 + i, 13 per family by default (104), interleaved
test-hard seeds from 2_000_000 on, keeping only scenes whose interactivity >= HARD.min_score
hard      seeds 3_000_000 + i of the hard-only families (HARD_FAMILIES: late decisions that a
          constant-velocity planner cannot hedge; 8 s episodes), 208 by default, interleaved
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

from ..datatypes import Scene

# the families of train / val / test-hard, in their interleaving order
FAMILIES: tuple[str, ...] = (
    "merge",
    "unprotected_left",
    "cut_in",
    "lead_brake",
    "pedestrian_crossing",
    "lane_change",
    "signalised_intersection",
    "narrow_passing",
)

# families of the `hard` split only (not in train / val / test-hard, whose seeds and order they leave alone)
HARD_FAMILIES: tuple[str, ...] = ("hesitant_crossing",)

SEED_BASE = {"train": 0, "val": 1_000_000, "test-hard": 2_000_000, "hard": 3_000_000}
HARD_SPLIT_SIZE = 208


@dataclass(frozen=True)
class HardConfig:
    per_family: int = 13  # default size: 13 per family (104)
    min_score: float = 0.6  # interactivity threshold
    max_scan: int = 400  # seeds scanned per family before giving up


HARD = HardConfig()


def interactivity(scene: Scene) -> float:
    """How contested the scene's main decision is, in [0, 1]: 1 - |2 p - 1| of its first outcome.

    p near 0.5 means the start frame leaves the outcome open, so a planner must hedge; the
    families already sample tight gaps and dense traffic more often where p is near 0.5.
    """
    decisions = scene.metadata.get("decisions") or []
    if not decisions:
        return 0.0
    d = decisions[0]
    p = float(d["probability"][d["outcomes"][0]])
    return 1.0 - abs(2.0 * p - 1.0)


def split_items(split: str, n: int | None = None) -> list[tuple[str, int]]:
    """(family, seed) pairs of a split, families interleaved so any prefix is balanced."""
    if split not in SEED_BASE:
        raise ValueError(f"unknown split {split!r} (allowed: train, val, test-hard, hard)")
    if split == "train":
        if n is None:
            raise ValueError("split 'train' needs n")
        return [(FAMILIES[i % len(FAMILIES)], SEED_BASE["train"] + i // len(FAMILIES)) for i in range(n)]
    if split == "hard":
        n = HARD_SPLIT_SIZE if n is None else n
        k = len(HARD_FAMILIES)
        return [(HARD_FAMILIES[i % k], SEED_BASE["hard"] + i // k) for i in range(n)]
    if split == "val":
        n = len(FAMILIES) * 13 if n is None else n
        return [(FAMILIES[i % len(FAMILIES)], SEED_BASE["val"] + i // len(FAMILIES)) for i in range(n)]
    n = len(FAMILIES) * HARD.per_family if n is None else n
    per = -(-n // len(FAMILIES))
    lists = [_hard_seeds(f, per) for f in FAMILIES]
    out = [(f, seeds[i]) for i in range(per) for f, seeds in zip(FAMILIES, lists) if i < len(seeds)]
    return out[:n]


@lru_cache(maxsize=64)
def _hard_seeds(family: str, count: int) -> tuple[int, ...]:
    from . import generate_scene  # lazy: cycle (core.families imports this module; the scene generator is its)

    seeds = []
    for k in range(HARD.max_scan):
        seed = SEED_BASE["test-hard"] + k
        if interactivity(generate_scene(family, seed)) >= HARD.min_score:
            seeds.append(seed)
            if len(seeds) == count:
                break
    return tuple(seeds)
