"""Ego-state perturbation (core.augment): where the perturbed ego is, where its futures go, what stays."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from core.augment import PerturbConfig, perturb_ego
from core.families import generate_scene
from core.features import FeatureConfig, build_training_clip, collate, from_ego_frame, to_ego_frame

CFG = FeatureConfig()


@pytest.fixture(scope="module")
def clip():
    scene = generate_scene("cut_in", 1000003)  # 10.8 m/s, straight then a gentle curve
    return build_training_clip(scene, scene.start_frame)


def _batch(clip, n=2):
    feats = collate([clip.features] * n)
    return feats, clip.target[None].repeat(n, 1, 1, 1), clip.valid[None].repeat(n, 1, 1)


def _to_old(xy, heading, e0, psi0):
    """New-frame poses back into the old frame: the new origin is (0, e0) turned by psi0 (the logged ego is at
    the old origin, heading 0)."""
    c, s = math.cos(psi0), math.sin(psi0)
    x = c * xy[..., 0] - s * xy[..., 1]
    y = s * xy[..., 0] + c * xy[..., 1] + e0
    return np.stack([x, y], -1), heading + psi0


def test_from_ego_frame_inverts_to_ego_frame(clip):
    feats, target, _ = _batch(clip, 1)
    poses = to_ego_frame(target.double(), feats)
    back = from_ego_frame(poses, feats.gen_current.double())
    ok = clip.valid[None]
    assert torch.allclose(back[ok].float(), target[ok], atol=1e-5)


def test_zero_perturbation_changes_nothing(clip):
    feats, target, valid = _batch(clip)
    out, t2, o2, applied = perturb_ego(
        feats,
        target,
        valid,
        target.clone(),
        valid,
        torch.Generator(),
        e0=[0.0, 0.0],
        psi0=[0.0, 0.0],
        recover_m=[20, 20],
    )
    assert not applied.any()
    assert torch.equal(t2, target) and torch.equal(o2, target)
    for k, v in feats.tensors().items():
        assert torch.equal(getattr(out, k), v), k


def test_perturbed_ego_starts_off_the_path_and_rejoins_it(clip):
    feats, target, valid = _batch(clip)
    e0, psi0, rec = 0.6, 0.04, 25.0
    out, t2, _, applied = perturb_ego(
        feats, target, valid, None, None, torch.Generator(), e0=[e0, -e0], psi0=[psi0, -psi0], recover_m=[rec, rec]
    )
    assert applied.all()
    # the perturbed ego is the new frame's origin, heading 0, at the same speed
    assert torch.allclose(out.agents[:, 0, -1, :4], torch.tensor([0.0, 0.0, 1.0, 0.0]).expand(2, 4), atol=1e-6)
    assert torch.allclose(out.gen_current[:, 0, :3], torch.zeros(2, 3), atol=1e-6)
    speed = float(feats.gen_current[0, 0, 3])
    assert out.gen_current[0, 0, 3] == pytest.approx(speed * math.sqrt(1 + math.tan(psi0) ** 2), rel=1e-4)
    assert float(out.gen_current[0, 0, 4]) == pytest.approx(0.0, abs=1e-4)

    logged = to_ego_frame(target.double(), feats)[0, 0].numpy()  # (T, 3) old frame
    new = to_ego_frame(t2.double(), out)[0, 0].numpy()
    xy, head = _to_old(new[:, :2], new[:, 2], e0, psi0)
    s = np.cumsum(np.linalg.norm(np.diff(np.vstack([[0, 0], logged[:, :2]]), axis=0), axis=1))
    ok = clip.valid[0].numpy()
    after = ok & (s > rec + 0.5)
    assert after.sum() > 20
    assert np.abs(xy[after] - logged[after, :2]).max() < 1e-3  # the logged future, rejoined
    assert np.abs(head[after] - logged[after, 2]).max() < 1e-4
    lateral = -np.sin(logged[:, 2]) * (xy[:, 0] - logged[:, 0]) + np.cos(logged[:, 2]) * (xy[:, 1] - logged[:, 1])
    assert lateral[0] == pytest.approx(e0 + math.tan(psi0) * s[0], abs=0.02)  # leaves with the slope tan(psi0)
    inside = lateral[s < rec]
    peak = int(np.argmax(inside))  # the Hermite's overshoot: at most 4/27 of tan(psi0) * rec beyond e0
    assert inside[peak] <= e0 + 4 / 27 * math.tan(psi0) * rec + 1e-3
    assert np.all(np.diff(inside[peak:]) <= 1e-6)  # then it only comes back
    # the headings follow the moved path (finite differences), so the future is drivable as encoded
    d = np.diff(xy[ok], axis=0)
    fd = np.arctan2(d[:, 1], d[:, 0])
    mid = 0.5 * (head[ok][1:] + head[ok][:-1])
    assert np.abs(fd - mid).max() < 0.01

    # history: the logged ego's first frame, then the drift
    h_old = feats.agents[0, 0, :, :2].double().numpy() * CFG.pos_scale
    h_new = out.agents[0, 0, :, :2].double().numpy() * CFG.pos_scale
    h_xy, _ = _to_old(h_new, 0.0, e0, psi0)
    assert np.abs(h_xy[0] - h_old[0]).max() < 1e-4
    assert np.linalg.norm(h_xy[-1] - h_old[-1]) == pytest.approx(e0, abs=1e-4)

    # an ego that has been off the centre for a while: the history starts at e_start
    held, _, _, _ = perturb_ego(
        feats, target, valid, None, None, torch.Generator(), e0=[e0, e0], psi0=[0.0, 0.0], recover_m=[rec, rec],
        e_start=[e0, 0.3],
    )  # fmt: skip
    h_held = held.agents[:, 0, :, :2].double().numpy() * CFG.pos_scale
    first = [_to_old(h_held[i], 0.0, e0, 0.0)[0][0] for i in range(2)]
    assert np.linalg.norm(first[0] - h_old[0]) == pytest.approx(e0, abs=1e-3)
    assert np.linalg.norm(first[1] - h_old[0]) == pytest.approx(0.3, abs=1e-3)

    # the second row mirrors the first
    new2 = to_ego_frame(t2.double(), out)[1, 0].numpy()
    xy2, _ = _to_old(new2[:, :2], new2[:, 2], -e0, -psi0)
    lat2 = -np.sin(logged[:, 2]) * (xy2[:, 0] - logged[:, 0]) + np.cos(logged[:, 2]) * (xy2[:, 1] - logged[:, 1])
    assert np.allclose(lat2[ok], -lateral[ok], atol=2e-3)


def test_the_scene_moves_rigidly_and_the_agents_targets_stay(clip):
    feats, target, valid = _batch(clip, 1)
    out, t2, _, _ = perturb_ego(
        feats, target, valid, None, None, torch.Generator(), e0=[0.8], psi0=[-0.05], recover_m=[30]
    )
    assert torch.equal(t2[:, 1:], target[:, 1:])  # own-frame targets of the other agents
    ok = feats.lanes_mask[0]
    old = feats.lanes[0, ok, :, :2].reshape(-1, 2).double() * CFG.pos_scale
    new = out.lanes[0, ok, :, :2].reshape(-1, 2).double() * CFG.pos_scale
    i = torch.arange(0, len(old), 7)
    assert torch.allclose(torch.cdist(old[i], old[i]), torch.cdist(new[i], new[i]), atol=2e-2)  # float16 cache
    xy, _ = _to_old(new.numpy(), 0.0, 0.8, -0.05)
    assert np.abs(xy - old.numpy()).max() < 2e-2
    # an agent's world pose (current), and its decoded future, are the same scene seen from elsewhere
    j = int(np.flatnonzero(feats.gen_mask[0].numpy())[1])
    f_old = to_ego_frame(target.double(), feats)[0, j].numpy()
    f_new = to_ego_frame(t2.double(), out)[0, j].numpy()
    back, head = _to_old(f_new[:, :2], f_new[:, 2], 0.8, -0.05)
    m = clip.valid[j].numpy()
    assert np.abs(back[m] - f_old[m, :2]).max() < 1e-3 and np.abs(head[m] - f_old[m, 2]).max() < 1e-5
    # padding stays zero
    assert torch.equal(out.agents[0, ~feats.agents_mask[0]], feats.agents[0, ~feats.agents_mask[0]])


def test_random_draws_respect_the_config_and_skip_slow_egos(clip):
    feats, target, valid = _batch(clip, 64)
    feats.gen_current[32:, 0, 3] = 1.0  # slower than min_speed
    pcfg = PerturbConfig(prob=0.5)
    out, t2, _, applied = perturb_ego(feats, target, valid, None, None, torch.Generator().manual_seed(0), pcfg)
    assert not applied[32:].any() and 6 <= int(applied[:32].sum()) <= 26
    lat = out.agents[:, 0, 0, 1].double() * CFG.pos_scale  # the logged first history frame, seen from the new ego
    assert torch.all(lat[~applied] == feats.agents[~applied, 0, 0, 1].double() * CFG.pos_scale)
    moved = (lat - feats.agents[:, 0, 0, 1].double() * CFG.pos_scale).abs()
    assert torch.all(moved[applied] < pcfg.lateral_m + 20 * math.tan(pcfg.heading_rad) + 0.1)
    assert torch.equal(t2[~applied], target[~applied])
