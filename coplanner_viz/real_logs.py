"""Real logs as benchmark items: ``--split real`` (every fixture under ../shared/data) and ``--scenes GLOB``.

``--split real`` finds every AV2 log folder (``annotations.feather`` or ``scenario_*.parquet``) and every
ScenarioNet ``.pkl`` under the data folder, imports each on the fly and caches the scenario JSON under
``runs/real-logs/``; a cached file is reused while the source files and the importer code are unchanged
(both are in its name). A file that cannot be imported is reported in one line and left out.
``--scenes 'DIR/*.json'`` takes the user's own imported logs as they are.
"""

from __future__ import annotations

import glob
import hashlib
from pathlib import Path

from core.importers import ImporterError, import_av2, import_scenarionet
from core.scenario import save_scene

from .errors import UserError

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"  # the shared real-data folder (see its NOTICE.md)
CACHE = Path("runs") / "real-logs"


def find_sources(root: Path = DATA) -> list[tuple[str, Path]]:
    """(importer, path) of every real log under root, sorted by path."""
    found = []
    for ann in root.rglob("annotations.feather"):
        found.append(("av2", ann.parent))
    for parquet in root.rglob("scenario_*.parquet"):
        found.append(("av2", parquet.parent))
    for pkl in root.rglob("*.pkl"):
        found.append(("scenarionet", pkl))
    return sorted(set(found), key=lambda s: str(s[1]))


def _digest(kind: str, path: Path) -> str:
    """Source files (names, sizes, mtimes) and the importer code: what a cached import depends on."""
    h = hashlib.sha1(kind.encode())
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for p in files:
        st = p.stat()
        h.update(f"{p.relative_to(path.parent)}:{st.st_size}:{st.st_mtime_ns}".encode())
    for code in sorted((REPO / "core" / "importers").glob("*.py")):
        h.update(code.read_bytes())
    return h.hexdigest()[:12]


def real_items(root: Path = DATA, cache: Path = CACHE) -> list[str]:
    """Scenario JSON paths of every importable real log under root (imported once, then cached)."""
    if not root.is_dir():
        raise UserError(f"--split real: no real-data folder at {root} (see ../shared/data/NOTICE.md)")
    cache.mkdir(parents=True, exist_ok=True)
    items = []
    for kind, path in find_sources(root):
        stem = path.stem if kind == "scenarionet" else path.name
        out = cache / f"{stem}-{_digest(kind, path)}.json"
        if not out.exists():
            try:
                scene = (import_av2 if kind == "av2" else import_scenarionet)(path)
            except ImporterError as err:
                print(f"real: skipped {err}")
                continue
            save_scene(scene, out)
        items.append(str(out))
    if not items:
        raise UserError(f"--split real: no importable log under {root}")
    return items


def scene_items(pattern: str) -> list[str]:
    """Scenario files matching a glob (the user's own imported logs)."""
    items = sorted(p for p in glob.glob(pattern, recursive=True) if p.endswith(".json"))
    if not items:
        raise UserError(f"--scenes: no .json scenario matches {pattern!r}")
    return items
