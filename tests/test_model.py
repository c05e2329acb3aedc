"""Model: adaLN-Zero identity, masks respected, generator facade (shapes, determinism, non-finite)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from core.diffusion import VPSchedule
from core.features import build_features, collate
from core.generator import Generator, NonFiniteOutputError
from core.model import MODEL_CONFIGS, ModelConfig, TrajectoryDiT
from core.observation import observation_from_log
from core.train import export_checkpoint
from tests.test_features import tiny_scene

SCHEDULE = VPSchedule()
SMALL = ModelConfig(horizon=80, conditional=True, d_model=32, heads=2, dit_blocks=1)


def _feats(seed=0, frame=30):
    return build_features(observation_from_log(tiny_scene(seed), frame))


def _perturb(model: TrajectoryDiT, scale: float = 0.05, seed: int = 0) -> TrajectoryDiT:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)
    return model


@pytest.mark.parametrize("name", ["G_shared", "G_full"])
def test_zero_initialised_dit_is_the_identity_of_its_parameterisation(name):
    model = TrajectoryDiT(MODEL_CONFIGS[name]).eval()
    f = _feats()
    T = model.cfg.horizon
    x = torch.randn(4, 11, T, 4)
    h = torch.tensor([0.05, 0.3, 0.7, 1.0])
    known = (torch.arange(T) < 40).float().expand(4, T) if model.cfg.conditional else None
    vals = torch.randn(4, 11, T, 4) if model.cfg.conditional else None
    with torch.no_grad():
        out = model.denoise(x, h, model.encode(f), f.gen_mask, SCHEDULE, known, vals)
    c_skip = SCHEDULE.precondition(h)[1].view(-1, 1, 1, 1)
    assert torch.allclose(out, c_skip * x, atol=1e-6)
    assert model.num_params() < 2_000_000


def test_padded_context_and_padded_agents_are_ignored():
    model = _perturb(TrajectoryDiT(SMALL)).eval()
    f = _feats()
    n_ctx = int(f.agents_mask.sum())
    junk = f.agents.clone()
    junk[:, n_ctx:] = 7.0  # padded context agents
    lanes = f.lanes.clone()
    lanes[:, ~f.lanes_mask[0]] = -3.0
    g = build_features(observation_from_log(tiny_scene(0), 30))
    g = type(g)(**dict(g.tensors(), agents=junk, lanes=lanes), gen_ids=g.gen_ids)
    x = torch.randn(2, 11, 80, 4)
    h = torch.tensor([0.2, 0.8])
    with torch.no_grad():
        a = model.denoise(x, h, model.encode(f), f.gen_mask, SCHEDULE)
        b = model.denoise(x, h, model.encode(g), g.gen_mask, SCHEDULE)
        x2 = x.clone()
        x2[:, 5:] = 100.0  # padded generated agents (the tiny scene has ego + 4)
        c = model.denoise(x2, h, model.encode(f), f.gen_mask, SCHEDULE)
    assert torch.allclose(a[:, :5], b[:, :5], atol=1e-5)  # real agents unaffected by padding content
    assert torch.allclose(a[:, :5], c[:, :5], atol=1e-5)
    assert (a[:, 5:] == 0).all()  # padding slots are skipped: zero = constant velocity


def test_shared_context_batch_matches_per_sample_context():
    model = _perturb(TrajectoryDiT(SMALL)).eval()
    f = _feats()
    x = torch.randn(3, 11, 80, 4)
    h = torch.tensor([0.1, 0.5, 0.9])
    with torch.no_grad():
        one = model.denoise(x, h, model.encode(f), f.gen_mask, SCHEDULE)
        fb = collate([f, f, f])
        many = model.denoise(x, h, model.encode(fb), fb.gen_mask, SCHEDULE)
    assert torch.allclose(one, many, atol=1e-5)


def _uneven_batch(n: int = 9):
    """``n`` copies of the tiny scene, row i keeping its first 1 + i % 5 context agents and 1 + i % 3 lanes
    (valid slots first, as build_features lays them out), so the rows' token counts differ."""
    f = _feats()
    rows = []
    for i in range(n):
        am, lm = f.agents_mask.clone(), f.lanes_mask.clone()
        am[:, 1 + i % 5 :] = False
        lm[:, 1 + i % 3 :] = False
        rows.append(type(f)(**dict(f.tensors(), agents_mask=am, lanes_mask=lm), gen_ids=f.gen_ids))
    return collate(rows)


def test_chunked_encoding_keeps_every_valid_token_and_gradient(monkeypatch):
    from core.model import ContextEncoder

    model = _perturb(TrajectoryDiT(SMALL))
    f = _uneven_batch()
    assert len(set(f.agents_mask.sum(1).tolist())) == 5 and len(set(f.lanes_mask.sum(1).tolist())) == 3
    x = torch.randn(f.batch_size, 11, 80, 4, generator=torch.Generator().manual_seed(1))
    h = torch.linspace(0.1, 0.9, f.batch_size)
    out = {}
    for rows in (0, 2):  # whole batch; chunks of 2 sorted rows (5 chunks, the last of 1)
        monkeypatch.setattr(ContextEncoder, "CHUNK_ROWS", rows)
        model.zero_grad(set_to_none=True)
        tokens, mask = model.encoder(f)
        y = model.denoise(x, h, model.encode(f), f.gen_mask, SCHEDULE)
        (y.square() * f.gen_mask[:, :, None, None]).mean().backward()
        grads = {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}
        out[rows] = tokens.detach(), mask, y.detach(), grads
    (t0, m0, y0, g0), (t1, m1, y1, g1) = out[0], out[2]
    assert t0.shape == t1.shape and torch.equal(m0, m1)
    assert torch.allclose(t0[m0], t1[m1], atol=1e-5)  # every valid token, each in its row and slot
    assert (t1[~m1].abs().sum(-1) == 0).sum() > 0  # lane slots beyond a chunk's fullest row: not run
    assert torch.allclose(y0, y1, atol=1e-5)
    assert g0.keys() == g1.keys() and any(k.startswith("encoder.") for k in g0)
    for k in g0:
        assert torch.allclose(g0[k], g1[k], rtol=1e-4, atol=1e-7), k
    monkeypatch.setattr(ContextEncoder, "CHUNK_ROWS", 2)
    with torch.no_grad():  # each row as if encoded alone
        for i in (0, 4, 8):
            alone, m_alone = model.encoder(f.select(torch.tensor([i])))
            n = int(m_alone.sum())
            assert torch.allclose(alone[0][m_alone[0]], t1[i][m1[i]], atol=1e-5) and int(m1[i].sum()) == n


def test_cached_time_conditioning_matches_and_follows_weight_updates():
    """At inference one time per batch is conditioned once and reused; the cache must give the uncached
    result and must not outlive an in-place weight update (EMA, optimiser steps, load_state_dict)."""
    model = _perturb(TrajectoryDiT(SMALL)).eval()
    f = _feats()
    enc = model.encode(f)
    x = torch.randn(3, 11, 80, 4)
    h = torch.full((3,), 0.4)

    def run(grad: bool):
        with torch.set_grad_enabled(grad):
            return model.denoise(x, h, enc, f.gen_mask, SCHEDULE).detach()

    with torch.no_grad():
        enc = model.encode(f)
    ref = run(True)  # grad enabled: never cached
    assert torch.allclose(run(False), ref, atol=1e-5) and len(model._cond_cache) == 1
    assert torch.equal(run(False), run(False))  # second call: from the cache
    _perturb(model, seed=1)  # in place, like an EMA update
    with torch.no_grad():
        enc = model.encode(f)
    new = run(True)
    assert not torch.allclose(new, ref, atol=1e-3)
    assert torch.allclose(run(False), new, atol=1e-5)
    mixed = torch.tensor([0.4, 0.4, 0.7])  # different times in one batch: computed per row
    with torch.no_grad():
        per_row = model.denoise(x, mixed, enc, f.gen_mask, SCHEDULE)
        last = model.denoise(x[2:], mixed[2:], enc, f.gen_mask, SCHEDULE)
    assert torch.allclose(per_row[2:], last, atol=1e-5)


def test_cached_preconditioning_per_schedule_and_after_a_conversion():
    """The inference caches (preconditioning per schedule and time, modulations) give the uncached result
    for both parameterisations, and a conversion (``to``, ``float``: it may replace the parameters) starts
    them afresh."""
    model = _perturb(TrajectoryDiT(SMALL)).eval()
    f = _feats()
    x = torch.randn(2, 11, 80, 4)
    h = torch.full((2,), 0.3)
    edm = VPSchedule(skip=True)

    def run(grad: bool, schedule: VPSchedule):
        with torch.no_grad():
            enc = model.encode(f)
        with torch.set_grad_enabled(grad):
            return model.denoise(x, h, enc, f.gen_mask, schedule).detach()

    for schedule in (SCHEDULE, edm):
        assert torch.allclose(run(False, schedule), run(True, schedule), atol=1e-6)
    assert len(model._pre_cache) == 2  # one entry per (schedule, time)
    assert not torch.allclose(run(False, SCHEDULE), run(False, edm), atol=1e-3)  # c_skip x differs
    cached = run(False, SCHEDULE)
    model.float()
    assert model._pre_cache == {} and model._cond_cache == {} and model._cond_params is None
    assert torch.equal(run(False, SCHEDULE), cached)


@pytest.fixture(scope="module")
def generator(tmp_path_factory) -> tuple[Generator, Path]:
    torch.manual_seed(0)
    models = {n: _perturb(TrajectoryDiT(MODEL_CONFIGS[n]), 0.02, i) for i, n in enumerate(("G_shared", "G_full"))}
    path = tmp_path_factory.mktemp("ckpt")
    export_checkpoint(path, models, {"seed": 0})
    return Generator.load(path), path


def test_generator_round_shapes_and_known_frames(generator):
    gen, _ = generator
    f = _feats()
    ctx = gen.encode(f)
    events = []
    anchors = gen.sample_shared(ctx, 3, 40, steps=4, generator=torch.Generator().manual_seed(0), callback=events.append)
    assert anchors.shape == (3, 11, 40, 4) and len(events) == 4 and events[0]["stage"] == "shared"
    for strategy in ("pivot", "direct"):
        fut = gen.sample_full(
            ctx, anchors, 2, 40, steps=4, strategy=strategy, generator=torch.Generator().manual_seed(1)
        )
        assert fut.shape == (3, 2, 11, 80, 4)
        assert torch.equal(fut[:, :, :, :40], anchors[:, None].expand(3, 2, 11, 40, 4))
    reg = gen.sample_full(ctx, None, 5, 40, steps=4, strategy="regular")
    assert reg.shape == (1, 5, 11, 80, 4)
    world = gen.to_world(fut, f)
    assert world.shape == (3, 2, 11, 80, 3)


def test_generator_sampling_is_deterministic_for_a_fixed_seed(generator):
    gen, _ = generator
    ctx = gen.encode(_feats())

    def run(seed):
        g = torch.Generator().manual_seed(seed)
        a = gen.sample_shared(ctx, 2, 30, steps=3, generator=g)
        return gen.sample_full(ctx, a, 2, 30, steps=3, generator=g)

    assert torch.equal(run(3), run(3))
    assert not torch.equal(run(3), run(4))


def test_non_finite_output_raises(generator):
    _, path = generator
    gen = Generator.load(path)
    with torch.no_grad():
        gen.full.final.linear.bias.fill_(float("nan"))
    ctx = gen.encode(_feats())
    anchors = gen.sample_shared(ctx, 1, 20, steps=2)
    with pytest.raises(NonFiniteOutputError):
        gen.sample_full(ctx, anchors, 2, 20, steps=2)


def test_cross_attention_keys_and_values_as_views_keep_values_and_gradients():
    """``project_kv`` unbinds the stacked projection (no zero-filled buffer per index in backward):
    the same keys, values and parameter gradients as indexing it."""
    from core.model import Attention

    torch.manual_seed(0)
    attn = Attention(32, 2)
    ctx = torch.randn(3, 7, 32)

    def grads(project):
        attn.zero_grad(set_to_none=True)
        k, v = project(ctx)
        (k.square().sum() + (v * torch.arange(v.numel()).view(v.shape)).sum()).backward()
        return k.detach(), v.detach(), attn.kv.weight.grad.clone(), attn.kv.bias.grad.clone()

    def indexed(c):
        kv = attn.kv(c).view(3, 7, 2, 2, 16).permute(2, 0, 3, 1, 4)
        return kv[0], kv[1]

    new, old = grads(attn.project_kv), grads(indexed)
    assert new[0].shape == (3, 2, 7, 16)
    for a, b in zip(new, old):
        assert torch.equal(a, b)


def test_bf16_autocast_keeps_attention_and_the_output_in_fp32_and_close_to_fp32():
    """Under ``torch.autocast(bfloat16)`` (train --precision bf16) the linear layers run in bfloat16 but the
    attention product stays fp32 (the CPU's bf16 attention backward is slower), the network output is
    fp32, and it agrees with the fp32 forward to bfloat16's precision; gradients reach the fp32 weights."""
    import torch.nn.functional as F

    torch.manual_seed(0)
    model = _perturb(TrajectoryDiT(MODEL_CONFIGS["G_full"]))  # adaLN-Zero starts at the identity
    feats = collate([_feats(0), _feats(1)])
    T, D = model.cfg.horizon, model.cfg.features.state_dim
    x = torch.randn(2, feats.gen_mask.shape[1], T, D, generator=torch.Generator().manual_seed(1))
    h = torch.tensor([0.3, 0.7])
    seen = []
    real_sdpa = F.scaled_dot_product_attention

    def spy(q, k, v, **kw):
        seen.append((q.dtype, k.dtype, v.dtype))
        return real_sdpa(q, k, v, **kw)

    ref = model(x, h, model.encode(feats), feats.gen_mask).detach()
    F.scaled_dot_product_attention = spy
    try:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            ctx = model.encode(feats)
            out = model(x, h, ctx, feats.gen_mask)
            assert model.x_in(torch.zeros(1, model.x_in.in_features)).dtype == torch.bfloat16  # on for the linears
    finally:
        F.scaled_dot_product_attention = real_sdpa
    assert len(seen) == model.cfg.encoder_layers + 2 * model.cfg.dit_blocks
    assert all(d == (torch.float32,) * 3 for d in seen), seen
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    n = int(feats.gen_mask.sum(1).max())
    rel = (out[:, :n] - ref[:, :n]).norm() / ref[:, :n].norm()
    assert 1e-5 < rel < 3e-2, float(rel)  # bfloat16 rounding (8-bit mantissa), not fp32 equality
    out[:, :n].square().mean().backward()
    g = model.x_in.weight.grad
    assert g is not None and g.dtype == torch.float32 and torch.isfinite(g).all() and g.abs().sum() > 0
