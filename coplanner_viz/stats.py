"""Benchmark statistics: bootstrap intervals over scenes, and paired differences between planners.

A benchmark table's cells are means over scenes of per-episode scores in [0, 1]. The scenes are the
sampling unit: each cell gets a percentile-bootstrap 95 % interval of its mean over its scenes, and each
pair of planners compared in one mode gets the paired difference over the scenes both ran (resampled
jointly, so a scene hard for both cancels), its interval and the number of scenes whose scores differ.
An ordering is "separated" only where the paired interval excludes 0 **and** the paired sign-flip test
rejects "no difference" at the same level. The percentile bootstrap alone is anti-conservative when few
scenes differ: with 4 of 32 scenes differing, all the same way, a resample misses all 4 with probability
(28/32)^32 = 1.4 % < 2.5 %, so its interval excludes 0, while flipping the signs of those 4 differences
reaches the observed sum in 2 of 16 patterns (p = 0.125). The sign-flip test (exact below 17 differing
scenes, else seeded Monte Carlo) needs at least 6 differing scenes of one sign to reject at 5 %; scenes
whose scores differ by under 0.001 count as ties, not as differing (float noise must not add trials). With
fewer than 2 scenes no interval is given ("n too small"): a resample of one value is that value.

Pure numpy, vectorised and seeded (the same input gives the same intervals).

    cell = interval(scores)                      # Interval(n, mean, lo, hi)
    pair = paired(scores_a, scores_b)            # Paired(n, mean, lo, hi, differ, p); pair.separated
    rows, pairs = table_stats(episodes, labels, modes)
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations

import numpy as np

LEVEL = 0.95
RESAMPLES = 4000
SEED = 0
MIN_N = 2  # fewer scenes than this: "n too small"
_CHUNK = 2_000_000  # resampled values per vectorised block (bounds memory for large n)
_DIFFER = 1e-3  # |a - b| above this (0.1 CLS points x100): the scores differ; below it a tie (float-noise digits)
_EXACT = 16  # sign-flip test: every pattern up to this many differing scenes (2^16), Monte Carlo above
_FLIPS = 10_000  # Monte Carlo sign patterns (the p-value to +/- 0.002 at p = 0.05)


@dataclass(frozen=True)
class Interval:
    n: int
    mean: float
    lo: float  # nan when n < MIN_N
    hi: float

    @property
    def valid(self) -> bool:
        return self.n >= MIN_N


@dataclass(frozen=True)
class Paired(Interval):
    differ: int = 0  # scenes whose two scores differ
    p: float = 1.0  # two-sided paired sign-flip p-value of "no difference"
    level: float = LEVEL

    @property
    def separated(self) -> bool:
        """The interval of the mean difference excludes 0 and the sign-flip test rejects at 1 - level."""
        return self.valid and (self.lo > 0.0 or self.hi < 0.0) and self.p < 1.0 - self.level


def bootstrap_means(values: np.ndarray, resamples: int = RESAMPLES, seed: int = SEED) -> np.ndarray:
    """(resamples,) means of ``values`` (n,) resampled with replacement, in blocks of at most _CHUNK values."""
    values = np.asarray(values, float)
    n = len(values)
    rng = np.random.default_rng(seed)
    out = np.empty(resamples)
    step = max(1, _CHUNK // max(n, 1))
    for i in range(0, resamples, step):
        m = min(step, resamples - i)
        out[i : i + m] = values[rng.integers(0, n, (m, n))].mean(1)
    return out


def interval(values, level: float = LEVEL, resamples: int = RESAMPLES, seed: int = SEED) -> Interval:
    """Mean of ``values`` (one per scene) and its percentile-bootstrap interval."""
    values = np.asarray(values, float)
    if values.ndim != 1 or not np.isfinite(values).all():
        raise ValueError(f"stats: need a 1-D array of finite scores, got shape {values.shape}")
    n = len(values)
    mean = float(values.mean()) if n else float("nan")
    if n < MIN_N:
        return Interval(n, mean, float("nan"), float("nan"))
    q = 0.5 * (1.0 - level)
    lo, hi = np.quantile(bootstrap_means(values, resamples, seed), [q, 1.0 - q])
    return Interval(n, mean, float(lo), float(hi))


@lru_cache(maxsize=16)
def _signs(m: int, exact: bool, flips: int, seed: int) -> np.ndarray:
    """(patterns, m) float signs: all 2^m patterns where exact, else ``flips`` seeded random ones. Kept:
    a table's pairs share few distinct m, and drawing the patterns costs more than using them."""
    if exact:
        bits = (np.arange(2**m)[:, None] >> np.arange(m)) & 1
    else:
        bits = np.random.default_rng(seed).integers(0, 2, (flips, m))
    out = (1.0 - 2.0 * bits).astype(np.float64)
    out.flags.writeable = False
    return out


def sign_flip_p(d, flips: int = _FLIPS, seed: int = SEED) -> float:
    """Two-sided p-value of the paired sign-flip (randomisation) test that the differences ``d`` are symmetric
    about 0: the share of sign patterns over the differences above _DIFFER whose |sum| reaches the observed one.
    Exact (all 2^m patterns) for m <= _EXACT such differences, else ``flips`` seeded random patterns
    counted with the observed one, (1 + hits) / (1 + flips). 1.0 where no scene differs."""
    d = np.asarray(d, float)
    d = d[np.abs(d) > _DIFFER]
    m = len(d)
    if m == 0:
        return 1.0
    observed = abs(d.sum()) * (1.0 - 1e-12)  # patterns that tie with the observed sum count as reaching it
    exact = m <= _EXACT
    hits = int((np.abs(_signs(m, exact, flips, seed) @ d) >= observed).sum())
    if exact:
        return hits / 2**m
    return (1 + hits) / (1 + flips)


def paired(a, b, level: float = LEVEL, resamples: int = RESAMPLES, seed: int = SEED) -> Paired:
    """Mean of a - b over the same scenes (a[i], b[i]: scene i), its interval, the scenes that differ and the
    sign-flip p-value."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape:
        raise ValueError(f"stats: paired scores need the same scenes, got {a.shape} and {b.shape}")
    d = a - b
    base = interval(d, level, resamples, seed)
    differ = int((np.abs(d) > _DIFFER).sum())
    p = sign_flip_p(d, seed=seed) if base.valid else 1.0
    return Paired(base.n, base.mean, base.lo, base.hi, differ=differ, p=p, level=level)


def table_stats(
    episodes: list[dict], labels: list[str], modes: list[str], key: str = "score", **kw
) -> tuple[dict, dict]:
    """Per (label, mode): the Interval of ``key`` over its scenes; per (mode, a, b) for every pair of labels
    in a mode (in ``labels`` order): the Paired difference a - b over the scenes both have. Episodes are
    benchmark result dicts with "planner", "mode", "item" and ``key``, in any order: every resample is drawn
    over the scenes sorted by item, so the episodes of one table give the same intervals in any other (a
    benchmark's rows arrive in its workers' finishing order, a Table II reuses Table I's episodes)."""
    by: dict[tuple[str, str], dict[str, float]] = {}
    for r in episodes:
        by.setdefault((r["planner"], r["mode"]), {})[r["item"]] = float(r[key])
    cells = {k: interval(np.array([v[i] for i in sorted(v)], float), **kw) for k, v in by.items()}
    pairs = {}
    for mode in modes:
        present = [lab for lab in labels if (lab, mode) in by]
        for x, y in combinations(present, 2):
            common = sorted(by[(x, mode)].keys() & by[(y, mode)].keys())
            a = np.array([by[(x, mode)][i] for i in common])
            b = np.array([by[(y, mode)][i] for i in common])
            pairs[(mode, x, y)] = paired(a, b, **kw)
    return cells, pairs


# ------------------------------------------------------------------ text (scores x100 in tables)


def cell_text(c: Interval, scale: float = 100.0) -> str:
    """'97.77 [96.10, 99.02]', or '97.77 (n too small)'."""
    if not c.valid:
        return f"{scale * c.mean:.2f} (n too small)"
    return f"{scale * c.mean:.2f} [{scale * c.lo:.2f}, {scale * c.hi:.2f}]"


def signed(x: float) -> str:
    """'+1.23'; a nonzero value that would print as +/-0.00 keeps two significant digits ('+0.0016')."""
    if x != 0.0 and abs(x) < 0.005:
        return f"{x:+.2g}" if abs(x) >= 1e-4 else f"{x:+.1e}"
    return f"{x:+.2f}"


def pair_row(mode: str, a: str, b: str, p: Paired, scale: float = 100.0) -> str:
    """A markdown row: mode, a - b, the interval, scenes that differ, the sign-flip p and the verdict."""
    if not p.valid:
        return f"| {mode.upper()} | {a} - {b} | {signed(scale * p.mean)} | n too small | {p.differ} / {p.n} | - | - |"
    verdict = (a if p.mean > 0 else b) + " higher" if p.separated else "not separated"
    return (
        f"| {mode.upper()} | {a} - {b} | {signed(scale * p.mean)} | [{signed(scale * p.lo)}, {signed(scale * p.hi)}] "
        f"| {p.differ} / {p.n} | {p.p:.3g} | {verdict} |"
    )


PAIR_HEAD = (
    "| mode | pair (a - b) | mean diff | 95 % interval | scenes differ / n | sign-flip p | verdict |",
    "|---|---|---|---|---|---|---|",
)
