"""The inference path built for overhead gives the samples of the plain path, and runs where it is told to.

Exactness (issue 38), against ``core.model.FAST_INFERENCE = False`` (the plain path): dropping all-valid attention
masks and deriving the agent cues once are bitwise; the sigmoid form of the tanh GELU, G_full's input projection
split into a per-stage constant part and the noisy-state part, and the network on ONNX Runtime
(``core.graph_denoiser``, tests/test_graph_denoiser.py) differ by float rounding (within 1e-5 of a round).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import core.graph_denoiser
import core.model
from core.coplanner import CoPlanner, CoPlannerConfig
from core.device import resolve_device
from core.errors import ConfigError
from core.generator import Generator
from core.observation import observation_from_log
from core.scenario import load_scene

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def setup():
    gen = Generator.load()
    scene = load_scene(ROOT / "scenarios" / "merge.json")
    feats = gen.build_features(observation_from_log(scene, scene.start_frame))
    return gen, feats


def _round(gen, feats, seed=3, continuity=False):
    g = torch.Generator().manual_seed(seed)
    ctx = gen.encode(feats)
    anchors = gen.sample_shared(ctx, 3, 40, 10, generator=g)
    return anchors, gen.sample_full(ctx, anchors, 3, 40, 10, generator=g, continuity=continuity)


@pytest.mark.parametrize("continuity", [False, True])
def test_round_equals_the_plain_path(setup, continuity, monkeypatch):
    gen, feats = setup
    anchors, branches = _round(gen, feats, continuity=continuity)
    monkeypatch.setattr(core.model, "FAST_INFERENCE", False)
    ref_anchors, ref_branches = _round(gen, feats, continuity=continuity)
    torch.testing.assert_close(anchors, ref_anchors, rtol=0, atol=1e-5)  # G_shared: the GELU's rounding only
    assert branches.shape == (3, 3, gen.num_agents, gen.horizon, 4)
    torch.testing.assert_close(branches, ref_branches, rtol=0, atol=1e-5)  # G_full: float rounding only
    assert not torch.equal(branches[0, 0], branches[0, 1])  # the branches of an anchor do differ


def test_the_bitwise_shortcuts_are_bitwise(setup, monkeypatch):
    gen, feats = setup
    monkeypatch.setattr(core.graph_denoiser, "GRAPH", False)  # torch's kernels on both sides
    monkeypatch.setattr(core.model, "gelu_tanh", lambda x: torch.nn.functional.gelu(x, approximate="tanh"))
    anchors, _ = _round(gen, feats)  # masks dropped and cues shared, but the plain GELU
    monkeypatch.setattr(core.model, "FAST_INFERENCE", False)
    assert torch.equal(anchors, _round(gen, feats)[0])


def test_fast_gelu_is_the_tanh_gelu():
    x = torch.linspace(-8, 8, 4001)
    ref = torch.nn.functional.gelu(x.double(), approximate="tanh")
    torch.testing.assert_close(core.model.gelu_tanh(x).double(), ref, rtol=0, atol=1e-6)


def test_known_embedding_is_the_input_projection_minus_the_state_part(setup):
    gen, feats = setup
    m = gen.full
    with torch.inference_mode():
        ctx = m.encode(feats)
        B, A, T, D = 2, gen.num_agents, gen.horizon, 4
        known = (torch.arange(T) < 40).float().expand(B, T)
        values = torch.randn(B, A, T, D, generator=torch.Generator().manual_seed(0))
        emb = m.known_embedding(ctx, feats.gen_mask, known, values)
        n = int(feats.gen_mask.sum())
        assert emb.shape == (B, n, m.cfg.d_model)
        x = torch.zeros(B, n, T * D)  # a zero state: the input projection is the known part alone
        inp = torch.cat([x, (values[:, :n] * known[:, None, :, None]).flatten(2), known[:, None].expand(B, n, T)], -1)
        torch.testing.assert_close(emb, m.x_in(inp) + ctx.agent_tokens[:, :n], rtol=1e-5, atol=1e-5)


def test_device_cpu_by_default_and_a_clear_error_without_cuda():
    assert resolve_device(None) == torch.device("cpu") == resolve_device("cpu")
    with pytest.raises(ConfigError, match="unknown device 'tpu'"):
        resolve_device("tpu")
    if torch.cuda.is_available():
        assert resolve_device("cuda").type == "cuda"
        return
    with pytest.raises(ConfigError, match="CUDA is not available"):
        resolve_device("cuda")
    with pytest.raises(ConfigError, match="CUDA is not available"):
        _ = CoPlanner(CoPlannerConfig(device="cuda")).generator


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU here")
def test_a_round_on_cuda_matches_the_cpu(setup):
    gen, feats = setup
    cuda = Generator.load(device="cuda")
    anchors, branches = _round(cuda, feats)
    ref_anchors, ref_branches = _round(gen, feats)
    assert anchors.device.type == "cpu"  # samples come back on the CPU
    torch.testing.assert_close(anchors, ref_anchors, rtol=0, atol=1e-4)
    torch.testing.assert_close(branches, ref_branches, rtol=0, atol=1e-4)
