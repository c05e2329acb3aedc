"""Where the generator runs: ``cpu`` (the default) or ``cuda``; one clear error where CUDA is not there."""

from __future__ import annotations

import torch

from .errors import ConfigError


def resolve_device(name: str | None):
    """``torch.device`` for "cpu", "cuda" or "cuda:N"; ConfigError (one line) for anything else or a missing GPU."""
    name = name or "cpu"
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        device = None
    if device is None or device.type not in ("cpu", "cuda"):
        raise ConfigError(f"device: unknown device {name!r} (allowed: cpu, cuda, cuda:N)")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device: {name!r} requested, but CUDA is not available here (torch {torch.__version__})")
    return device
