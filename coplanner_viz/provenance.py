"""What produced a benchmark table: the command that regenerates it and the generator weights it used.

A table's rows must come from one command and one set of weights; ``--reuse`` of episodes that another
generator produced is refused (rows are never copied in from older runs).
"""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

from core.checkpoint_integrity import checkpoint_digest
from core.planners import MODEL_PLANNERS

from .errors import UserError


def command_line(argv: list[str] | None = None) -> str:
    """The CLI call as one shell line (``python -m coplanner_viz benchmark ...``)."""
    return shlex.join(["python", "-m", "coplanner_viz", *(sys.argv[1:] if argv is None else argv)])


def column_digests(columns: list[tuple[str, str, dict]]) -> dict[str, str]:
    """{label: generator checkpoint digest} of the model-based columns (label, planner, knobs)."""
    memo: dict = {}
    out = {}
    for label, planner, knobs in columns:
        if planner in MODEL_PLANNERS:
            ck = knobs.get("checkpoint")
            if ck not in memo:
                memo[ck] = checkpoint_digest(ck)
            out[label] = memo[ck]
    return out


def check_reuse(folders: list[Path], digests: set[str]) -> None:
    """Refuse a --reuse folder whose model-based episodes were run with generator weights other than this
    benchmark's (``digests``); the message names both. Folders without model episodes always pass."""
    if not digests:
        return
    for folder in folders:
        theirs = set()
        for file in (folder / "episodes").glob("*.json"):
            try:
                r = json.loads(file.read_text())
            except ValueError:
                continue
            if r.get("base_planner") in MODEL_PLANNERS and r.get("weights"):
                theirs.add(r["weights"])
        other = theirs - digests
        if other:
            raise UserError(
                f"--reuse {folder}: its episodes came from generator checkpoint {', '.join(sorted(other))}, "
                f"this benchmark uses {', '.join(sorted(digests))}; re-run them instead of mixing generators"
            )
