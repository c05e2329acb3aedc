"""Layering: ``core`` never imports rerun, viser or coplanner_viz (the viz subscribes to core, not the reverse)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FORBIDDEN = ("rerun", "viser", "coplanner_viz")


def _core_modules() -> list[str]:
    mods = []
    for p in sorted((REPO / "core").rglob("*.py")):
        rel = p.relative_to(REPO).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods.append(".".join(parts))
    return mods


def test_importing_every_core_module_loads_no_viz_package():
    mods = _core_modules()
    assert "core.simulator" in mods and "core.records" in mods
    code = (
        "import importlib, sys, json\n"
        f"for m in {mods!r}:\n"
        "    try:\n"
        "        importlib.import_module(m)\n"
        "    except Exception as err:  # a module failing for other reasons is not this test's business\n"
        "        print('skip', m, type(err).__name__, file=sys.stderr)\n"
        f"print(json.dumps(sorted(n for n in sys.modules if n.split('.')[0] in {FORBIDDEN!r})))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]", f"core pulled in: {res.stdout.strip()}"


def test_core_sources_do_not_mention_viz_imports():
    pattern = re.compile(rf"^\s*(from|import)\s+({'|'.join(FORBIDDEN)})\b", re.M)
    offenders = [str(p.relative_to(REPO)) for p in (REPO / "core").rglob("*.py") if pattern.search(p.read_text())]
    assert offenders == []
