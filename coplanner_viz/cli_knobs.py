"""The planner options every command shares, generated from the knob table (core.coplanner_config.KNOBS)
and the planner registry (core.planners), and the one thread policy.

A knob's option is absent from the parsed namespace unless given (argparse.SUPPRESS), so the planner's
own default applies and ``--help`` shows that default once. A given knob that none of the chosen
planners reads is an error that says so.
"""

from __future__ import annotations

import argparse
import os
import sys

from threadpoolctl import threadpool_limits

from core.coplanner_config import KNOBS
from core.knobs import Knob
from core.planners import DEFAULT_PLANNER, PLANNER_NAMES, PLANNERS, planner_spec

from .errors import UserError

SHORT = {"K": "-K", "N": "-N"}  # short aliases


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_planner_option(p: argparse.ArgumentParser, group=None) -> None:
    (group or p).add_argument(
        "--planner",
        default=DEFAULT_PLANNER,
        metavar="NAME",
        help=f"planner: {', '.join(PLANNER_NAMES)}",
    )


def add_knob_options(p: argparse.ArgumentParser) -> None:
    """Every knob as an option --name (defaults: the planner's, as CoPlannerConfig holds them)."""
    g = p.add_argument_group("planner knobs (CoPlanner and the diffusion baseline; defaults: CoPlannerConfig)")
    for k in KNOBS.values():
        names = [*([SHORT[k.name]] if k.name in SHORT else []), flag(k.name)]
        kw = dict(dest=k.name, default=argparse.SUPPRESS, help=_help(k))
        if k.kind is bool:
            g.add_argument(*names, action=argparse.BooleanOptionalAction, **kw)
        else:
            g.add_argument(*names, type=_parser(k), metavar=_metavar(k), **kw)


def add_threads_option(p: argparse.ArgumentParser, group=None) -> None:
    (group or p).add_argument(
        "--threads",
        type=_positive_int("--threads"),
        default=1,
        help="torch threads (the model is small, and more threads than free cores slow it down by an order "
        "of magnitude)",
    )


def apply_threads(threads: int) -> None:
    """The thread policy of every command: ``threads`` torch threads (1 unless --threads says otherwise), and
    numpy's and scipy's BLAS on one thread whatever ``threads`` says.

    Without importing torch (1.4 s of start-up a command that plans with IDM never needs): torch sizes
    its thread pool from OMP_NUM_THREADS when it loads, and one already loaded is set directly.

    A tick's BLAS products are small (the known-frame embedding, the LQR fits): on an idle machine a second
    OpenBLAS thread changed no tick (120 interleaved ticks of merge, w/ and w/o refine, within 0.2 %), but beside
    a busy process (a viewer, a second benchmark worker) its threads stalled a product for ~200 ms: `simulate
    --planner coplanner-refine` on nuScenes scene-0553 beside one busy core took 146-157 ms a tick (median) with
    two, 84-88 ms with one (idle: 88 and 87 ms; 2026-12-24). OpenBLAS reads its count when it loads:
    OPENBLAS_NUM_THREADS for one loaded later (scipy's), threadpoolctl for those loaded already."""
    os.environ["OMP_NUM_THREADS"] = str(int(threads))
    one_blas_thread()
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(int(threads))


def one_blas_thread() -> None:
    """numpy's and scipy's OpenBLAS on one thread (``apply_threads``), in this process and the workers it forks or
    spawns later."""
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    threadpool_limits(1, user_api="blas")


def knobs_from_args(args: argparse.Namespace, planners: list[str] | tuple[str, ...] | None = None) -> dict:
    """The knobs given on the command line, checked: each in its range, each used by one of the planners
    (default: args.planner). A planner name outside the registry is an error too."""
    planners = list(planners) if planners is not None else [args.planner]
    specs = [planner_spec(p) for p in planners]  # unknown name: ConfigError, one line
    given = {name: getattr(args, name) for name in KNOBS if hasattr(args, name)}
    for name, value in given.items():
        if not any(name in s.knobs for s in specs):
            users = ", ".join(n for n, s in PLANNERS.items() if name in s.knobs)
            who = f"planner {planners[0]} does not use it" if len(planners) == 1 else "no planner of --planners uses it"
            raise UserError(f"{flag(name)}: {who} (a knob of {users})")
        KNOBS[name].check(value)
    return given


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every command's help format: an option's default once, and none where it is unset (None, off)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "(default" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        return text + " (default: %(default)s)"


def _help(k: Knob) -> str:
    default = "unset" if k.default is None else k.default
    rng = "" if k.kind is bool or (k.kind is str and not k.choices) else f", {k.range}"
    return f"{k.help}{rng} (default: {default})".replace("%", "%%")


def _metavar(k: Knob) -> str:
    return "|".join(k.choices) if k.choices else {int: "INT", float: "X", str: "TEXT"}[k.kind]


def _parser(k: Knob):
    """argparse type: the knob's kind; a wrong kind is a one-line error (ranges are checked afterwards, with
    the same message CoPlannerConfig gives)."""

    def parse(text: str):
        if k.kind is str:
            return text
        try:
            return k.kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{k.name} must be {'an integer' if k.kind is int else 'a number'}, got {text!r}"
            ) from None

    return parse


def _positive_int(name: str):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if v < 1:
            raise argparse.ArgumentTypeError(f"{name} must be >= 1, got {v}")
        return v

    return parse
