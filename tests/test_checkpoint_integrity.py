"""Damaged checkpoints fail at load naming the file and key; a non-finite model output brakes."""

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from core.checkpoint_integrity import checkpoint_digest
from core.errors import CheckpointError
from core.generator import Generator

SHIPPED = Path(__file__).resolve().parents[1] / "core" / "checkpoints"
NAMES = ("G_shared", "G_full")

pytestmark = pytest.mark.skipif(not (SHIPPED / "G_full.safetensors").exists(), reason="no shipped checkpoint")


@pytest.fixture()
def ckpt(tmp_path):
    folder = tmp_path / "ckpt"
    folder.mkdir()
    for name in (*[f"{n}.safetensors" for n in NAMES], "config.json"):
        shutil.copy(SHIPPED / name, folder / name)
    return folder


def _config(folder):
    return json.loads((folder / "config.json").read_text())


def _set_config(folder, cfg):
    (folder / "config.json").write_text(json.dumps(cfg))


def _rewrite(folder, name, tensors=None, meta_config=None):
    """Rewrite a tensor file (new weights or metadata) and record its new digest, so only what changed is wrong."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    from core.checkpoint_integrity import add_digests

    file = folder / f"{name}.safetensors"
    with safe_open(str(file), "pt") as f:
        meta = f.metadata()
        state = {k: f.get_tensor(k) for k in f.keys()}
    state = tensors(state) if tensors else state
    if meta_config:
        meta = dict(meta, config=json.dumps(meta_config(json.loads(meta["config"]))))
    save_file(state, str(file), metadata=meta)
    _set_config(folder, add_digests(_config(folder), folder, NAMES))


def _load_error(folder) -> str:
    with pytest.raises(CheckpointError) as err:
        Generator.load(folder)
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def test_shipped_config_records_the_digests_and_loads(ckpt):
    from core.checkpoint_integrity import file_sha256

    digests = _config(SHIPPED)["sha256"]
    assert digests == {f"{n}.safetensors": file_sha256(SHIPPED / f"{n}.safetensors") for n in NAMES}
    assert Generator.load(ckpt).full.cfg.heads == 4


SHIPPED_DIGEST = "628ab51157b0"  # the shipped generator's weights (docs/results name them by it); a new one changes it


def test_checkpoint_digest_names_the_weights_without_torch(ckpt):
    """sha256 over G_shared then G_full, 12 hex digits: the folder or a file in it, wherever it was copied."""
    by_hand = hashlib.sha256(b"".join((SHIPPED / f"{n}.safetensors").read_bytes() for n in NAMES)).hexdigest()[:12]
    assert checkpoint_digest() == checkpoint_digest(SHIPPED) == by_hand == SHIPPED_DIGEST
    assert checkpoint_digest(ckpt) == checkpoint_digest(ckpt / "G_full.safetensors") == SHIPPED_DIGEST
    code = "import sys; from coplanner_viz import provenance; print(provenance.checkpoint_digest(), 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=SHIPPED.parents[1], capture_output=True, text=True)
    assert out.stdout.split() == [SHIPPED_DIGEST, "False"], out.stderr[-300:]
    (ckpt / "G_shared.safetensors").unlink()
    with pytest.raises(CheckpointError, match="G_shared.safetensors: checkpoint file not found"):
        checkpoint_digest(ckpt)


def test_a_flipped_byte_is_a_digest_mismatch_naming_the_file(ckpt):
    file = ckpt / "G_full.safetensors"
    data = bytearray(file.read_bytes())
    data[-100] ^= 0x01  # inside the last tensor's bytes: safetensors would load it
    file.write_bytes(bytes(data))
    msg = _load_error(ckpt)
    assert msg.startswith(f"{file}: sha256 ") and "differs from" in msg and "config.json" in msg


def test_a_file_without_a_digest_is_refused(ckpt):
    cfg = _config(ckpt)
    del cfg["sha256"]["G_shared.safetensors"]
    _set_config(ckpt, cfg)
    assert "sha256.G_shared.safetensors: missing" in _load_error(ckpt)


def test_non_finite_weights_are_refused(ckpt):
    def poison(state):
        key = sorted(state)[3]
        state[key] = state[key].clone()
        state[key].view(-1)[0] = float("nan")
        return state

    _rewrite(ckpt, "G_shared", tensors=poison)
    msg = _load_error(ckpt)
    assert msg.startswith(f"{ckpt / 'G_shared.safetensors'}: tensor ") and "1 of " in msg and "NaN or infinite" in msg


@pytest.mark.parametrize(
    "schedule,expected",
    [
        ({"beta_0": "0.1"}, "schedule.beta_0: expected float, got '0.1'"),
        ({"beta_1": None}, "schedule.beta_1: expected float, got None"),
        ({"t_min": -1.0}, "schedule.t_min: -1.0 is outside [0.0, 0.5]"),
        ({"beta_0": 5.0, "beta_1": 1.0}, "schedule.beta_1: must be larger than beta_0"),
        ({"warp": 1}, "schedule.warp: unknown key"),
        ([1, 2], "schedule: expected an object, got list"),
    ],
)
def test_bad_schedule_entries_name_the_key(ckpt, schedule, expected):
    cfg = _config(ckpt)
    cfg["schedule"] = schedule if isinstance(schedule, list) else dict(cfg["schedule"], **schedule)
    _set_config(ckpt, cfg)
    msg = _load_error(ckpt)
    assert msg.startswith(f"{ckpt / 'config.json'}: ") and expected in msg


@pytest.mark.parametrize(
    "change,expected",
    [
        ({"heads": 8}, "metadata config.heads: 8 differs from config.json models.G_full.heads = 4"),
        ({"heads": 3}, "metadata config.heads: 3 does not divide d_model 128"),
        ({"heads": "4"}, "metadata config.heads: expected int, got '4'"),
        ({"horizon": -5}, "metadata config.horizon: -5 is outside [1, 1000]"),
    ],
)
def test_bad_model_metadata_names_the_key(ckpt, change, expected):
    _rewrite(ckpt, "G_full", meta_config=lambda c: dict(c, **change))
    msg = _load_error(ckpt)
    assert msg.startswith(f"{ckpt / 'G_full.safetensors'}: ") and expected in msg


def test_export_writes_digests_that_load_checks(ckpt, tmp_path):
    from core.train import export_checkpoint

    gen = Generator.load(ckpt)
    out = tmp_path / "export"
    export_checkpoint(out, {"G_shared": gen.shared, "G_full": gen.full}, {"note": "test"})
    assert sorted(_config(out)["sha256"]) == ["G_full.safetensors", "G_shared.safetensors"]
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*"))
    Generator.load(out)
    (out / "G_shared.safetensors").write_bytes((ckpt / "G_full.safetensors").read_bytes())  # swapped files
    assert "G_shared.safetensors: sha256" in _load_error(out)


def test_one_non_finite_element_of_one_model_output_brakes(monkeypatch):
    """An element the sampler would overwrite or that sits in a padded slot vanished from the final sample:
    the tick planned on a failed model with no brake. Every model output is checked now."""
    from core.coplanner import CoPlanner, CoPlannerConfig
    from core.simulator import SimConfig, Simulation
    from tests.scene_builders import straight_road_scene

    gen = Generator.load()
    calls = {"n": 0}
    original = gen.shared.denoise

    def one_nan(*args, **kwargs):
        out = original(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 2:
            out = out.clone()
            out[-1, -1, -1, -1] = float("nan")  # last agent slot, last frame, of the second model output
        return out

    monkeypatch.setattr(gen.shared, "denoise", one_nan)
    scene = straight_road_scene(ego_speed=10.0, agents=(("lead", 40.0, 0.0, 8.0),))
    res = Simulation(scene, CoPlanner(CoPlannerConfig(), gen), SimConfig(ticks=3)).plan()
    assert res.emergency_brake
    assert "non-finite model output (shared: 1 of " in res.reason and "model output 2 are non-finite" in res.reason
    assert np.isfinite(res.trajectory).all()
    assert torch.isfinite(torch.as_tensor(res.trajectory)).all()
