"""Benchmark statistics (coplanner_viz/stats.py): intervals, paired differences, 'n too small'."""

from __future__ import annotations

import json

import numpy as np
import pytest

from coplanner_viz.errors import UserError
from coplanner_viz.provenance import check_reuse
from coplanner_viz.stats import bootstrap_means, cell_text, interval, pair_row, paired, sign_flip_p, signed, table_stats


def test_interval_of_a_constant_is_the_constant_and_of_one_scene_is_none():
    c = interval(np.full(10, 0.9))
    assert (c.mean, c.lo, c.hi) == (0.9, 0.9, 0.9)
    one = interval([0.7])
    assert not one.valid and np.isnan(one.lo)
    assert cell_text(one) == "70.00 (n too small)"


def test_interval_covers_the_mean_and_matches_the_normal_approximation():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, 400)
    c = interval(x)
    assert c.lo < x.mean() < c.hi
    half = 1.96 * x.std(ddof=1) / np.sqrt(len(x))  # the bootstrap half-width agrees within 10 %
    assert abs((c.hi - c.lo) / 2 - half) < 0.1 * half
    assert interval(x) == c  # seeded


def test_bootstrap_blocks_give_the_same_means_as_one_block(monkeypatch):
    import coplanner_viz.stats as stats

    x = np.arange(7.0)
    whole = bootstrap_means(x, 50, seed=3)
    monkeypatch.setattr(stats, "_CHUNK", 7 * 4)  # 4 resamples per block
    np.testing.assert_array_equal(bootstrap_means(x, 50, seed=3), whole)


def test_paired_difference_cancels_shared_scene_difficulty():
    # scene difficulty varies a lot, b is a + 0.01 on 8 of 20 scenes: unpaired intervals overlap, paired separates
    # (a resample misses all 8 with probability 0.6 ** 20 = 4e-5; with 3 of 20 it is 0.85 ** 20 = 0.04 > 2.5 %)
    rng = np.random.default_rng(0)
    a = rng.uniform(0.3, 1.0, 20)
    b = a.copy()
    b[[2, 3, 5, 7, 11, 13, 17, 19]] += 0.01
    p = paired(b, a)
    assert p.differ == 8 and p.n == 20
    np.testing.assert_allclose(p.mean, 0.08 / 20)
    assert p.lo > 0.0 and p.separated
    few = paired(a[:10] + np.r_[0.01, np.zeros(9)], a[:10])  # 1 of 10 differs
    assert few.lo == 0.0 and not few.separated
    assert interval(a).hi > interval(b).lo
    assert not paired(a, a).separated and paired(a, a).differ == 0
    assert "not separated" in pair_row("nr", "x", "y", paired(a, a))
    assert "| NR | b - a | +0.40 |" in pair_row("nr", "b", "a", p) and "b higher" in pair_row("nr", "b", "a", p)
    with pytest.raises(ValueError, match="same scenes"):
        paired(a, b[:5])


def test_table_stats_pairs_only_common_scenes_and_flags_small_n():
    eps = [
        {"planner": "p", "mode": "nr", "item": "s1", "score": 1.0},
        {"planner": "p", "mode": "nr", "item": "s2", "score": 0.5},
        {"planner": "q", "mode": "nr", "item": "s1", "score": 0.8},
        {"planner": "q", "mode": "r", "item": "s1", "score": 0.8},
    ]
    cells, pairs = table_stats(eps, ["p", "q"], ["nr", "r"])
    assert cells[("p", "nr")].valid and not cells[("q", "nr")].valid
    assert list(pairs) == [("nr", "p", "q")]  # q alone in R: nothing to pair
    p = pairs[("nr", "p", "q")]
    assert p.n == 1 and p.differ == 1 and not p.valid  # only s1 in common
    assert "n too small" in pair_row("nr", "p", "q", p)


def test_table_stats_do_not_depend_on_the_episodes_order():
    # a benchmark's rows come in its workers' finishing order, and a Table II reuses Table I's episodes: the
    # same episodes in another order must give the same cells (the resamples index the scenes sorted by item)
    rng = np.random.default_rng(3)
    eps = [
        {"planner": planner, "mode": "nr", "item": f"s{i:02d}", "score": float(rng.uniform())}
        for planner in ("p", "q")
        for i in range(12)
    ]
    cells, pairs = table_stats(eps, ["p", "q"], ["nr"])
    for seed in range(3):
        shuffled = [eps[i] for i in np.random.default_rng(seed).permutation(len(eps))]
        assert table_stats(shuffled, ["p", "q"], ["nr"]) == (cells, pairs)
    # and the cell is the interval of the scores in item order
    p_scores = np.array([r["score"] for r in eps if r["planner"] == "p"])
    assert cells[("p", "nr")] == interval(p_scores)
    assert cells[("p", "nr")] != interval(p_scores[::-1])  # the order is what the fix pins down


def test_reuse_of_another_generator_is_refused_naming_both_digests(tmp_path):
    (tmp_path / "episodes").mkdir()
    ep = {"base_planner": "coplanner", "weights": "aaaaaaaaaaaa"}
    (tmp_path / "episodes" / "x.json").write_text(json.dumps(ep))
    check_reuse([tmp_path], {"aaaaaaaaaaaa"})
    check_reuse([tmp_path], set())  # no model planner in this benchmark: nothing to mix
    with pytest.raises(UserError, match="aaaaaaaaaaaa.*bbbbbbbbbbbb"):
        check_reuse([tmp_path], {"bbbbbbbbbbbb"})


def test_sign_flip_p_hand_computed():
    # 4 differences of one sign: only the all-plus and all-minus patterns reach |sum| = 4 -> 2 / 16
    assert sign_flip_p([0.01, 0.01, 0.01, 0.01, 0.0, 0.0]) == 2 / 16
    # [3, 1]: patterns +3+1 = 4, +3-1 = 2, -3+1 = -2, -3-1 = -4 -> |sum| >= 4 in 2 of 4
    assert sign_flip_p([3.0, 1.0]) == 0.5
    # [3, -1]: observed |2|; |4|, |2|, |2|, |4| all reach it -> 1
    assert sign_flip_p([3.0, -1.0]) == 1.0
    assert sign_flip_p(np.zeros(5)) == 1.0
    assert sign_flip_p(np.full(6, 0.02)) == 2 / 64  # the fewest same-sign scenes that reject at 5 %


def test_sign_flip_monte_carlo_agrees_with_the_exact_count(monkeypatch):
    import coplanner_viz.stats as stats

    rng = np.random.default_rng(2)
    d = rng.normal(0.3, 1.0, 14)
    exact = sign_flip_p(d)
    monkeypatch.setattr(stats, "_EXACT", 4)  # force the Monte Carlo branch on the same 14 values
    mc = sign_flip_p(d, flips=40_000)
    assert abs(mc - exact) < 0.01 and 0.0 < exact < 1.0
    assert sign_flip_p(d, flips=40_000) == mc  # seeded


def test_few_same_sign_scenes_are_not_separated_although_the_bootstrap_excludes_0():
    # the hard Table II case: 4 of 32 scenes differ by a little, all the same way
    a = np.linspace(0.2, 1.0, 32)
    b = a.copy()
    b[[3, 9, 20, 27]] += np.array([0.01, 0.02, 0.005, 0.015])
    p = paired(b, a)
    assert p.lo > 0.0  # (28 / 32) ** 32 = 1.4 % < 2.5 %: the percentile interval alone would call it
    assert p.p == 2 / 16 and not p.separated
    row = pair_row("nr", "b", "a", p)
    assert "not separated" in row and "| 0.125 |" in row
    assert "| +0.16 |" in row and signed(0.0016) == "+0.0016" and signed(-0.00004) == "-4.0e-05"
    assert signed(0.0) == "+0.00" and signed(1.234) == "+1.23"
    # six or more of one sign with a clear interval: separated
    b[[1, 5, 12, 16, 24, 30]] += 0.01
    q = paired(b, a)
    assert q.differ == 10 and q.p < 0.05 and q.separated
