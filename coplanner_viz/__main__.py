"""Command line: ``python -m coplanner_viz [COMMAND] ...``.

``python -m coplanner_viz SCENARIO.json`` (no command) runs the visual debugger on a scenario.
Every command module exposes ``add_parser(subparsers)``; its parser sets ``func(args) -> int``.
User mistakes raise ``UserError`` (or ScenarioError/ImporterError): one line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import user_error_types
from .startup import paused_gc

# command name -> module that defines it
COMMANDS = {
    "run": "coplanner_viz.app",
    "open": "coplanner_viz.app",
    "inspect": "coplanner_viz.app",
    "simulate": "coplanner_viz.cli_sim",
    "benchmark": "coplanner_viz.benchmark",
    "import": "coplanner_viz.cli_data",
    "train": "coplanner_viz.cli_data",
    "evaluate-model": "coplanner_viz.cli_data",
}


# commands whose options are parsed by their own module (coplanner_viz.cli_train, cli_evaluate)
DELEGATED = ("train", "evaluate-model")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The full parser, or with a known ``command`` only that command's (its module alone is imported: the
    debugger's rerun import is ~0.5 s of a ``simulate`` start-up otherwise)."""
    parser = argparse.ArgumentParser(
        prog="python -m coplanner_viz",
        description="CoPlanner with a visual debugger. Without a command, SCENARIO.json runs the debugger (same as 'run').",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    seen = set()
    for module_name in [COMMANDS[command]] if command in COMMANDS else dict.fromkeys(COMMANDS.values()):
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name == module_name:
                continue  # a command module not present in this build
            raise
        if module_name not in seen:
            module.add_parser(sub)
            seen.add(module_name)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] not in COMMANDS and not argv[0].startswith("-"):
        argv = ["run", *argv]  # python -m coplanner_viz scenarios/merge.json
    with paused_gc():  # the command module's imports (simulate's: numba, shapely, the metrics)
        parser = build_parser(argv[0] if argv else None)
    if argv and argv[0] in DELEGATED:  # their options are parsed by their own module (argparse's
        args = parser.parse_args(argv[:1])  # REMAINDER drops a leading --option in a subparser)
        args.rest = argv[1:]
    else:
        args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except user_error_types() as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
