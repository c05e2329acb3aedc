"""Episodes as files: the whole spec of one closed-loop run, written by ``benchmark``, replayed by ``run``.

An episode names everything its result depends on, so replaying it gives the same CLS:

    {"format": "coplanner-episode/1",
     "source": {"split": "val", "family": "signalised_intersection", "seed": 1000007}   # procedural
               | {"file": "scenarios/merge.json", "sha1": "..."},                        # a scenario file
     "planner": "coplanner-refine", "mode": "nr", "ticks": null,
     "knobs": {every field of the planner's CoPlannerConfig, or {} for a rule-based planner},
     "weights": "<checkpoint digest>" | null, "score": 0.42}

``benchmark`` writes it under ``"episode"`` in each ``episodes/*.json``; ``run EPISODE.json`` (that
file, or a bare spec) and ``run --split val --scene FAMILY:SEED`` build the same run. After the run,
``first_failure`` names the first failing tick (at-fault collision, TTC breach or off-road), which
the recording's decision log and the viewer's time cursor point at.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

from core.coplanner_config import CoPlannerConfig
from core.planners import MODEL_PLANNERS, PLANNER_NAMES
from core.scenario import load_scene

from . import entities as E
from .errors import UserError

FORMAT = "coplanner-episode/1"
# config fields that describe the debugger's logging, not the plan
NOT_KNOBS = ("record_denoising",)
PROCEDURAL_SPLITS = ("train", "val", "test-hard", "hard")
REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class EpisodeSpec:
    """One closed-loop episode: scenario source, planner, mode, every knob, the weights' digest."""

    source: dict  # {"split", "family", "seed"} or {"file", "sha1"}
    planner: str
    mode: str = "nr"
    knobs: dict = field(default_factory=dict)  # the planner's whole config ({} for rule-based planners)
    ticks: int | None = None  # None: the whole log
    weights: str | None = None  # checkpoint digest of a model-based planner
    score: float | None = None  # the CLS the episode got when it was recorded

    @property
    def item(self) -> str:
        """The benchmark's name of the scene: "family:seed" or the file's path."""
        s = self.source
        return s["file"] if "file" in s else f"{s['family']}:{s['seed']}"

    @property
    def seed(self) -> int | None:
        return self.knobs.get("seed")

    def to_dict(self) -> dict:
        return {"format": FORMAT, **asdict(self)}

    def load_scene(self):
        """The episode's scene; a file whose digest changed since the episode is an error."""
        if "file" in self.source:
            path = _find_file(self.source["file"])
            want = self.source.get("sha1")
            if want and _sha1(path) != want:
                raise UserError(f"{path}: the scenario file changed since the episode was recorded (sha1 {want})")
            return load_scene(path)
        from core.families import FAMILIES, HARD_FAMILIES, generate_scene  # lazy: scipy (core.families)

        if self.source["family"] not in FAMILIES + HARD_FAMILIES:
            raise UserError(f"episode source: unknown family {self.source['family']!r}")
        return generate_scene(self.source["family"], int(self.source["seed"]))

    def planner_kwargs(self, record_denoising: bool = False) -> dict:
        """The knobs to rebuild the planner with (tuples restored from JSON lists)."""
        if self.planner not in MODEL_PLANNERS:
            return {}
        defaults = CoPlannerConfig()
        kw = {}
        for f in fields(CoPlannerConfig):
            if f.name in self.knobs:
                v = self.knobs[f.name]
                kw[f.name] = tuple(v) if isinstance(getattr(defaults, f.name), tuple) and v is not None else v
        return {**kw, "record_denoising": record_denoising}


def _sha1(path: Path) -> str:
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()[:16]


def _find_file(name: str) -> Path:
    """A scenario path as the benchmark saw it: relative to the working folder or to the repository."""
    for p in (Path(name), REPO / name):
        if p.is_file():
            return p
    raise UserError(f"episode source: scenario file {name!r} not found")


def source_of(item: str) -> dict:
    """A benchmark item ("family:seed" or a .json path) as an episode source; the split follows from the seed."""
    if item.endswith(".json"):
        path = _find_file(item).resolve()
        name = str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)  # portable inside the repo
        return {"file": name, "sha1": _sha1(path)}
    from core.families.splits import SEED_BASE  # lazy: scipy (core.families)

    family, seed = item.rsplit(":", 1)
    seed = int(seed)
    split = max((s for s, base in SEED_BASE.items() if seed >= base), key=SEED_BASE.get)
    return {"split": split, "family": family, "seed": seed}


def resolved_knobs(planner) -> dict:
    """Every knob of a built planner: the whole config of a CoPlanner-like one, {} otherwise."""
    cfg = getattr(planner, "cfg", None)
    if cfg is None or not is_dataclass(cfg):
        return {}
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items() if k not in NOT_KNOBS}


def spec_of(item: str, planner_name: str, mode: str, planner, weights: str | None, score: float | None, ticks=None):
    """The episode spec of one benchmark job (benchmark.run_job's hook)."""
    return EpisodeSpec(source_of(item), planner_name, mode, resolved_knobs(planner), ticks, weights, score)


def load_spec(path: str | Path) -> EpisodeSpec | None:
    """The spec in an episode file (a benchmark's ``episodes/*.json`` or a bare spec); None for any other JSON
    (e.g. a scenario). A broken episode is a UserError naming the file and field."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict):
        return None
    d = data.get("episode", data)
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        if "error" in data and "item" in data:
            raise UserError(f"{p}: this episode failed when it was recorded ({data['error']}); nothing to replay")
        return None
    for key in ("source", "planner"):
        if key not in d:
            raise UserError(f"{p}: field {key!r} missing from the episode")
    src = d["source"]
    if not isinstance(src, dict) or not ("file" in src or {"family", "seed"} <= set(src)):
        raise UserError(f"{p}: field 'source' must hold 'file' or 'family' and 'seed'")

    if d["planner"] not in PLANNER_NAMES:
        raise UserError(f"{p}: field 'planner': unknown planner {d['planner']!r}")
    if d.get("mode", "nr") not in ("nr", "r"):
        raise UserError(f"{p}: field 'mode' must be nr or r, got {d.get('mode')!r}")
    keys = {f.name for f in fields(EpisodeSpec)}
    return EpisodeSpec(**{k: v for k, v in d.items() if k in keys})


def spec_from_split(split: str, scene: str, planner: str, mode: str, knobs: dict, ticks=None) -> EpisodeSpec:
    """``run --split S --scene NAME``: a procedural split's FAMILY:SEED, or a scenario file of a folder split."""
    if split in PROCEDURAL_SPLITS:
        from core.families import FAMILIES, HARD_FAMILIES  # lazy: scipy (core.families)

        families = HARD_FAMILIES if split == "hard" else FAMILIES
        family, _, seed = scene.rpartition(":")
        if family not in families or not seed.isdigit():
            raise UserError(f"--scene: expected FAMILY:SEED of split {split} (families: {', '.join(families)})")
        source = {"split": split, "family": family, "seed": int(seed)}
        got = source_of(f"{family}:{seed}")["split"]
        if got != split:
            raise UserError(f"--scene {scene}: seed {seed} belongs to split {got}, not {split}")
    else:
        folder = REPO / "scenarios" if split == "curated" else Path(split)
        path = folder / (scene if scene.endswith(".json") else f"{scene}.json")
        if not path.is_file():
            raise UserError(f"--scene: no scenario {path}")
        source = source_of(str(path))
    return EpisodeSpec(source, planner, mode, dict(knobs), ticks)


# ------------------------------------------------------------------ the first failure of a run
@dataclass(frozen=True)
class Failure:
    tick: int  # the simulation frame of the failure (frame t is the state after t ticks)
    metric: str
    text: str  # e.g. "at-fault collision with cross_E0 (front-on)"


def first_failure(result: Any) -> Failure | None:
    """The earliest of: at-fault collision, TTC within bound, drivable-area violation (core.metrics details)."""
    if result is None:
        return None
    d = getattr(result, "details", {}) or {}
    found = []
    col = d.get("no_ego_at_fault_collisions", {})
    if col.get("first_collision_frame", -1) >= 0:
        kind = col.get("first_collision_type", "")
        text = f"at-fault collision with {col.get('first_collision_agent', '?')}" + (f" ({kind})" if kind else "")
        found.append(Failure(int(col["first_collision_frame"]), "no_ego_at_fault_collisions", text))
    ttc = d.get("time_to_collision_within_bound", {})
    f = ttc.get("first_violation_frame", -1)
    if f >= 0:
        ttc_s = ttc.get("ttc_s")
        value = f" ({float(ttc_s[f]):.1f} s)" if ttc_s is not None and len(ttc_s) > f else ""
        found.append(Failure(int(f), "time_to_collision_within_bound", f"time to collision within bound{value}"))
    f = d.get("drivable_area_compliance", {}).get("first_violation_frame", -1)
    if f >= 0:
        found.append(Failure(int(f), "drivable_area_compliance", "off the drivable area"))
    # on a tie the collision (listed first) names the failure
    return min(found, key=lambda x: x.tick) if found else None


def jump_viewer(grpc_url: str, tick: int) -> bool:
    """Move a running viewer's time cursor to ``tick`` (paused); False where the viewer does not take it."""
    try:
        import rerun as rr  # lazy: rerun (a viewer jump; simulate never loads rerun)

        rr.experimental.ViewerClient.connect(grpc_url).set_time(E.TL_TICK, sequence=int(tick), play_state="paused")
        return True
    except Exception:  # a web viewer without a connected browser, an older viewer: the log line still names it
        return False
