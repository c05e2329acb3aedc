"""Training: a tiny model overfits one scene, checkpoints round-trip, bad checkpoints fail clearly."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from coplanner_viz.cli_train import parse_dit_blocks
from core.diffusion import VPSchedule
from core.errors import ConfigError
from core.features import build_training_clip
from core.generator import CheckpointError, Generator
from core.model import MODEL_CONFIGS, ModelConfig, TrajectoryDiT
from core.observation import ego_states_from_log
from core.plausibility import PENALTY_FRAME_STRIDE
from core.train import (
    FEATURE_KEYS,
    TrainConfig,
    export_checkpoint,
    full_loss,
    shared_loss,
    train,
)  # fmt: skip
from tests.test_features import tiny_scene
from tests.test_model import _perturb


def _arrays(n_scenes=2, frames=(25, 40)):
    clips = []
    for s in range(n_scenes):
        scene = tiny_scene(s)
        es = ego_states_from_log(scene)
        clips += [build_training_clip(scene, f, ego_states=es) for f in frames]
    data = {k: np.stack([getattr(c.features, k)[0].numpy() for c in clips]) for k in FEATURE_KEYS}
    data["target"] = np.stack([c.target.numpy() for c in clips])
    data["valid"] = np.stack([c.valid.numpy() for c in clips])
    return data


@pytest.fixture
def one_thread():
    """Tiny ops: one thread avoids oversubscription on the shared 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_tiny_model_overfits_a_single_scene(one_thread):
    torch.manual_seed(0)
    cfg = ModelConfig(horizon=80, conditional=True, d_model=32, heads=2, dit_blocks=1)
    model = TrajectoryDiT(cfg)
    sched = VPSchedule()
    clip = build_training_clip(tiny_scene(2), 50)  # agent a1 brakes inside the horizon
    from core.features import collate

    feats = collate([clip.features] * 8)
    tgt = clip.target[None].repeat(8, 1, 1, 1)
    val = clip.valid[None].repeat(8, 1, 1)
    gen = torch.Generator().manual_seed(0)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    tc = TrainConfig()
    losses = []
    for _ in range(300):
        loss = full_loss(model, sched, feats, tgt, val, gen, tc)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    start, end = np.mean(losses[:10]), np.mean(losses[-20:])
    assert end < start / 10, (start, end)


def test_shared_loss_uses_six_seconds():
    model = TrajectoryDiT(MODEL_CONFIGS["G_shared"])
    data = _arrays(1, (30,))
    from core.train import batch_from_arrays

    feats, tgt, val = batch_from_arrays(data, np.array([0]))
    loss = shared_loss(model, VPSchedule(), feats, tgt, val, torch.Generator().manual_seed(0))
    assert torch.isfinite(loss) and tgt.shape[2] == 80 and model.cfg.horizon == 60


def test_train_resumes_and_exports_loadable_checkpoint(tmp_path, one_thread):
    data = _arrays()
    cfg = TrainConfig(steps=3, batch=4, warmup=1, log_every=1)
    run, out = tmp_path / "run", tmp_path / "ckpt"
    s1 = train(data, None, cfg, run, out, {"seed": 0}, progress=False)
    assert s1["steps"] == 3 and (run / "train_state.safetensors").exists()
    s2 = train(data, None, TrainConfig(steps=5, batch=4, warmup=1, log_every=1), run, out, {"seed": 0}, progress=False)
    assert s2["steps"] == 5  # resumed at 3, two more steps
    gen = Generator.load(out)
    assert gen.info["steps"] == 5 and gen.info["seed"] == 0
    from safetensors.torch import load_file

    ema = load_file(str(out / "G_full.safetensors"))
    for k, v in gen.full.state_dict().items():
        assert torch.equal(v, ema[k])


def test_dit_blocks_option_trains_exports_and_loads_that_architecture(tmp_path, one_thread):
    archs = parse_dit_blocks("1, 3")
    assert archs["G_shared"].dit_blocks == 1 and archs["G_full"].dit_blocks == 3
    assert archs["G_full"].horizon == MODEL_CONFIGS["G_full"].horizon  # only the block count changes
    for bad in ("3", "2,3,4", "0,2", "a,b", "2,13", ""):
        with pytest.raises(ConfigError, match="--dit-blocks"):
            parse_dit_blocks(bad)
    archs["G_full"] = dataclasses.replace(archs["G_full"], bottleneck_features=True)  # and an optional input
    out = tmp_path / "ckpt"
    train(_arrays(), None, TrainConfig(steps=1, batch=4, warmup=1), tmp_path / "r", out, {"seed": 0},
          progress=False, model_configs=archs)  # fmt: skip
    gen = Generator.load(out)
    assert len(gen.shared.blocks) == 1 and len(gen.full.blocks) == 3
    assert gen.full.cfg.bottleneck_features and not gen.shared.cfg.bottleneck_features
    d_in = gen.full.encoder.agent_in.fc1.in_features - gen.shared.encoder.agent_in.fc1.in_features
    assert d_in == 6  # BOTTLENECK_DIM more inputs per agent token
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["models"]["G_shared"]["dit_blocks"] == 1 and cfg["models"]["G_full"]["dit_blocks"] == 3
    with pytest.raises(ConfigError, match=r"train_state.safetensors: the saved train state does not fit"):
        train(_arrays(), None, TrainConfig(steps=2, batch=4), tmp_path / "r", None, {}, progress=False)  # 2,2 on 1,3
    with pytest.raises(ConfigError, match=r"--init: .*G_shared.safetensors.*dit_blocks 1 vs 2"):
        train(_arrays(), None, TrainConfig(steps=0, batch=4), tmp_path / "r2", None, {}, progress=False, init=out)


def test_ego_perturb_moves_the_batches_egos_in_training(tmp_path, one_thread, monkeypatch):
    """``TrainConfig.ego_perturb`` routes every batch through ``perturb_ego`` with that share, and the
    perturbed batch is what the losses see."""
    import core.train.loop as train_mod  # where the loop looks perturb_ego up

    seen = []
    real = train_mod.perturb_ego

    def spy(feats, tgt, valid, other_t, other_v, gen, pcfg):
        out = real(feats, tgt, valid, other_t, other_v, gen, pcfg)
        seen.append((pcfg.prob, int(out[3].sum()), float((out[1] - tgt).abs().max())))
        return out

    monkeypatch.setattr(train_mod, "perturb_ego", spy)
    data = _arrays()
    s = train(data, None, TrainConfig(steps=3, batch=4, ego_perturb=1.0), tmp_path / "r", None, {}, progress=False)
    assert s["steps"] == 3 and all(np.isfinite(v) for v in s["loss"].values())
    assert len(seen) == 3 and all(p == 1.0 for p, _, _ in seen)
    assert sum(n for _, n, _ in seen) > 0 and max(d for _, _, d in seen) > 0  # some egos moved, their targets too
    seen.clear()
    train(data, None, TrainConfig(steps=2, batch=4), tmp_path / "r0", None, {}, progress=False)
    assert not seen  # off by default


def test_corrupt_or_mismatched_checkpoint_names_the_file(tmp_path):
    models = {n: TrajectoryDiT(MODEL_CONFIGS[n]) for n in ("G_shared", "G_full")}
    export_checkpoint(tmp_path, models, {})
    Generator.load(tmp_path)  # sanity
    bad = tmp_path / "G_full.safetensors"
    good = bad.read_bytes()
    bad.write_bytes(b"definitely not safetensors")
    with pytest.raises(CheckpointError, match="G_full.safetensors"):
        Generator.load(tmp_path)
    bad.write_bytes(good[: len(good) // 2])  # truncated
    with pytest.raises(CheckpointError, match="G_full.safetensors"):
        Generator.load(tmp_path)
    from safetensors.torch import save_file

    sd = {k: v.contiguous() for k, v in models["G_shared"].state_dict().items()}  # G_shared weights, G_full config
    save_file(sd, str(bad))
    with pytest.raises(CheckpointError, match=r"G_full.safetensors: sha256 .* differs"):  # config.json's digest
        Generator.load(tmp_path)
    cfg = json.loads((tmp_path / "config.json").read_text())
    del cfg["sha256"]  # a checkpoint exported before the digests: the shapes catch it
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="G_full.safetensors.*does not match"):
        Generator.load(tmp_path)
    bad.unlink()
    with pytest.raises(CheckpointError, match="G_full.safetensors.*not found"):
        Generator.load(tmp_path)


def test_clip_frame_schemes():
    """ "start" (the shipped model's data): the start frame is always the first clip, the others mostly
    before the decision; "uniform": every clip uniform over [start - 10, F - 41], the start frame no
    more frequent than any other frame. The two schemes cache under different keys."""
    from core.families import generate_scene
    from core.train import DataSpec, clip_frames

    scene = generate_scene("merge", 3)
    lo, top = scene.start_frame - 10, scene.num_frames - 41
    start = DataSpec()
    rng = np.random.default_rng(0)
    firsts = [clip_frames(scene, 3, start, rng) for _ in range(200)]
    assert all(f[0] == scene.start_frame and lo <= min(f) and max(f) <= top for f in firsts)
    uni = DataSpec(frames="uniform")
    draws = np.concatenate([clip_frames(scene, 3, uni, rng) for _ in range(2000)])
    assert draws.min() == lo and draws.max() == top  # 6000 draws over 121 frames reach both ends
    counts = np.bincount(draws - lo, minlength=top - lo + 1)
    assert counts[scene.start_frame - lo] < 2.0 * counts.mean()  # about 50 expected; "start" gives >2000
    assert start.key() != uni.key() and start.key() == DataSpec(frames="start").key()
    with pytest.raises(ValueError, match="clip frames 'late'"):
        DataSpec(frames="late")


def test_both_outcome_clips_pair_the_outcomes_and_draw_them_with_their_probability(one_thread):
    """outcomes="both": every clip frame is stored once per outcome (consecutive), both copies see the same
    start-frame observation but different futures, their probabilities are the decision's and sum to 1;
    ``draw_clips`` then shows each outcome of a pair at its probability. The logged scheme keeps its key."""
    from core.families import generate_scene
    from core.train import DataSpec, draw_clips, generate_clips

    spec = DataSpec(num_scenes=2, clips_per_scene=2, outcomes="both")
    data = generate_clips(spec, workers=1, progress=False)
    assert data["target"].shape[0] == 2 * 2 * 2 and data["outcome_p"].shape == (8,)
    p = data["outcome_p"]
    np.testing.assert_allclose(p[0::2] + p[1::2], 1.0, atol=1e-6)
    # the first clip of each scene is its start frame: the same observation under both outcomes
    for first in (0, 4):
        for k in FEATURE_KEYS:
            np.testing.assert_array_equal(data[k][first], data[k][first + 1], err_msg=k)
    # and in the first scene (merge 0, whose key car is generated) two different futures
    assert np.abs(data["target"][0] - data["target"][1]).max() > 0.1
    # the probabilities are the scenes' own (split order: the first item's family and seed)
    from core.families import MODULES, split_items

    family, seed = split_items("train", 2)[0]
    dec = generate_scene(family, seed).metadata["decisions"][0]
    assert p[0] == pytest.approx(dec["probability"][MODULES[family].OUTCOMES[0]], abs=1e-6)
    idx = draw_clips(data, np.random.default_rng(0), 40000)
    first_pair = idx[idx < 2]
    share = np.mean(first_pair == 0)
    assert share == pytest.approx(p[0], abs=0.02)  # ~10,000 draws of this pair: sd ~0.005
    assert DataSpec().key() == DataSpec(outcomes="logged").key() != DataSpec(outcomes="both").key()
    logged = {"target": np.zeros((5, 1))}
    assert set(draw_clips(logged, np.random.default_rng(0), 200)) == set(range(5))
    with pytest.raises(ValueError, match="outcomes 'all'"):
        DataSpec(outcomes="all")


def _two_boxes(agent_xy=(1.461, 1.5), agent_size=(1.0, 1.0), T=8):
    """Batch-1 features: the ego (rear axle at the origin, heading 0) and one agent, both standing still
    (x = 0 is the constant-velocity future at zero velocity)."""
    from core.features import Features

    A = 11
    gen_current = torch.zeros(1, A, 5)
    gen_current[0, 1, :2] = torch.tensor(agent_xy)
    gen_sizes = torch.zeros(1, A, 2)
    gen_sizes[0, 0] = torch.tensor([5.176, 2.297])
    gen_sizes[0, 1] = torch.tensor(agent_size)
    gen_mask = torch.zeros(1, A, dtype=torch.bool)
    gen_mask[0, :2] = True
    z = torch.zeros(1, 1)
    feats = Features(
        agents=z, agents_attr=z, agents_mask=z, lanes=z, lanes_attr=z, lanes_mask=z, route=z, route_mask=z,
        gen_current=gen_current, gen_mask=gen_mask, gen_sizes=gen_sizes, gen_types=torch.zeros(1, A, dtype=torch.long),
        origin=torch.zeros(1, 3, dtype=torch.float64), gen_ids=(),
    )  # fmt: skip
    valid = torch.zeros(1, A, T, dtype=torch.bool)
    valid[0, :2] = True
    return feats, torch.zeros(1, A, T, 4), valid


def test_family_weights_draw_each_familys_clips_at_its_share(one_thread):
    """``clip_families`` reads each stored clip's family from the cache's layout (the split's interleaved
    families, each scene's frames x outcomes as consecutive rows), checked against a scene's own decision
    probability; ``draw_clips`` with family weights draws each family at weight / total weight and still
    draws a pair's outcomes with their probabilities; a cache with a skipped scene is refused."""
    from core.families import FAMILIES, MODULES, generate_scene, split_items
    from core.train import DataSpec, clip_families, draw_clips, family_clip_weights, generate_clips

    spec = DataSpec(num_scenes=3, clips_per_scene=1, outcomes="both")
    data = generate_clips(spec, workers=1, progress=False)
    fams = clip_families(data, spec)
    names = [FAMILIES[i] for i in fams]
    assert names == ["merge", "merge", "unprotected_left", "unprotected_left", "cut_in", "cut_in"]
    family, seed = split_items("train", 3)[2]
    dec = generate_scene(family, seed).metadata["decisions"][0]
    assert data["outcome_p"][4] == pytest.approx(dec["probability"][MODULES[family].OUTCOMES[0]], abs=1e-6)

    w = family_clip_weights(fams, (("cut_in", 3.0), ("merge", 0.5)))
    np.testing.assert_array_equal(w, [0.5, 0.5, 1.0, 1.0, 3.0, 3.0])
    idx = draw_clips(data, np.random.default_rng(0), 90000, w)
    share = np.bincount(fams[idx], minlength=len(FAMILIES))[[0, 1, 2]] / len(idx)
    np.testing.assert_allclose(share, [0.5 / 4.5, 1 / 4.5, 3 / 4.5], atol=0.01)  # sd <= 0.002
    cut_in = idx[fams[idx] == 2]
    assert np.mean(cut_in == 4) == pytest.approx(data["outcome_p"][4], abs=0.01)
    assert np.array_equal(np.unique(draw_clips(data, np.random.default_rng(1), 5000, np.ones(6))), np.arange(6))

    from core.train import visible_decision_pairs

    vis = visible_decision_pairs(data)  # merge's and cut_in's deciding cars are near at the start frame
    assert vis[[0, 1, 4, 5]].all() and vis[2] == vis[3]

    with pytest.raises(ConfigError, match="families are unknown; drop --family-weights"):
        clip_families(dict(data, num_failed=np.array([1])), spec)


def test_extra_scenes_of_one_family_append_after_the_cache_with_their_family(one_thread):
    """``--extra-scenes narrow_passing=N``: the family's seeds after the ones the main cache's interleaved split
    used (16,000 scenes: 2,000 per family, so from seed 2,000), its own cache key (the main cache's is
    unchanged), and only its pairs whose deciding agent is generated are appended (``--extra-pairs visible``),
    each pair whole; ``clip_families`` reads the appended block as that family's."""
    from core.families import FAMILIES, generate_scene
    from core.train import (
        DataSpec,
        append_extra_clips,
        clip_families,
        extra_spec,
        generate_clips,
        visible_decision_pairs,
    )  # fmt: skip

    assert DataSpec(num_scenes=16000, clips_per_scene=3, outcomes="both").key() == "train-16000x3-05049cb3"
    big = extra_spec(DataSpec(num_scenes=16000, clips_per_scene=3, outcomes="both"), "narrow_passing", 100)
    assert big.first_seed == 2000 and big.items()[:2] == [("narrow_passing", 2000), ("narrow_passing", 2001)]
    assert big.key().startswith("train-narrow_passing-100x3-")
    with pytest.raises(ValueError, match="first_seed needs a family"):
        DataSpec(first_seed=3)

    spec = DataSpec(num_scenes=9, clips_per_scene=2, outcomes="both")  # seeds 0-1 per family (ceil 9 / 8)
    espec = extra_spec(spec, "narrow_passing", 12)
    assert espec.items() == [("narrow_passing", s) for s in range(2, 14)]
    data, extra = generate_clips(spec, workers=1, progress=False), generate_clips(espec, workers=1, progress=False)
    start = generate_scene("narrow_passing", 2).metadata["decisions"][0]["probability"]
    assert extra["outcome_p"][0] == pytest.approx(next(iter(start.values())), abs=1e-6)
    vis = visible_decision_pairs(extra)
    assert 0 < vis.sum() < len(vis)  # some of the oncoming cars are within the radius at the start frame, not all
    merged, kept = append_extra_clips(data, extra, "visible")
    assert kept == vis.sum() and len(merged["target"]) == len(data["target"]) + kept
    np.testing.assert_array_equal(merged["target"][len(data["target"]) :], extra["target"][vis])
    np.testing.assert_array_equal(merged["outcome_p"][: len(data["target"])], data["outcome_p"])
    pairs = merged["outcome_p"][len(data["target"]) :].reshape(-1, 2)
    np.testing.assert_allclose(pairs.sum(1), 1.0, atol=1e-6)  # each kept pair whole: its two outcomes' p
    fams = clip_families(merged, spec, (("narrow_passing", kept),))
    assert [FAMILIES[i] for i in fams[:8]] == ["merge"] * 4 + ["unprotected_left"] * 4
    assert (fams[len(data["target"]) :] == FAMILIES.index("narrow_passing")).all()
    with pytest.raises(ConfigError, match="clips where 9 scenes x 4 were expected"):
        clip_families(merged, spec)  # the appended block not declared: the layout does not add up
    all_merged, n_all = append_extra_clips(data, extra, "all")
    assert n_all == len(extra["target"]) and len(all_merged["target"]) == len(data["target"]) + n_all


def test_train_with_extra_scenes_records_them(tmp_path, one_thread, monkeypatch, capsys):
    """``train --extra-scenes``: the extra cache is made beside the main one, the kept clips are counted in the
    log and the exported config.json (with the extra cache's key and seeds), and the clip shares include them."""
    import core.train.data
    from coplanner_viz.cli_train import main
    from core.train import DataSpec, extra_spec, load_or_generate, visible_decision_pairs

    monkeypatch.setattr(core.train.data, "CACHE_DIR", tmp_path / "cache")
    argv = ["--scenes", "9", "--clips-per-scene", "2", "--outcomes", "both", "--extra-scenes", "narrow_passing=12",
            "--family-weights", "cut_in=2", "--visible-weights", "narrow_passing=2", "--steps", "2", "--batch", "4",
            "--val-scenes", "2", "--workers", "1", "--run-dir", str(tmp_path / "r")]  # fmt: skip
    summary = main(argv)
    assert summary["steps"] == 2
    espec = extra_spec(DataSpec(num_scenes=9, clips_per_scene=2, outcomes="both"), "narrow_passing", 12)
    kept = int(visible_decision_pairs(load_or_generate(espec, 1)).sum())
    out = capsys.readouterr().out
    assert f"extra: 12 narrow_passing scenes (seeds 2-13): {kept} of 48 clips kept (visible pairs)" in out, out
    assert "clip shares" in out
    cfg = json.loads((tmp_path / "r" / "export" / "config.json").read_text())
    assert cfg["extra_data"] == [
        {"family": "narrow_passing", "num_scenes": 12, "first_seed": 2, "data_key": espec.key(), "pairs": "visible",
         "clips_kept": kept}
    ]  # fmt: skip
    assert cfg["num_clips"] == 9 * 2 * 2 + kept and (tmp_path / "cache" / f"{espec.key()}.safetensors").exists()


def test_visible_decision_pairs_and_their_weights_hand_built():
    """A pair shows its deciding agent when a generated agent other than the ego differs between its two
    stored futures by more than the threshold (rms over the frames valid in both); ``--visible-weights``
    multiplies only those pairs of the named families."""
    from core.train import family_clip_weights, visible_decision_pairs

    target = np.zeros((8, 3, 4, 4), dtype=np.float32)  # 4 pairs, ego + 2 agents, 4 frames
    valid = np.ones((8, 3, 4), dtype=bool)
    target[1, 1] += 0.5  # pair 0: agent 1's two futures differ by 0.5 rms per frame -> shown
    target[3, 0] += 0.5  # pair 1: only the ego differs -> not shown
    target[5, 2, :2] += 0.5  # pair 2: agent 2 differs, but only in frames one outcome does not cover
    valid[4, 2, :2] = False
    target[7, 1, 0, 0] = 0.3  # pair 3: rms over 4 frames = sqrt(0.09 / 4) = 0.15 > 0.1 -> shown
    vis = visible_decision_pairs({"target": target, "valid": valid}, threshold=0.1, chunk=3)
    np.testing.assert_array_equal(vis, [True, True, False, False, False, False, True, True])
    assert not visible_decision_pairs({"target": target, "valid": valid}, threshold=0.2)[6]

    fams = np.array([7, 7, 7, 7, 2, 2, 2, 2])  # narrow_passing, narrow_passing, cut_in, cut_in
    w = family_clip_weights(fams, (("narrow_passing", 4.0),), where=vis)
    np.testing.assert_array_equal(w, [4, 4, 1, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(family_clip_weights(fams, (("cut_in", 2.0),), where=vis), [1, 1, 1, 1, 1, 1, 2, 2])


def test_collision_penalty_hand_computed():
    from core.plausibility import collision_penalty

    # ego box: centre (1.461, 0), 5.176 x 2.297 -> circles r = 1.1485 at x = 1.461 +- 1.4395 and 1.461;
    # a 1 m square agent at (1.461, 1.5) overlaps it by 0.1485 m in y: only the middle ego circle reaches
    # it (the others are sqrt(1.4395^2 + 1.5^2) = 2.079 m > 1.6485 m away), and the agent's three circles
    # coincide, so each frame pays 3 * 0.1485^2
    feats, x, valid = _two_boxes()
    pen = collision_penalty(x, feats, valid)
    assert pen.shape == (1,) and float(pen[0]) == pytest.approx(3 * 0.1485**2, rel=1e-4)
    valid[0, 1, 4:] = False  # the agent exists in half the frames: half the penalty per ego frame
    assert float(collision_penalty(x, feats, valid)[0]) == pytest.approx(1.5 * 0.1485**2, rel=1e-4)
    feats, x, valid = _two_boxes(agent_xy=(1.461, 1.66))  # 1 cm apart: boxes do not overlap, nothing to pay
    assert float(collision_penalty(x, feats, valid)[0]) == 0.0
    feats.gen_mask[0, 1] = False  # padded agents never pay
    feats, x, valid = _two_boxes()
    feats.gen_mask[0, 1] = False
    assert float(collision_penalty(x, feats, valid)[0]) == 0.0


def test_collision_penalty_pushes_the_boxes_apart():
    from core.plausibility import collision_penalty

    feats, x, valid = _two_boxes()
    x.requires_grad_(True)
    collision_penalty(x, feats, valid).sum().backward()
    k = PENALTY_FRAME_STRIDE
    gy = x.grad[0, 1, ::k, 1]  # the agent's lateral channel (its own frame = ego frame here)
    assert (gy < 0).all()  # moving the agent further out (+y) lowers the penalty
    assert (x.grad[0, 0, ::k, 1] > 0).all()  # and moving the ego towards -y
    assert torch.count_nonzero(x.grad[0, 2:]) == 0
    assert k == 1 or torch.count_nonzero(x.grad[0, :, 1::k]) == 0  # frames between the looked-at ones
    x.grad = None
    collision_penalty(x, feats, valid, move_agents=False).sum().backward()  # --collision-moves ego
    assert torch.count_nonzero(x.grad[0, 1:]) == 0 and (x.grad[0, 0, ::k, 1] > 0).all()


def _straight_lane(feats, half_width=1.75):
    """Give batch-1 features one lane along +x from -10 m to 40 m (10 points), half_width each side."""
    from dataclasses import replace

    lanes = torch.zeros(1, 1, 10, 6)
    lanes[0, 0, :, 0] = torch.linspace(-10.0, 40.0, 10) / 50.0
    lanes[0, 0, :, 2] = 1.0  # tangent (1, 0)
    lanes[0, 0, :, 4:6] = half_width / 5.0
    return replace(feats, lanes=lanes, lanes_mask=torch.ones(1, 1, dtype=torch.bool))


def test_offroad_penalty_hand_computed():
    from core.features import position_scale
    from core.plausibility import lane_distance, offroad_penalty

    feats, x0, valid = _two_boxes(T=8)
    feats = _straight_lane(feats)
    # the ego (box centre at x = 1.461) pushed sideways to y = 2.75: 1.0 m beyond the lane's left edge
    x = x0.clone()
    x[0, 0, :, 1] = torch.as_tensor(2.75 / position_scale(8), dtype=torch.float32)
    pen = offroad_penalty(x, x0, feats, valid)
    assert float(pen[0]) == pytest.approx(1.0, rel=1e-3)
    assert float(offroad_penalty(x, x, feats, valid)[0]) == 0.0  # relative to the log: the log's own excess is free
    assert float(offroad_penalty(x0, x0, feats, valid)[0]) == 0.0
    # inside, 1 m beyond the right edge, 5 m / 4 m beyond the end points
    pts = torch.tensor([[[5.0, 1.7], [5.0, -2.75], [45.0, 0.0], [-14.0, 0.0]]])
    d = lane_distance(pts, feats)[0]
    half = 50.0 / 9 / 2  # half the point spacing: corridors reach that far beyond the end points
    assert d.tolist() == pytest.approx([0.0, 1.0, 5.0 - half, 4.0 - half], abs=2e-3)
    feats.lanes_mask[0, 0] = False  # no lane at all: every point is far outside
    assert float(lane_distance(pts, feats)[0].min()) > 100


def test_logged_futures_pay_no_penalty():
    from core.plausibility import collision_penalty, offroad_penalty
    from core.train import batch_from_arrays

    data = _arrays(2, (25, 40, 55))

    feats, tgt, val = batch_from_arrays(data, np.arange(len(data["target"])))
    assert torch.count_nonzero(collision_penalty(tgt, feats, val)) == 0
    assert torch.count_nonzero(offroad_penalty(tgt, tgt, feats, val)) == 0


def test_to_ego_frame_matches_to_world():
    from core.features import to_ego_frame, to_world
    from core.train import batch_from_arrays

    data = _arrays(2, (25, 40))
    feats, tgt, _ = batch_from_arrays(data, np.arange(4))
    x = (tgt + 0.3 * torch.randn(tgt.shape, generator=torch.Generator().manual_seed(0))).double()
    ours = to_ego_frame(x, feats).numpy()
    ref = to_world(x, feats)  # origin zero in training clips
    assert np.allclose(ours[..., :2], ref[..., :2], atol=1e-9)
    assert np.allclose(np.cos(ours[..., 2] - ref[..., 2]), 1.0)


def test_collision_weight_changes_the_loss_and_init_starts_from_a_checkpoint(tmp_path, one_thread):
    data = _arrays()
    from core.train import batch_from_arrays

    feats, tgt, val = batch_from_arrays(data, np.arange(4))
    model = TrajectoryDiT(MODEL_CONFIGS["G_full"])
    torch.nn.init.normal_(model.final.linear.weight, std=0.5)  # a net whose x0 is far from the data
    plain = full_loss(model, VPSchedule(), feats, tgt, val, torch.Generator().manual_seed(0), TrainConfig())
    heavy = full_loss(
        model, VPSchedule(), feats, tgt, val, torch.Generator().manual_seed(0), TrainConfig(collision_weight=10.0)
    )
    assert float(heavy.detach()) > float(plain.detach())  # same draws: the difference is the (non-negative) penalty
    first = tmp_path / "first"
    train(data, None, TrainConfig(steps=2, batch=4, warmup=1, log_every=1), tmp_path / "r1", first, {"seed": 0},
          progress=False)  # fmt: skip
    tuned = tmp_path / "tuned"  # zero steps: the export is the starting point itself
    train(data, None, TrainConfig(steps=0, batch=4), tmp_path / "r2", tuned, {"seed": 0}, progress=False, init=first)
    a, b = Generator.load(first), Generator.load(tuned)
    for m, n in ((a.full, b.full), (a.shared, b.shared)):
        assert all(torch.equal(v, n.state_dict()[k]) for k, v in m.state_dict().items())


def _other(target, valid=None, p=0.3, mixable=True):
    from core.train import OtherOutcome

    return OtherOutcome(
        target=target, valid=torch.ones(target.shape[:3], dtype=torch.bool) if valid is None else valid,
        log_p=torch.tensor([float(np.log(p))]), log_q=torch.tensor([float(np.log(1 - p))]),
        mixable=torch.tensor([mixable]),
    )  # fmt: skip


def test_mixture_target_is_the_two_point_posterior_mean_hand_computed():
    """Drawn future 0 (p 0.3), other future 1 (0.7), x_t = (0.2, 0.5) at alpha 0.6, sigma 0.8: log odds
    log(0.7 / 0.3) + [(0.2^2 + 0.5^2) - (0.4^2 + 0.1^2)] / (2 * 0.64) = 0.9411, so the target is
    sigmoid(0.9411) = 0.7193 on both frames; frames the model sees clean decide; invalid elements do not weigh."""
    import math

    from core.train import mixture_target

    x0, other = torch.zeros(1, 1, 2, 1), torch.ones(1, 1, 2, 1)
    valid = torch.ones(1, 1, 2, dtype=torch.bool)
    x_t = torch.tensor([0.2, 0.5]).view(1, 1, 2, 1)
    a, s = torch.tensor([0.6]), torch.tensor([0.8])
    logit = math.log(0.7 / 0.3) + ((0.2**2 + 0.5**2) - (0.4**2 + 0.1**2)) / (2 * 0.64)
    w = 1 / (1 + math.exp(-logit))
    assert w == pytest.approx(0.7193, abs=1e-4)
    out = mixture_target(x0, valid, _other(other), x_t, a, s)
    np.testing.assert_allclose(out.flatten().numpy(), [w, w], atol=1e-6)
    # the observation already tells the outcomes apart: the drawn future, exactly
    assert torch.equal(mixture_target(x0, valid, _other(other, mixable=False), x_t, a, s), x0)
    # frame 0 seen clean (G_full's known frames) where the outcomes differ by 1 >> known_sd: the drawn future
    known = torch.tensor([[True, False]])
    assert float(mixture_target(x0, valid, _other(other), x_t, a, s, known, known_sd=0.05).abs().max()) < 1e-6
    # ... and where they agree on frame 0, only frame 1 weighs: log odds log(0.7 / 0.3) + (0.25 - 0.01) / 1.28
    same0 = torch.tensor([0.0, 1.0]).view(1, 1, 2, 1)
    w1 = 1 / (1 + math.exp(-(math.log(0.7 / 0.3) + (0.25 - 0.01) / 1.28)))
    out = mixture_target(x0, valid, _other(same0), x_t, a, s, known, known_sd=0.05)
    np.testing.assert_allclose(out.flatten().numpy(), [0.0, w1], atol=1e-6)
    # frame 1 invalid in the other outcome: it neither weighs nor moves (log odds from frame 0 alone)
    ov = torch.tensor([[[True, False]]])
    w0 = 1 / (1 + math.exp(-(math.log(0.7 / 0.3) + (0.04 - 0.16) / 1.28)))
    out = mixture_target(x0, valid, _other(other, valid=ov), x_t, a, s)
    np.testing.assert_allclose(out.flatten().numpy(), [w0, 0.0], atol=1e-6)


def test_mixture_target_in_the_losses_and_the_pairs_that_share_an_observation(tmp_path, one_thread):
    """The losses use the mixture target: with an identical other outcome it equals the plain loss (same
    draws), with a different one it does not; ``same_observation_pairs`` compares every feature of a pair;
    training with the mixture target refuses data without both outcomes."""
    from core.train import batch_from_arrays, same_observation_pairs

    data = _arrays()
    feats, tgt, val = batch_from_arrays(data, np.arange(4))
    torch.manual_seed(0)  # the same models whatever ran before (the check below compares two losses)
    model = TrajectoryDiT(MODEL_CONFIGS["G_full"])
    torch.nn.init.normal_(model.final.linear.weight, std=0.5)
    shared = TrajectoryDiT(MODEL_CONFIGS["G_shared"])
    torch.nn.init.normal_(shared.final.linear.weight, std=0.5)
    cfg, sched = TrainConfig(), VPSchedule()

    def other(target):
        from core.train import OtherOutcome

        B = target.shape[0]
        return OtherOutcome(
            target, val, torch.full((B,), -0.7), torch.full((B,), -0.7), torch.ones(B, dtype=torch.bool)
        )

    for run in (lambda o: full_loss(model, sched, feats, tgt, val, torch.Generator().manual_seed(0), cfg, o),
                lambda o: shared_loss(shared, sched, feats, tgt, val, torch.Generator().manual_seed(0), cfg, o)):  # fmt: skip
        plain = float(run(None).detach())
        assert float(run(other(tgt.clone())).detach()) == pytest.approx(plain, rel=1e-6)
        # w ~ 0.5 at any h, so the target moves by ~0.05; the loss (~30, these models' error) by 2-3e-4 of itself
        assert float(run(other(tgt + 0.1)).detach()) != pytest.approx(plain, rel=2e-5)
    pairs = {k: v.copy() for k, v in data.items()}  # clips (0, 1) and (2, 3) as pairs: scene 0's two frames differ
    pairs["agents"][3] = pairs["agents"][2]
    for k in FEATURE_KEYS:
        pairs[k][3] = pairs[k][2]
    assert same_observation_pairs(pairs).tolist() == [False, True]
    with pytest.raises(ValueError, match="needs clips stored under both outcomes"):
        train(data, None, TrainConfig(steps=1, batch=4, target="mixture"), tmp_path / "r", None, {}, progress=False)


def test_decision_weights_raise_the_loss_where_the_two_outcomes_differ_hand_computed(tmp_path, one_thread):
    """Frame rms differences 0, 0.05, 0.2, 0.3 (threshold 0.1) with weight 3: weights 1, 1, 4, 4 on a valid
    mixable pair; an invalid frame keeps 0, a pair whose observations differ keeps 1; in the loss, a weighted
    frame counts 4x: a squared error e on frames (0, 1, 2, 3) = (0, 0, 0, 1) gives 4 / 10 instead of 1 / 4."""
    from core.train import OtherOutcome, decision_weights

    x0 = torch.zeros(1, 1, 4, 4)
    other_t = torch.tensor([0.0, 0.05, 0.2, 0.3]).view(1, 1, 4, 1).expand(1, 1, 4, 4).clone()
    valid = torch.ones(1, 1, 4, dtype=torch.bool)
    cfg = TrainConfig(decision_weight=3.0, decision_threshold=0.1, target="mixture")

    def pair(mixable=True, ovalid=valid):
        return OtherOutcome(other_t, ovalid, torch.zeros(1), torch.zeros(1), torch.tensor([mixable]))

    w = valid.float()
    assert decision_weights(w, x0, valid, pair(), cfg).flatten().tolist() == [1.0, 1.0, 4.0, 4.0]
    assert decision_weights(w, x0, valid, pair(mixable=False), cfg).flatten().tolist() == [1.0] * 4
    ov = torch.tensor([[[True, True, True, False]]])
    assert decision_weights(w, x0, valid, pair(ovalid=ov), cfg).flatten().tolist() == [1.0, 1.0, 4.0, 1.0]
    w_pad = torch.tensor([[[1.0, 1.0, 0.0, 1.0]]])  # a padded frame stays out of the loss
    assert decision_weights(w_pad, x0, valid, pair(), cfg).flatten().tolist() == [1.0, 1.0, 0.0, 4.0]
    assert torch.equal(decision_weights(w, x0, valid, pair(), TrainConfig()), w)  # off by default
    assert torch.equal(decision_weights(w, x0, valid, None, cfg), w)
    from core.diffusion import x0_loss

    x0_hat = torch.zeros(1, 1, 4, 4)
    x0_hat[0, 0, 3] = 1.0  # squared error 1 on frame 3 only
    assert float(x0_loss(x0_hat, x0, decision_weights(w, x0, valid, pair(), cfg))) == pytest.approx(4 / 10)
    assert float(x0_loss(x0_hat, x0, w)) == pytest.approx(1 / 4)
    with pytest.raises(ValueError, match="decision_weight needs target 'mixture'"):
        train(_arrays(), None, TrainConfig(steps=1, batch=4, decision_weight=1.0), tmp_path / "r", None, {},
              progress=False)  # fmt: skip


def test_decision_weights_in_the_losses(one_thread):
    """With a decision weight, a pair whose other outcome differs for one agent gives another loss than
    without (same draws); with an identical other outcome nothing differs, so the loss is the plain one."""
    from core.train import OtherOutcome, batch_from_arrays

    data = _arrays()
    feats, tgt, val = batch_from_arrays(data, np.arange(4))
    model = TrajectoryDiT(MODEL_CONFIGS["G_full"])
    torch.nn.init.normal_(model.final.linear.weight, std=0.5)
    sched = VPSchedule()
    plain_cfg, cfg = TrainConfig(target="mixture"), TrainConfig(target="mixture", decision_weight=3.0)

    def other(target):
        B = target.shape[0]
        return OtherOutcome(
            target, val, torch.full((B,), -0.7), torch.full((B,), -0.7), torch.ones(B, dtype=torch.bool)
        )

    def run(c, o):
        return float(full_loss(model, sched, feats, tgt, val, torch.Generator().manual_seed(0), c, o).detach())

    assert run(cfg, other(tgt.clone())) == pytest.approx(run(plain_cfg, other(tgt.clone())), rel=1e-6)
    moved = tgt.clone()
    moved[:, 0] += 0.5  # the ego's two outcomes differ, the agents' agree (a uniform weight would cancel out)
    assert run(cfg, other(moved)) != pytest.approx(run(plain_cfg, other(moved)), rel=1e-4)


_MMAPPED_PROBE = """
import ctypes, sys
import core.train
libc = ctypes.CDLL("libc.so.6")
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost".split()]
libc.mallinfo2.restype, libc.malloc.restype = Info, ctypes.c_void_p
libc.malloc.argtypes, libc.free.argtypes = [ctypes.c_size_t], [ctypes.c_void_p]
if sys.argv[1] == "keep":
    assert core.train.keep_freed_memory() is True
out = []
for size in (1 << 20, 8 << 20, 40 << 20):
    before = libc.mallinfo2().hblkhd
    p = libc.malloc(size)
    out.append((libc.mallinfo2().hblkhd - before) >> 20)
    libc.free(p)
print(*out)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt is Linux-only")
def test_keep_freed_memory_serves_step_sized_tensors_from_the_heap():
    """Each process starts with glibc's default: a 1 MB or 8 MB block is a fresh mmap (page-faulted in at
    every step); after keep_freed_memory() it comes from the heap, and over 32 MB it is still mapped."""
    import subprocess
    from pathlib import Path

    def mmapped_mb(mode):
        run = subprocess.run(
            [sys.executable, "-c", _MMAPPED_PROBE, mode], capture_output=True, text=True, check=True,
            cwd=Path(__file__).resolve().parents[1],
        )  # fmt: skip
        return [int(v) for v in run.stdout.split()]

    assert mmapped_mb("default") == [1, 8, 40]
    assert mmapped_mb("keep") == [0, 0, 40]


def test_bf16_precision_gives_the_fp32_loss_to_bfloat16_rounding_and_exports_fp32(tmp_path, one_thread, monkeypatch):
    """``precision="bf16"`` (train --precision bf16): on the same draws both models' losses agree with fp32's
    to bfloat16 rounding (not exactly) and their gradients point the same way; ``train`` runs with it, exports
    fp32 weights and refuses an unknown precision. (The CPU check is forced to pass: on a CPU without
    AVX512-BF16 ``train`` refuses bf16, the next test.)"""
    import core.train.loop
    from core.train import Objective, autocast_context, batch_from_arrays

    monkeypatch.setattr(core.train.loop, "bf16_matmul_is_native", lambda device: True)

    data = _arrays()
    feats, tgt, val = batch_from_arrays(data, np.arange(4))
    tgt = tgt + 0.3 * torch.randn(tgt.shape, generator=torch.Generator().manual_seed(2))  # not constant velocity
    for name in ("G_shared", "G_full"):
        torch.manual_seed(0)
        model = _perturb(TrajectoryDiT(MODEL_CONFIGS[name]))  # adaLN-Zero starts at the identity
        objective = Objective(model, name, VPSchedule(), TrainConfig())

        def loss_and_grad(precision, model=model, objective=objective):
            model.zero_grad(set_to_none=True)
            with autocast_context(TrainConfig(precision=precision), tgt.device):
                loss = objective(feats, tgt, val, torch.Generator().manual_seed(0))
            loss.backward()
            return float(loss.detach()), torch.cat([p.grad.flatten() for p in model.parameters()])

        (l32, g32), (l16, g16) = loss_and_grad("fp32"), loss_and_grad("bf16")
        assert l32 > 0.01 and 1e-6 < abs(l16 - l32) / l32 < 0.02, (name, l32, l16)
        assert float(torch.nn.functional.cosine_similarity(g16, g32, dim=0)) > 0.99, name
    summary = train(data, None, TrainConfig(steps=2, batch=4, warmup=1, precision="bf16"), tmp_path / "r",
                    tmp_path / "out", {}, progress=False)  # fmt: skip
    assert summary["steps"] == 2 and all(np.isfinite(v) for v in summary["loss"].values())
    gen = Generator.load(tmp_path / "out")
    assert all(p.dtype == torch.float32 for m in (gen.shared, gen.full) for p in m.parameters())
    assert isinstance(autocast_context(TrainConfig(), torch.device("cpu")), contextlib.nullcontext)
    with pytest.raises(ValueError, match="precision"):
        train(data, None, TrainConfig(steps=1, batch=4, precision="fp16"), tmp_path / "x", None, {}, progress=False)


def test_bf16_is_refused_where_the_device_would_emulate_it(tmp_path, monkeypatch, capsys):
    """On a CPU without AVX512-BF16 or AMX autocast emulates bfloat16 (an AVX2 EPYC: 12.5x fp32's step in
    bench/bench_train_step.py), so ``train`` and ``train --precision bf16`` refuse it, the command before generating any
    data, with a one-line error and exit code 2; fp32 is unaffected."""
    import coplanner_viz.cli_train
    import core.train as core_train
    import core.train.loop
    from coplanner_viz.__main__ import main

    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():  # the probe agrees with the kernel's CPU flags (torch's probes are private API)
        flags = set(cpuinfo.read_text().split())
        has_unit = bool({"avx512_bf16", "amx_tile"} & flags)
        assert core_train.bf16_matmul_is_native(torch.device("cpu")) == has_unit, has_unit
    monkeypatch.setattr(core.train.loop, "bf16_matmul_is_native", lambda device: False)
    with pytest.raises(ConfigError, match="bf16.*AVX512-BF16 or AMX.*--precision fp32"):
        train(
            _arrays(), None, TrainConfig(steps=1, batch=4, precision="bf16"), tmp_path / "r", None, {}, progress=False
        )
    assert not (tmp_path / "r").exists()
    monkeypatch.setattr(
        coplanner_viz.cli_train, "load_or_generate", lambda *a, **k: pytest.fail("data generated before the check")
    )
    code = main(["train", "--scenes", "4", "--steps", "1", "--precision", "bf16", "--run-dir", str(tmp_path / "c")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error: --precision bf16:") and "\n" not in err, err
    core_train.check_precision("fp32", torch.device("cpu"))  # no error


def test_train_device_auto_cpu_and_cuda_refused_without_a_gpu(tmp_path, monkeypatch, capsys):
    """``train --device``: auto takes this rank's GPU where there is one (cuda:LOCAL_RANK), else the CPU; cpu is the
    CPU even with a GPU; cuda without one is a one-line error (exit 2) before any data is generated."""
    import coplanner_viz.cli_train
    import core.train.loop as loop
    from coplanner_viz.__main__ import main

    monkeypatch.setattr(loop.torch.cuda, "is_available", lambda: False)
    assert loop.training_device() == loop.training_device("cpu") == torch.device("cpu")
    with pytest.raises(ConfigError, match="--device cuda: CUDA is not available"):
        loop.training_device("cuda")
    with pytest.raises(ConfigError, match="unknown device 'tpu'"):
        loop.training_device("tpu")
    monkeypatch.setattr(
        coplanner_viz.cli_train, "load_or_generate", lambda *a, **k: pytest.fail("data generated before the check")
    )
    code = main(["train", "--scenes", "4", "--steps", "1", "--device", "cuda", "--run-dir", str(tmp_path / "c")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error: --device cuda:") and "\n" not in err, err
    monkeypatch.setattr(loop.torch.cuda, "is_available", lambda: True)
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert loop.training_device() == loop.training_device("cuda") == torch.device("cuda:1")
    assert loop.training_device("cpu") == torch.device("cpu")


def test_projected_final_step_is_where_the_budget_or_the_steps_end_the_schedule():
    """50 steps in 60 s (50 steps/min) with 10 of a 30-minute budget used: 20 minutes left -> 1,000 more
    steps, so step 50 + 1,000 of 9,000; a budget that outlasts the steps gives the steps; a spent one, now."""
    from core.train import projected_final_step

    assert projected_final_step(0, 50, 60.0, 600.0, 1800.0, 9000) == 1050
    assert projected_final_step(1000, 1050, 60.0, 600.0, 1800.0, 9000) == 2050  # resumed: the rate is this run's
    assert projected_final_step(0, 50, 60.0, 600.0, 1800.0, 900) == 900
    assert projected_final_step(0, 50, 60.0, 2000.0, 1800.0, 9000) == 50


def test_a_run_the_wall_clock_budget_ends_says_so(tmp_path, one_thread, monkeypatch, capsys):
    """When --minutes will end the schedule before --steps, ``train`` prints where after its first steps,
    and the summary and the exported config.json record ``ended_by: budget``; a run that reaches its steps,
    ``steps``."""
    import core.train.loop

    monkeypatch.setattr(core.train.loop, "BUDGET_NOTICE_STEPS", 2)
    data = _arrays()
    cfg = TrainConfig(steps=10_000, batch=4, warmup=1, budget_min=0.05)  # 3 s: far fewer than 10,000 steps
    summary = train(data, None, cfg, tmp_path / "r", tmp_path / "out", {}, progress=False)
    out = capsys.readouterr().out
    assert 2 <= summary["steps"] < 10_000 and summary["ended_by"] == "budget", summary
    assert "budget: at " in out and "0.05-minute budget (--minutes) ends the schedule near step" in out, out
    assert "of 10,000" in out
    assert json.loads((tmp_path / "out" / "config.json").read_text())["ended_by"] == "budget"
    done = train(
        data, None, TrainConfig(steps=3, batch=4, warmup=1), tmp_path / "s", tmp_path / "o2", {}, progress=False
    )
    assert done["ended_by"] == "steps" and "budget:" not in capsys.readouterr().out
    assert json.loads((tmp_path / "o2" / "config.json").read_text())["ended_by"] == "steps"


def test_train_exports_into_its_run_dir_unless_told_otherwise(tmp_path):
    """``train`` without ``--export`` exports to RUN_DIR/export, never over the shipped core/checkpoints (a
    122-step timing run did, 2026-12-22); ``--export DIR`` still exports where it says."""
    import argparse

    from coplanner_viz.cli_train import add_train_args, export_dir_of
    from core.train import REPO

    parser = add_train_args(argparse.ArgumentParser())
    run = tmp_path / "run"
    assert export_dir_of(parser.parse_args(["--run-dir", str(run)])) == run / "export"
    shipped = REPO / "core" / "checkpoints"
    assert export_dir_of(parser.parse_args(["--run-dir", str(run), "--export", str(shipped)])) == shipped
