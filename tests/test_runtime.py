"""The torch-free inference path (core.runtime.GraphRuntime) against the torch Generator's graph path, on the shipped
checkpoint: the same samples bit for bit, from memory and from its cache file; what it declines goes to torch."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import core.graph_denoiser as gd
from core import runtime
from core.coplanner import CoPlanner, CoPlannerConfig
from core.errors import NonFiniteOutputError
from core.generator import Generator
from core.noise import Noise
from core.observation import observation_from_log
from core.scenario import load_scene

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(gd.ort is None, reason="onnxruntime is not installed")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("xdg") / "coplanner_viz" / "graphs"


@pytest.fixture(autouse=True)
def _cache(cache, monkeypatch):
    monkeypatch.setattr(gd, "CACHE_DIR", cache)  # not the user's cache


@pytest.fixture(scope="module")
def setup(cache):
    mp = pytest.MonkeyPatch()
    mp.setattr(gd, "CACHE_DIR", cache)
    gen = Generator.load()
    rt = gen.runtime()
    mp.undo()
    scene = load_scene(ROOT / "scenarios" / "merge.json")
    obs = observation_from_log(scene, scene.start_frame + 20)
    return gen, rt, obs


def _round(gen, feats, strategy="pivot", seed=5):
    noise = Noise(seed)
    ctx = gen.encode(feats)
    anchors = gen.sample_shared(ctx, 3, 30, 10, generator=noise)
    full = gen.sample_full(ctx, anchors, 3, 30, 10, strategy, generator=noise)
    return np.asarray(anchors), np.asarray(full)


@pytest.mark.parametrize("strategy", ["pivot", "direct", "regular"])
def test_samples_are_the_generators_graph_path_bit_for_bit(setup, strategy):
    gen, rt, obs = setup
    ref = _round(gen, gen.build_features(obs), strategy)
    out = _round(rt, rt.build_features(obs), strategy)
    for a, b in zip(ref, out):
        assert a.dtype == b.dtype == np.float32 and a.shape == b.shape
        assert np.array_equal(a.view(np.int32), b.view(np.int32))
    K = 1 if strategy == "regular" else 3
    assert np.isfinite(out[1]).all() and out[1].shape == (K, 3, gen.num_agents, gen.horizon, 4)


def test_known_frames_hold_the_anchor(setup):
    _, rt, obs = setup
    anchors, full = _round(rt, rt.build_features(obs), "pivot")
    assert np.array_equal(full[:, :, :, :30], np.broadcast_to(anchors[:, None], full[:, :, :, :30].shape))


def test_the_cache_file_gives_the_same_runtime_without_torch_in_memory(setup, cache):
    gen, rt, obs = setup
    files = list(cache.glob("*-runtime.npz"))
    assert len(files) == 1 and files[0].name == f"{runtime.runtime_key(gen.info)}-runtime.npz"
    opened = runtime.open_runtime()
    assert isinstance(opened, runtime.GraphRuntime) and opened is not rt
    a, b = _round(rt, rt.build_features(obs)), _round(opened, opened.build_features(obs))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_a_damaged_cache_file_falls_back_to_the_torch_generator(setup, cache, tmp_path, monkeypatch):
    gen, _, _ = setup
    monkeypatch.setattr(gd, "CACHE_DIR", tmp_path)
    (tmp_path / f"{runtime.runtime_key(gen.info)}-runtime.npz").write_bytes(b"not a zip file")
    assert runtime.open_runtime() is None
    assert isinstance(runtime.load_generator(), Generator)
    monkeypatch.setenv("COPLANNER_GRAPH", "0")
    monkeypatch.setattr(gd, "CACHE_DIR", cache)
    assert runtime.open_runtime() is None  # the torch path everywhere, as the Generator's


def test_a_tick_imports_no_torch(setup, cache):
    """A fresh process with the cache file plans a CoPlanner tick (w/ refine) on the runtime, torch never loaded,
    and chooses the plan the torch Generator's tick chooses."""
    gen, _, _ = setup
    code = (
        "import sys, json, numpy as np\n"
        "from core.planners import make_planner\n"
        "from core.scenario import load_scene\n"
        "from core.simulator import SimConfig, Simulation\n"
        "p = make_planner('coplanner-refine')\n"
        "sim = Simulation(load_scene('scenarios/merge.json'), p, SimConfig(mode='nr'))\n"
        "sim.step(); sim.step()\n"
        "rec = p._history[-1]\n"
        "print(json.dumps({'torch': 'torch' in sys.modules, 'kind': type(p.generator).__name__,\n"
        "                  'plan': rec.plan.tolist(), 'chosen': list(rec.chosen)}))\n"
    )
    env = dict(os.environ, XDG_CACHE_HOME=str(cache.parents[1]))
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    import json

    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["torch"] is False and out["kind"] == "GraphRuntime"
    from core.simulator import SimConfig, Simulation

    planner = CoPlanner(CoPlannerConfig(refine=True), gen)
    sim = Simulation(load_scene(ROOT / "scenarios" / "merge.json"), planner, SimConfig(mode="nr"))
    sim.step()
    sim.step()
    rec = planner._history[-1]
    assert list(rec.chosen) == out["chosen"] and np.array_equal(rec.plan, np.array(out["plan"]))


def test_what_the_runtime_declines_runs_on_torch(setup):
    gen, rt, _ = setup
    cfg = CoPlannerConfig()
    assert rt.serves(cfg.sampling)
    for knobs in ({"guidance": 1.0}, {"continuity": True}, {"steps": 7}):
        c = replace(cfg, **knobs)
        assert not rt.serves(c.sampling)
        assert CoPlanner(c, rt)._sampler() is rt.torch() is not None
        assert CoPlanner(c, gen)._sampler() is gen
    assert CoPlanner(cfg, gen)._sampler() is rt  # the torch Generator's own runtime
    with pytest.raises(ValueError, match="guidance"):
        rt.sample_full(None, None, 3, 30, guidance=object())


def test_changed_weights_rebuild_the_runtime_and_do_not_write_it(setup, cache, tmp_path, monkeypatch):
    gen, rt, obs = setup
    monkeypatch.setattr(gd, "CACHE_DIR", tmp_path)
    other = Generator.load()
    with torch.no_grad():
        other.full.final.linear.bias.add_(0.01)
    fresh = other.runtime()
    assert fresh is not None and fresh is not rt and not list(tmp_path.glob("*-runtime.npz"))
    a, b = _round(rt, rt.build_features(obs)), _round(fresh, fresh.build_features(obs))
    assert np.array_equal(a[0], b[0]) and not np.array_equal(a[1], b[1])  # G_full changed only
    ref = _round(other, other.build_features(obs))
    assert np.array_equal(ref[1], b[1])


def test_non_finite_model_output_raises(setup, monkeypatch):
    _, rt, obs = setup
    net = rt.models["G_shared"].net

    class Broken:
        def run(self, names, feed):
            out, total = net.run(names, feed)
            out = out.copy()
            out[0, 0, 5, 1] = np.nan
            return out, np.float32(np.nan)

    monkeypatch.setattr(rt.models["G_shared"], "net", Broken())
    ctx = rt.encode(rt.build_features(obs))
    with pytest.raises(NonFiniteOutputError, match="shared: 1 of"):
        rt.sample_shared(ctx, 3, 30, 10, generator=Noise(0))
