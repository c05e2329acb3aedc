"""Commands ``import`` (real logs -> scenario JSON), ``train`` and ``evaluate-model`` (the generator)."""

from __future__ import annotations

import argparse
import ast
import importlib
import time
from pathlib import Path

from core.importers import import_av2, import_scenarionet
from core.importers.scenarionet import ScenarioNetConfig
from core.scenario import save_scene

from .errors import UserError
from .progress import StageProgress

# import sources: the module whose docstring is the source's --help, and a one-line summary
SOURCES = {
    "av2": ("core/importers/av2.py", "Argoverse 2 sensor log or motion-forecasting folder"),
    "scenarionet": ("core/importers/scenarionet.py", "ScenarioNet scenario pickle (.pkl)"),
}


def _docstring(path: str) -> str:
    """A module's docstring, read without importing it (the importers pull in pandas / pyarrow)."""
    try:
        return ast.get_docstring(ast.parse((Path(__file__).resolve().parents[1] / path).read_text())) or ""
    except (OSError, SyntaxError):
        return ""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "import",
        help="convert a real driving log into a scenario .json",
        description="Convert a real driving log into a scenario .json. `import SOURCE --help` describes a source.",
    )
    sources = p.add_subparsers(dest="source", metavar="SOURCE", required=True)
    for source, (module, what) in SOURCES.items():
        q = sources.add_parser(
            source,
            help=what,
            description=_docstring(module),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        q.add_argument("path", help="input folder or file")
        q.add_argument("-o", "--output", required=True, help="output scenario .json (written atomically)")
        if source == "scenarionet":
            q.add_argument(
                "--max-memory",
                type=float,
                default=2.0,
                metavar="GIB",
                help="unpickling never allocates more than this (nor 64x the file size); default 2 GiB",
            )
        q.set_defaults(func=cmd_import)

    # train / evaluate-model keep their options in their own modules (coplanner_viz.cli_train, cli_evaluate); they are
    # parsed there so that `--help` here does not import torch.
    for name, module, text in (
        ("train", "coplanner_viz.cli_train", "generate procedural training data and train G_shared and G_full"),
        (
            "evaluate-model",
            "coplanner_viz.cli_evaluate",
            "model report: minADE/minFDE, collisions, off-road, mode coverage",
        ),
    ):
        q = sub.add_parser(name, help=text, add_help=False)
        q.add_argument("rest", nargs=argparse.REMAINDER)
        q.set_defaults(func=_delegate(name, module))


def _delegate(name: str, module_name: str):
    def run(args: argparse.Namespace) -> int:
        module = importlib.import_module(module_name)
        parser = argparse.ArgumentParser(prog=f"python -m coplanner_viz {name}")
        adder = getattr(module, "add_train_args" if name == "train" else "add_evaluate_args")
        runner = getattr(module, "run_train" if name == "train" else "run_evaluate")
        adder(parser)
        runner(parser.parse_args(args.rest))  # returns its summary dict; failures raise
        return 0

    return run


def cmd_import(args: argparse.Namespace) -> int:
    if not args.output.endswith(".json"):
        raise UserError(f"--output: {args.output!r} must end in .json")
    if args.source == "scenarionet" and not args.max_memory > 0:
        raise UserError(f"--max-memory: {args.max_memory} must be a positive number of GiB")
    t0 = time.perf_counter()
    with StageProgress(True, f"import {args.source}", ("read the log", "write the scenario")) as bar:  # a terminal only
        bar.stage("read the log")
        if args.source == "scenarionet":
            scene = import_scenarionet(args.path, ScenarioNetConfig(max_memory=int(args.max_memory * (1 << 30))))
        else:
            scene = import_av2(args.path)
        bar.stage("write the scenario")
        save_scene(scene, args.output)
    print(
        f"imported {scene.name}: {scene.num_frames} frames, {len(scene.agents)} agents, {len(scene.map.lanes)} lanes "
        f"-> {args.output} ({time.perf_counter() - t0:.2f} s)"
    )
    print(import_report(scene.metadata))
    return 0


def import_report(meta: dict) -> str:
    """The short report ``import`` prints: what was assumed for missing pieces, then the warnings."""
    lines = [f"  assumed {k}: {v}" for k, v in meta.get("assumed", {}).items()]
    warns = meta.get("import_warnings", [])
    lines += [f"  warning (frame {w['frame']}): {w['text']}" for w in warns]
    if not warns:
        lines.append("  no warnings: the logged drive stays on the drivable area and its route, no overlaps")
    return "\n".join(lines)
