"""The denoiser's network on ONNX Runtime (core.graph_denoiser) against the torch path, on the shipped checkpoint.

Exactness (issue 38): not bitwise, ONNX Runtime's kernels sum in another order; one step's output within 1e-5 of
torch's, a round's samples (3 anchors + 9 branches, 10 steps each) within 1e-5. Without onnxruntime the torch
path runs, bitwise the same as ``GRAPH = False``.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import core.graph_denoiser as gd
from core.generator import Generator
from core.observation import observation_from_log
from core.scenario import load_scene

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(gd.ort is None, reason="onnxruntime is not installed")


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setattr(gd, "CACHE_DIR", tmp_path_factory.getbasetemp() / "graphs")  # not the user's cache


@pytest.fixture(scope="module")
def setup():
    gen = Generator.load()
    scene = load_scene(ROOT / "scenarios" / "merge.json")
    feats = gen.build_features(observation_from_log(scene, scene.start_frame))
    return gen, feats


def _round(gen, feats, seed=3, **kw):
    g = torch.Generator().manual_seed(seed)
    ctx = gen.encode(feats)
    anchors = gen.sample_shared(ctx, 3, 40, 10, generator=g)
    return anchors, gen.sample_full(ctx, anchors, 3, 40, 10, generator=g, **kw)


@pytest.mark.parametrize("name", ["shared", "full"])
def test_one_step_is_the_torch_denoiser(setup, name, tmp_path):
    gen, feats = setup
    model = getattr(gen, name)
    graph = gd.GraphDenoiser(model, cache_dir=tmp_path)
    with torch.inference_mode():
        enc = model.encode(feats)
        n, A = int(feats.gen_mask.sum()), gen.num_agents
        B, T = 4, model.cfg.horizon
        x = torch.randn(B, A, T, 4, generator=torch.Generator().manual_seed(1))
        h = torch.full((B,), 0.37)
        if model.cfg.conditional:
            known = (torch.arange(T) < 30).float().expand(B, T)
            values = torch.randn(B, A, T, 4, generator=torch.Generator().manual_seed(2))
            tok_in = model.known_embedding(enc, feats.gen_mask, known, values)
            ref = model.denoise(x, h, enc, feats.gen_mask, gen.schedule, known, values)
        else:
            tok_in = enc.agent_tokens[:, :n]
            ref = model.denoise(x, h, enc, feats.gen_mask, gen.schedule)
        denoise = graph.stage(enc, tok_in, gen.schedule)
        out = denoise(x, h)
        again = denoise(x, h)  # the time's coefficients and modulations from the table
    assert out.shape == ref.shape == (B, A, T, 4)
    assert n < A and not out[:, n:].any()  # the padding slots are zero, as the torch path leaves them
    assert ref.abs().max() > 0.1  # a trained network's output, not the zero-initialised one
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-5)
    assert torch.equal(out, again) and len(graph._steps) == 1


@pytest.mark.parametrize("kw", [{}, {"continuity": True}, {"strategy": "direct"}])
def test_a_round_is_the_torch_paths_within_1e_5(setup, kw, monkeypatch):
    gen, feats = setup
    anchors, branches = _round(gen, feats, **kw)
    monkeypatch.setattr(gd, "GRAPH", False)
    ref_anchors, ref_branches = _round(gen, feats, **kw)
    torch.testing.assert_close(anchors, ref_anchors, rtol=0, atol=1e-5)
    torch.testing.assert_close(branches, ref_branches, rtol=0, atol=1e-5)
    assert len(gen._graphs) == 2  # both stages did run on the graph


def test_without_onnxruntime_the_torch_path_runs_bitwise(setup, monkeypatch):
    gen, feats = setup
    monkeypatch.setattr(gd, "ort", None)
    anchors, branches = _round(gen, feats)
    monkeypatch.setattr(gd, "GRAPH", False)
    ref_anchors, ref_branches = _round(gen, feats)
    assert torch.equal(anchors, ref_anchors) and torch.equal(branches, ref_branches)


def test_callbacks_see_every_step(setup):
    gen, feats = setup
    events = []
    ctx = gen.encode(feats)
    gen.sample_shared(ctx, 2, 40, 10, generator=torch.Generator().manual_seed(0), callback=events.append)
    assert [e["step"] for e in events] == list(range(10)) and events[-1]["sigma"] == 0.0


def test_the_cache_serves_the_export_and_a_damaged_file_is_exported_again(setup, tmp_path, monkeypatch):
    gen, _ = setup
    first = gd.GraphDenoiser(gen.shared, cache_dir=tmp_path)
    files = {f.name.rsplit("-", 1)[1]: f for f in tmp_path.glob("*.onnx")}
    assert sorted(files) == ["encoder.onnx", "net.onnx"]
    assert files["net.onnx"].read_bytes() == first._bytes["net"]

    def no_export(model, part):
        raise AssertionError("exported although the cache holds the graph")

    monkeypatch.setattr(gd, "export", no_export)
    assert gd.GraphDenoiser(gen.shared, cache_dir=tmp_path)._bytes == first._bytes
    monkeypatch.undo()
    files["net.onnx"].write_bytes(b"not an onnx model")
    again = gd.GraphDenoiser(gen.shared, cache_dir=tmp_path)
    assert again._bytes == first._bytes and files["net.onnx"].read_bytes() == first._bytes["net"]  # cached anew
    assert gd.cache_key(gen.shared) != gd.cache_key(gen.full)


def test_the_cache_keeps_the_most_recently_used_weight_sets(tmp_path):
    """prune deletes whole weight sets (both parts), least recently used first; a load marks a set used."""
    import os

    for i, key in enumerate(("aaa", "bbb", "ccc", "ddd")):
        for part in ("encoder", "net"):
            f = tmp_path / f"{key}-{part}.onnx"
            f.write_bytes(b"x")
            os.utime(f, (1000.0 + i, 1000.0 + i))
    (tmp_path / "notes.txt").write_text("not a graph")
    gd._touch(tmp_path / "aaa-net.onnx")  # the oldest, used just now
    assert sorted(gd.prune(tmp_path, keep=2)) == ["bbb", "ccc"]
    assert sorted(f.name for f in tmp_path.iterdir()) == [
        "aaa-encoder.onnx", "aaa-net.onnx", "ddd-encoder.onnx", "ddd-net.onnx", "notes.txt",
    ]  # fmt: skip
    assert gd.prune(tmp_path / "missing") == []


def test_the_checkpoint_digest_names_the_weights_until_they_change():
    gen = Generator.load()  # its own models: one is changed below
    digests = gen.info["sha256"]
    model = gen.shared
    assert gd._names[model][0] == digests["G_shared.safetensors"]
    assert gd._names[gen.full][0] == digests["G_full.safetensors"]
    named = gd.cache_key(model)  # from the digest, the weights not hashed again
    gd.name_weights(model, None)
    hashed = gd.cache_key(model)
    assert named != hashed
    gd.name_weights(model, "0" * 64)
    assert gd.cache_key(model) not in (named, hashed)  # another digest, another key
    gd.name_weights(model, digests["G_shared.safetensors"])
    assert gd.cache_key(model) == named
    with torch.no_grad():
        model.final.linear.bias.add_(0.5)  # in place: the digest no longer names the weights
    changed = gd.cache_key(model)
    assert changed not in (named, hashed)
    gd.name_weights(model, None)
    assert gd.cache_key(model) == changed  # the bytes hashed


@pytest.mark.parametrize("name", ["shared", "full"])
def test_the_encoder_is_the_torch_encoder(setup, name, tmp_path):
    gen, feats = setup
    model = getattr(gen, name)
    with torch.inference_mode():
        ref, out = model.encode(feats), gd.GraphDenoiser(model, cache_dir=tmp_path).encode(feats)
    assert torch.equal(out.mask, ref.mask) and not ref.mask.all()  # padded route / agent slots are masked
    for a, b in [(out.tokens, ref.tokens), (out.agent_tokens, ref.agent_tokens), *zip(out.kv[0], ref.kv[0])]:
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
    torch.testing.assert_close(out.kv[1][1], ref.kv[1][1], rtol=0, atol=1e-5)


def test_changed_weights_rebuild_the_graph(setup):
    gen, feats = setup
    gen2 = Generator(gen.shared, Generator.load().full, gen.schedule)
    a = _round(gen2, feats)[1]
    old = gen2._graphs[id(gen2.full)]
    with torch.no_grad():
        gen2.full.final.linear.bias.add_(0.5)  # in place: the graph is stale
    b = _round(gen2, feats)[1]
    assert gen2._graphs[id(gen2.full)] is not old
    assert (a - b).abs().max() > 0.1


def test_a_failed_export_falls_back_to_the_torch_path(setup, monkeypatch):
    gen, feats = setup
    fresh = Generator(gen.shared, gen.full, gen.schedule)

    def fail(model, part):
        raise gd.ExportError("no onnx here")

    monkeypatch.setattr(gd, "export", fail)
    monkeypatch.setattr(gd, "GRAPH", True)  # restored after the test: the failure turns it off
    monkeypatch.setattr(gd, "CACHE_DIR", Path("/nonexistent/graphs"))  # no cached graph either
    anchors, branches = _round(fresh, feats)
    assert gd.GRAPH is False and fresh._graphs == {}
    ref_anchors, ref_branches = _round(fresh, feats)
    assert torch.equal(anchors, ref_anchors) and torch.equal(branches, ref_branches)


def test_the_step_graph_sums_its_output_and_a_nan_weight_is_reported(setup):
    """The per-step finiteness check reads the graph's sum of its output (``Stage.total``); a NaN in the
    network still raises, counted over every element as on the torch path."""
    from core.generator import NonFiniteOutputError

    gen, feats = setup
    fresh = Generator(gen.shared, Generator.load().full, gen.schedule)
    ctx = fresh.encode(feats)
    anchors = fresh.sample_shared(ctx, 3, 40, 10, generator=torch.Generator().manual_seed(0))
    graph = fresh._graphs[id(fresh.full)]
    with torch.inference_mode():
        n = fresh.full._valid_agents(feats.gen_mask)
        stage = graph.stage(ctx.full, ctx.full.agent_tokens[:, :n], gen.schedule)
        x = torch.randn(2, gen.num_agents, 80, 4, generator=torch.Generator().manual_seed(1))
        out = stage(x, torch.full((2,), 0.5))
    assert stage.out is out and stage.total == pytest.approx(float(out.double().sum()), rel=1e-5, abs=1e-3)
    with torch.no_grad():
        fresh.full.final.linear.bias[7] = float("nan")  # in place: the graph is built again, with the NaN
    with pytest.raises(NonFiniteOutputError, match=r"full: \d+ of \d+ elements of model output 1 are non-finite"):
        fresh.sample_full(fresh.encode(feats), anchors, 3, 40, 10, generator=torch.Generator().manual_seed(0))
    assert fresh._graphs[id(fresh.full)] is not graph


def test_a_parameter_or_submodule_replaced_rebuilds_the_graph(setup):
    gen, feats = setup
    gen2 = Generator(gen.shared, Generator.load().full, gen.schedule)
    a = _round(gen2, feats)[1]
    old = gen2._graphs[id(gen2.full)]
    state = gd.weights_state(gen2.full)
    assert gd.weights_state(gen2.full) == state  # unchanged weights: the same state, the graph kept
    lin = gen2.full.final.linear
    lin.bias = torch.nn.Parameter(lin.bias.detach() + 0.5, requires_grad=False)  # a new tensor in the slot
    assert gd.weights_state(gen2.full) != state
    b = _round(gen2, feats)[1]
    assert gen2._graphs[id(gen2.full)] is not old and (a - b).abs().max() > 0.1
    state = gd.weights_state(gen2.full)
    new = torch.nn.Linear(lin.in_features, lin.out_features).requires_grad_(False)
    with torch.no_grad():
        new.weight.copy_(lin.weight)
        new.bias.copy_(lin.bias - 0.5)
    gen2.full.final.linear = new  # a submodule replaced: seen too (cache_key trusts the digest only while unchanged)
    assert gd.weights_state(gen2.full) != state
    assert (_round(gen2, feats)[1] - a).abs().max() < 1e-5  # the bias back where it was: the first round's samples
