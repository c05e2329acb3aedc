"""Errors that are the user's to fix: printed as one line, exit code 2, never a traceback."""

from __future__ import annotations

from core.errors import CheckpointError, ConfigError, OutputError
from core.importers import ImporterError
from core.scenario import ScenarioError


class UserError(Exception):
    """A bad argument, path or knob value; str(err) is one line naming the culprit."""


def user_error_types() -> tuple[type[BaseException], ...]:
    """The errors that are a user's mistake: one line on stderr, exit 2 (coplanner_viz.__main__)."""
    return (UserError, ScenarioError, ImporterError, ConfigError, CheckpointError, OutputError)
