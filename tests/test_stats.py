"""Benchmark statistics (coplanner_viz/stats.py): intervals, paired differences, 'n too small'."""

from __future__ import annotations

import json

import numpy as np
import pytest

from coplanner_viz.errors import UserError
from coplanner_viz.provenance import check_reuse
from coplanner_viz.stats import bootstrap_means, cell_text, interval, pair_row, paired, table_stats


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


def test_reuse_of_another_generator_is_refused_naming_both_digests(tmp_path):
    (tmp_path / "episodes").mkdir()
    ep = {"base_planner": "coplanner", "weights": "aaaaaaaaaaaa"}
    (tmp_path / "episodes" / "x.json").write_text(json.dumps(ep))
    check_reuse([tmp_path], {"aaaaaaaaaaaa"})
    check_reuse([tmp_path], set())  # no model planner in this benchmark: nothing to mix
    with pytest.raises(UserError, match="aaaaaaaaaaaa.*bbbbbbbbbbbb"):
        check_reuse([tmp_path], {"bbbbbbbbbbbb"})
