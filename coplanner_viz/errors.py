"""Errors that are the user's to fix: printed as one line, exit code 2, never a traceback."""

from __future__ import annotations

from core.errors import CheckpointError, ConfigError, OutputError


class UserError(Exception):
    """A bad argument, path or knob value; str(err) is one line naming the culprit."""


def user_error_types() -> tuple[type[BaseException], ...]:
    """The errors that are a user's mistake: one line on stderr, exit 2 (coplanner_viz.__main__). Called on
    the error path only (``except user_error_types()``), so their modules load with the command that needs them."""
    from core.importers import ImporterError  # lazy: cli (core.importers is ~1 s of every start-up otherwise)
    from core.scenario import ScenarioError  # lazy: cli (the error path only)

    return (UserError, ScenarioError, ImporterError, ConfigError, CheckpointError, OutputError)
