"""Error types shared across core."""

from __future__ import annotations


class ConfigError(ValueError):
    """A knob outside its valid range; str(err) names the knob and the range."""


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, corrupt or does not match the model code; the message names the file."""


class OutputError(OSError):
    """An output path cannot be written (a folder, read-only, disk full); the message names the path."""


class NonFiniteOutputError(RuntimeError):
    """The generator produced NaN or infinite values (the planner emergency-brakes on this)."""
