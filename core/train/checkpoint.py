"""Training state (resumable) and the exported generator checkpoint, as safetensors."""

from __future__ import annotations

import json
import subprocess
from dataclasses import asdict
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from ..atomic import atomic_path, atomic_write
from ..checkpoint_integrity import add_digests
from ..diffusion import VPSchedule
from .config import REPO

# ----------------------------------------------------------------------------- checkpoints


def git_commit() -> str:
    """HEAD, with "+dirty" when tracked files differ from it (the run's code is then not exactly HEAD's)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=5)
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except Exception:  # noqa: BLE001
        return "unknown"
    commit = head.stdout.strip() or "unknown"
    return commit + ("+dirty" if status.stdout.strip() else "")


def save_train_state(path: Path, models, emas, opts, step: int, elapsed: float, meta: dict):
    tensors = {}
    for name in models:
        for k, v in models[name].state_dict().items():
            tensors[f"{name}.model.{k}"] = v.detach().cpu().contiguous()
        for k, v in emas[name].state_dict().items():
            tensors[f"{name}.ema.{k}"] = v.detach().cpu().contiguous()
        st = opts[name].state_dict()
        for pid, s in st["state"].items():
            for k, v in s.items():
                tensors[f"{name}.opt.{pid}.{k}"] = (
                    torch.as_tensor(v).detach().cpu().contiguous().reshape(-1)
                    if k == "step"
                    else v.detach().cpu().contiguous()
                )
    info = dict(meta, step=step, elapsed_s=elapsed)

    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"info": json.dumps(info)})


def load_train_state(path: Path, models, emas, opts) -> tuple[int, float]:
    with safe_open(str(path), "pt") as f:
        info = json.loads(f.metadata()["info"])
        keys = set(f.keys())
        for name in models:
            for which, mod in (("model", models[name]), ("ema", emas[name])):
                sd = {k: f.get_tensor(f"{name}.{which}.{k}") for k in mod.state_dict()}
                mod.load_state_dict(sd)
            st = opts[name].state_dict()
            for pid in range(len(st["param_groups"][0]["params"])):
                prefix = f"{name}.opt.{pid}."
                sub = {k[len(prefix) :]: f.get_tensor(k) for k in keys if k.startswith(prefix)}
                if sub:
                    sub["step"] = sub["step"].reshape(())
                    st["state"][pid] = sub
            opts[name].load_state_dict(st)
    return int(info["step"]), float(info["elapsed_s"])


def export_checkpoint(out_dir: Path, emas: dict, meta: dict):
    """Shipped files: <name>.safetensors (EMA weights) per model + config.json."""
    for name, ema in emas.items():
        sd = {k: v.detach().cpu().contiguous() for k, v in ema.state_dict().items()}
        with atomic_path(out_dir / f"{name}.safetensors") as tmp:
            save_file(sd, str(tmp), metadata={"model": name, "config": json.dumps(asdict(ema.cfg))})
    cfg = dict(meta, models={n: asdict(e.cfg) for n, e in emas.items()}, schedule=asdict(VPSchedule()))
    cfg = add_digests(cfg, out_dir, emas)  # sha256 per tensor file, checked by Generator.load
    atomic_write(out_dir / "config.json", json.dumps(cfg, indent=2))
