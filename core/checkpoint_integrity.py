"""Checkpoint integrity: the tensor files' sha256 in config.json, finite weights, and schemas for config.json
and the safetensors metadata.

A damaged checkpoint must fail at load with its file and key named, not load and plan silently with
flipped or NaN weights, and not crash later (a bad schedule entry as a TypeError, a wrong ``heads`` as a
shape error at the first forward). ``Generator.load`` calls these; ``train.export_checkpoint`` writes the
digests with ``add_digests``. ``checkpoint_digest`` names a checkpoint's weights in results (torch-free).
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

from .errors import CheckpointError

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"  # the shipped generator
MODEL_NAMES = ("G_shared", "G_full")  # its tensor files: <name>.safetensors
DIGESTS_KEY = "sha256"  # config.json: {"sha256": {"G_shared.safetensors": "<hex>", ...}}

# field: (type, lo, hi) of the diffusion schedule in config.json (core.diffusion.VPSchedule)
SCHEDULE_SCHEMA = {
    "beta_0": (float, 0.0, 100.0),
    "beta_1": (float, 0.0, 1000.0),
    "t_min": (float, 0.0, 0.5),
    "sigma_data": (float, 1e-6, 100.0),
    "skip": (bool, None, None),
}
# field: (type, lo, hi) of a model config in the safetensors metadata (core.model.ModelConfig)
MODEL_SCHEMA = {
    "horizon": (int, 1, 1000),
    "conditional": (bool, None, None),
    "d_model": (int, 1, 8192),
    "heads": (int, 1, 1024),
    "encoder_layers": (int, 0, 256),
    "dit_blocks": (int, 1, 256),
    "mlp_ratio": (float, 0.0, 64.0),
    "derived_agent_features": (bool, None, None),
    "stop_line_features": (bool, None, None),
    "bottleneck_features": (bool, None, None),
    "features": (dict, None, None),
}
# model-config keys config.json also records; they must agree with the tensor file's metadata
SHAPE_KEYS = ("horizon", "conditional", "d_model", "heads", "encoder_layers", "dit_blocks", "mlp_ratio")


def checkpoint_digest(path: str | Path | None = None) -> str:
    """Short sha256 over a checkpoint folder's model files (which weights produced a result); torch-free, so
    provenance and benchmark records name the weights without loading them."""
    folder = Path(path) if path is not None else CHECKPOINT_DIR
    if folder.is_file():
        folder = folder.parent
    h = hashlib.sha256()
    for name in MODEL_NAMES:
        file = folder / f"{name}.safetensors"
        if not file.is_file():
            raise CheckpointError(f"{file}: checkpoint file not found")
        h.update(file.read_bytes())
    return h.hexdigest()[:12]


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def add_digests(cfg: dict, folder: Path, names) -> dict:
    """cfg with the sha256 of each ``<name>.safetensors`` in folder (written at export)."""
    return dict(cfg, **{DIGESTS_KEY: {f"{n}.safetensors": file_sha256(folder / f"{n}.safetensors") for n in names}})


def verify_digests(folder: Path, info: dict, names) -> None:
    """Each tensor file against the digest config.json records for it; a config.json without digests (a
    checkpoint exported before they were written) is not checked."""
    if DIGESTS_KEY not in info:
        return
    digests = info[DIGESTS_KEY]
    cfg_file = folder / "config.json"
    if not isinstance(digests, dict):
        raise CheckpointError(f"{cfg_file}: {DIGESTS_KEY}: expected an object of file name -> sha256")
    for name in names:
        key = f"{name}.safetensors"
        want = digests.get(key)
        if not isinstance(want, str):
            raise CheckpointError(f"{cfg_file}: {DIGESTS_KEY}.{key}: missing (config.json lists no digest for it)")
        file = folder / key
        if not file.is_file():
            raise CheckpointError(f"{file}: checkpoint file not found")
        have = file_sha256(file)
        if have != want.lower():
            raise CheckpointError(
                f"{file}: sha256 {have[:16]}... differs from {want[:16]}... in config.json (damaged or replaced)"
            )


def read_info(path: str | Path | None = None) -> tuple[Path, dict]:
    """(folder, its config.json) of a checkpoint (a folder, or a file in it; None: the shipped one), torch-free: the
    JSON and its schedule checked, the tensor files verified against their digests (CheckpointError naming the file)."""
    folder = Path(path) if path is not None else CHECKPOINT_DIR
    if folder.is_file():
        folder = folder.parent
    info: dict = {}
    cfg_file = folder / "config.json"
    if cfg_file.is_file():
        try:
            info = json.loads(cfg_file.read_text())
        except (ValueError, RecursionError) as err:
            raise CheckpointError(f"{cfg_file}: malformed JSON ({err})") from None
        if not isinstance(info, dict):
            raise CheckpointError(f"{cfg_file}: expected a JSON object, got {type(info).__name__}")
    if "schedule" in info:
        check_schedule(cfg_file, info["schedule"])
    verify_digests(folder, info, MODEL_NAMES)
    return folder, info


def check_finite(file: Path, state: dict) -> None:
    """Refuse NaN or infinite weights, naming the first tensor that holds one."""
    for key, tensor in state.items():  # tensor methods: this module stays torch-free
        if tensor.is_floating_point() and not bool(tensor.isfinite().all()):
            bad = int((~tensor.isfinite()).sum())
            raise CheckpointError(f"{file}: tensor {key}: {bad} of {tensor.numel()} weights are NaN or infinite")


def _check_fields(where: str, raw, schema: dict) -> None:
    if not isinstance(raw, dict):
        raise CheckpointError(f"{where}: expected an object, got {type(raw).__name__}")
    for key, value in raw.items():
        if key not in schema:
            continue  # keys of older or newer configs that this code does not read
        kind, lo, hi = schema[key]
        name = f"{where}.{key}"
        if kind is bool:
            ok = isinstance(value, bool)
        elif kind is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif kind is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        else:
            ok = isinstance(value, kind)
        if not ok:
            raise CheckpointError(f"{name}: expected {kind.__name__}, got {value!r}")
        if lo is not None and not lo <= value <= hi:
            raise CheckpointError(f"{name}: {value!r} is outside [{lo}, {hi}]")


def check_schedule(cfg_file: Path, raw) -> dict:
    """config.json's ``schedule`` as VPSchedule keyword arguments, or an error naming the key."""
    where = f"{cfg_file}: schedule"
    _check_fields(where, raw, SCHEDULE_SCHEMA)
    unknown = sorted(set(raw) - set(SCHEDULE_SCHEMA))
    if unknown:
        raise CheckpointError(f"{where}.{unknown[0]}: unknown key (allowed: {', '.join(SCHEDULE_SCHEMA)})")
    if raw.get("beta_1", 20.0) <= raw.get("beta_0", 0.1):
        raise CheckpointError(f"{where}.beta_1: must be larger than beta_0")
    if raw.get("t_min", 1e-3) <= 0:
        raise CheckpointError(f"{where}.t_min: must be > 0")
    return dict(raw)


def check_model_config(file: Path, name: str, raw, info: dict) -> None:
    """The metadata's model config against its schema and against config.json's ``models.<name>``."""
    where = f"{file}: metadata config"
    _check_fields(where, raw, MODEL_SCHEMA)
    d_model, heads = raw.get("d_model", 128), raw.get("heads", 4)
    if d_model % heads:
        raise CheckpointError(f"{where}.heads: {heads} does not divide d_model {d_model}")
    recorded = (info.get("models") or {}).get(name) if isinstance(info.get("models"), dict) else None
    if isinstance(recorded, dict):
        for key in SHAPE_KEYS:
            if key in recorded and key in raw and recorded[key] != raw[key]:
                raise CheckpointError(
                    f"{where}.{key}: {raw[key]!r} differs from config.json models.{name}.{key} = {recorded[key]!r}"
                )
