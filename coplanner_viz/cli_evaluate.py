"""Command ``evaluate-model``: the generator model report's options and run (core.evaluate does the work)."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import torch

from core.atomic import atomic_write
from core.coplanner_config import KNOBS
from core.datatypes import DT
from core.errors import ConfigError
from core.evaluate import EVAL_FRAMES, REPO, evaluate, evaluation_items, markdown, parse_families
from core.families.outcomes import VOTES
from core.generator import Generator
from core.plausibility import GUIDANCE_MAX, Guidance
from core.sampler import SAMPLERS

from .cli_knobs import one_blas_thread

TB = KNOBS["tb"]


def add_evaluate_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the shipped one)")
    parser.add_argument("--split", default="val")
    parser.add_argument(
        "--scenes",
        type=int,
        default=400,
        help="scenes of the split, families interleaved (default 400 = 50 per family: seeds beyond the 13 per family "
        "of the closed-loop val benchmark are still held out from training, and 13 scenes are too few for a stable r)",
    )
    parser.add_argument(
        "--families",
        default=None,
        metavar="A,B",
        help="only these families (comma-separated); --scenes then counts their scenes, seeds in split order "
        "(e.g. --families unprotected_left --scenes 250: its deciding car is within the feature radius in ~1 of "
        "5 scenes at the start frame)",
    )
    parser.add_argument("--samples", type=int, default=64, help="full samples per scene and strategy")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument(
        "--sampler",
        choices=tuple(SAMPLERS),
        default="dpmpp_2m",
        help="the solver: DPM-Solver++(2M) (the planner's) or the ancestral sampler of Algorithm 1",
    )
    parser.add_argument(
        "--tb",
        type=float,
        default=TB.default,
        help=f"branching time t_b of the two-stage pipeline, {TB.range} (default: {TB.default:g})",
    )
    parser.add_argument("--no-two-stage", action="store_true")
    parser.add_argument(
        "--frame",
        choices=EVAL_FRAMES,
        default="start",
        help="evaluate at each scene's start frame, or 0.5 s before its first decision (the deciding agent is "
        "nearer, the outcome still unobservable)",
    )
    parser.add_argument(
        "--guidance",
        type=float,
        default=0.0,
        metavar="STRENGTH",
        help="collision guidance of the solver's x0 estimates at this strength (core.plausibility.Guidance; "
        "1 = its default; 0 = off, the default)",
    )
    parser.add_argument(
        "--outcome-vote",
        choices=VOTES,
        default="peak",
        help="how a sample's outcome is read: at the frame where the two outcomes are furthest apart (peak, "
        "robust to a hidden decision time) or the median over frames (the reports before 2026-12-18)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1; 0 = torch's default)")
    parser.add_argument(
        "--out",
        type=Path,
        default=REPO / "runs" / "model_report.json",
        help="report file (.json is added when missing); the markdown table goes beside it as .md",
    )
    return parser


def run_evaluate(args: argparse.Namespace) -> dict:
    if not 0.0 <= args.guidance <= GUIDANCE_MAX:  # before the model loads: bad input fails at once
        raise ConfigError(f"--guidance: {args.guidance:g} is outside its valid range 0..{GUIDANCE_MAX:g} (0 = off)")
    TB.check(args.tb)  # the planners' t_b knob and range
    one_blas_thread()
    if args.threads:
        torch.set_num_threads(args.threads)
    families = parse_families(args.families)
    gen = Generator.load(args.checkpoint, sampler=args.sampler)
    items = evaluation_items(args.split, args.scenes, families)
    t0 = time.time()
    guidance = Guidance(strength=args.guidance) if args.guidance > 0 else None
    report = evaluate(
        gen, items, args.samples, args.steps, int(round(args.tb / DT)), not args.no_two_stage, args.seed, where=args.frame,
        guidance=guidance, vote=args.outcome_vote,
    )  # fmt: skip
    report.update(
        split=args.split, frame=args.frame, outcome_vote=args.outcome_vote, scenes=len(items),
        sampler=args.sampler, steps=args.steps,
        families=list(families) if families else None,
        checkpoint=str(args.checkpoint or "shipped"),
        guidance=asdict(guidance) if guidance is not None else None,
        checkpoint_info={k: gen.info.get(k) for k in ("steps", "train_time_min", "git_commit", "seed")},
        eval_time_s=round(time.time() - t0, 1),
    )  # fmt: skip
    text = markdown(report)
    print(text)
    out = args.out if args.out.suffix == ".json" else args.out.with_name(args.out.name + ".json")
    atomic_write(out, json.dumps(report, indent=2))  # creates the folder; a path problem is one OutputError line
    atomic_write(out.with_suffix(".md"), text + "\n")
    print(f"\nwrote {out} and {out.with_suffix('.md').name}")
    return report


def main(argv: list[str] | None = None) -> dict:
    return run_evaluate(
        add_evaluate_args(argparse.ArgumentParser(description="generator model report")).parse_args(argv)
    )


if __name__ == "__main__":
    main()
