"""Errors that are the user's to fix: printed as one line, exit code 2, never a traceback."""

from __future__ import annotations


class UserError(Exception):
    """A bad argument, path or knob value; str(err) is one line naming the culprit."""


def user_error_types() -> tuple[type[BaseException], ...]:
    from core.scenario import ScenarioError

    types: list[type[BaseException]] = [UserError, ScenarioError]
    try:
        from core.importers import ImporterError

        types.append(ImporterError)
    except ImportError:
        pass
    try:
        from core.errors import CheckpointError, ConfigError, OutputError

        types += [ConfigError, CheckpointError, OutputError]
    except ImportError:
        pass
    return tuple(types)
