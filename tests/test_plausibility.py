"""Sampling-time collision guidance (core.plausibility.Guidance): hand-computed pushes, frozen frames,
the off-road guard, and its use by the generator (known frames stay exact, fewer overlaps)."""

from __future__ import annotations

import pytest
import torch

from core.features import position_scale, to_ego_frame
from core.plausibility import Guidance, collision_penalty, lane_distance
from tests.test_train import _straight_lane, _two_boxes


def _decoded(x, feats):
    return to_ego_frame(x, feats)[0]  # (A, T, 3)


def test_one_guidance_pass_pushes_both_boxes_apart_by_the_hand_computed_step():
    # the ego box (centre (1.461, 0), 5.176 x 2.297: middle circle r = 1.1485) and a 1 m square agent at
    # (1.461, 1.5) (three coincident circles, r = 0.5) overlap by 0.1485 m; with margin 0 the energy's
    # gradient is 3 pairs x 2 x 0.1485 along y, so a pass of weight w = 0.1 moves the ego by -0.0891 m
    # and the agent by +0.0891 m in y, at every frame, and nothing else
    feats, x, _ = _two_boxes(T=8)
    g = Guidance(strength=0.1, offroad=0.0, margin=0.0, iterations=1, min_weight=0.0)
    out = g(x, feats, alpha=1.0)
    before, after = _decoded(x, feats), _decoded(out, feats)
    dy = after[..., 1] - before[..., 1]
    assert dy[0].tolist() == pytest.approx([-0.0891] * 8, abs=1e-4)
    assert dy[1].tolist() == pytest.approx([0.0891] * 8, abs=1e-4)
    assert torch.equal(after[..., 0], before[..., 0]) and torch.equal(after[..., 2], before[..., 2])
    assert torch.count_nonzero(out[0, 2:] - x[0, 2:]) == 0
    # the displacement is in metres: model units are metres / position_scale
    sc = torch.as_tensor(position_scale(8), dtype=torch.float32)
    assert (out[0, 1, :, 1] - x[0, 1, :, 1]).tolist() == pytest.approx((0.0891 / sc).tolist(), rel=1e-3)


def test_guidance_separates_overlapping_boxes_and_leaves_the_rest_alone():
    feats, x, valid = _two_boxes(T=8)
    out = Guidance(strength=1.0, offroad=0.0, iterations=2)(x, feats, alpha=1.0)
    assert float(collision_penalty(x, feats, valid)[0]) > 0 and float(collision_penalty(out, feats, valid)[0]) == 0.0
    feats, x, _ = _two_boxes(agent_xy=(1.461, 3.0), T=8)  # apart by more than the margins: untouched
    feats = _straight_lane(feats)
    assert Guidance()(x, feats, alpha=1.0) is x
    feats, x, _ = _two_boxes(T=8)
    feats = _straight_lane(feats)
    assert Guidance()(x, feats, alpha=0.9) is x  # weight 1 x 0.9^2 below min_weight 0.9: only the last steps move
    feats.gen_mask[0, 1] = False
    assert Guidance()(x, feats, alpha=1.0) is x  # padded agents never push


def test_frozen_frames_do_not_move():
    feats, x, _ = _two_boxes(T=8)
    frozen = torch.arange(8) < 3
    out = Guidance(strength=0.1, offroad=0.0, margin=0.0, iterations=1, min_weight=0.0)(x, feats, 1.0, frozen)
    moved = (out - x).abs().amax((0, 1, 3))  # (T,)
    assert torch.count_nonzero(moved[:3]) == 0 and (moved[3:] > 0).all()


def test_the_offroad_guard_keeps_the_push_from_taking_the_ego_off_the_lane():
    # a strong push takes the ego box centre 0.92 m beyond the lane's right edge (y = -1.75); with the
    # guard the second pass pulls it back towards the lane
    feats, x, _ = _two_boxes(T=8)
    feats = _straight_lane(feats)
    ego_y = {}
    for off in (0.0, 1.0):
        out = Guidance(strength=3.0, offroad=off, margin=0.0, iterations=2)(x, feats, alpha=1.0)
        rear = _decoded(out, feats)[0]
        centre = rear[:, :2] + torch.stack([torch.cos(rear[:, 2]), torch.sin(rear[:, 2])], -1) * 1.461
        ego_y[off] = float(lane_distance(centre[None], feats)[0].max())
    assert ego_y[0.0] == pytest.approx(0.92, abs=0.01)
    assert ego_y[1.0] < 0.5 * ego_y[0.0]


def test_bad_guidance_settings_are_refused():
    for kw, what in (({"strength": -1.0}, "strength"), ({"iterations": 0}, "iterations"), ({"margin": -0.1}, "margin")):
        with pytest.raises(ValueError, match=what):
            Guidance(**kw)


@pytest.fixture(scope="module")
def gen():
    from tests.test_coplanner import CHECKPOINT

    if not CHECKPOINT.exists():
        pytest.skip("no shipped generator checkpoint in core/checkpoints/")
    from core.generator import Generator

    return Generator.load()


def test_guided_sampling_keeps_known_frames_exact_and_removes_overlaps(gen):
    """On a pedestrian_crossing val scene where the unguided samples collide (the family with the most
    sample collisions), guided branches overlap less, and pivot branches still equal their anchor on
    [0, t_b)."""
    from core.families import generate_scene
    from core.features import build_training_clip

    scene = generate_scene("pedestrian_crossing", 1000001)
    clip = build_training_clip(scene, scene.start_frame, gen.feature_config)
    feats = clip.features
    ctx = gen.encode(feats)
    valid = feats.gen_mask[:, :, None].expand(-1, -1, gen.horizon)
    pen = {}
    for on in (False, True):
        guidance = Guidance() if on else None
        x = gen.sample_full(ctx, None, 64, 40, 10, "regular", torch.Generator().manual_seed(0), guidance=guidance)[0]
        pen[on] = collision_penalty(x, feats, valid.expand(64, -1, -1))
    assert int((pen[False] > 0).sum()) >= 3  # the scene does collide unguided
    assert int((pen[True] > 0).sum()) < int((pen[False] > 0).sum()) // 2
    anchors = gen.sample_shared(ctx, 3, 40, 10, torch.Generator().manual_seed(1), guidance=Guidance())
    x = gen.sample_full(ctx, anchors, 3, 40, 10, "pivot", torch.Generator().manual_seed(2), guidance=Guidance())
    assert torch.equal(x[:, :, :, :40], anchors[:, None].expand(-1, 3, -1, -1, -1))
