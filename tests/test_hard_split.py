"""The `hard` split: hard-only families, seeds apart from the other splits, late and open decisions."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from core.families import FAMILIES, HARD_FAMILIES, generate_scene, generate_scene_outcomes, split_items
from core.families import hesitant_crossing as hc
from core.families.splits import SEED_BASE


def test_hard_split_size_seeds_and_families():
    items = split_items("hard")
    assert len(items) >= 200 and len(set(items)) == len(items)
    assert {f for f, _ in items} == set(HARD_FAMILIES) and not set(HARD_FAMILIES) & set(FAMILIES)
    seeds = [s for _, s in items]
    assert min(seeds) == SEED_BASE["hard"] and max(seeds) < SEED_BASE["hard"] + 1_000_000
    # the other splits do not change: val still starts with the first family's seed 1_000_000
    assert split_items("val", 2) == [(FAMILIES[0], 1_000_000), (FAMILIES[1], 1_000_000)]


@pytest.mark.parametrize("seed", [SEED_BASE["hard"] + i for i in range(4)])
def test_hesitant_crossing_decides_late_and_open(seed):
    scenes = generate_scene_outcomes("hesitant_crossing", seed)
    cross, wait = scenes["cross"], scenes["wait"]
    assert cross.num_frames == hc.NUM_FRAMES == 101
    d = cross.metadata["decisions"][0]
    p = d["probability"]["cross"]
    assert 0.25 <= p <= 0.75  # neither outcome can be assumed
    f = d["features"]
    np.testing.assert_allclose(p, hc.probability(f), atol=2e-3)  # metadata rounds to 3 digits
    ped_c, ped_w = cross.agents[0].track, wait.agents[0].track
    dec = cross.start_frame + int(round(10 * f["hesitate_s"]))
    # the pedestrian stands still (a CV forecast says "stays") until the decision, under both outcomes
    np.testing.assert_allclose(ped_c.xy[: dec + 1], ped_w.xy[: dec + 1])
    assert np.abs(ped_c.velocity[:dec]).max() < 1e-6 and np.hypot(*ped_c.velocity[dec + 15]) > 0.5
    # the expert's history is steady driving, and its motion up to the decision is the same under both
    ego = cross.ego.track
    v = np.hypot(*ego.velocity.T)
    assert np.ptp(v[: cross.start_frame + 1]) < 0.05
    np.testing.assert_allclose(ego.xy[: dec + 1], wait.ego.track.xy[: dec + 1], atol=1e-9)
    # at the decision an ego that kept its start speed would be t_reveal (1.3-2 s) from the crossing ...
    cw = shapely.Polygon(cross.map.crosswalks[0].polygon)
    s_start = v[cross.start_frame]
    gap0 = shapely.distance(cw, shapely.Point(*ego.xy[cross.start_frame])) - cross.ego_spec.length / 2  # front
    t_left = (gap0 - s_start * (dec - cross.start_frame) * 0.1) / s_start
    assert 1.2 <= t_left <= 2.1
    # ... while the hedging expert is slower and farther away: it stops comfortably if the pedestrian goes
    assert v[dec] < s_start - 2.0
    assert shapely.distance(cw, shapely.Point(*ego.xy[dec])) > gap0 - s_start * (dec - cross.start_frame) * 0.1


def test_generate_scene_uses_the_family_episode_length():
    assert generate_scene("hesitant_crossing", SEED_BASE["hard"]).num_frames == hc.NUM_FRAMES
    assert generate_scene("merge", 0).num_frames == 171
