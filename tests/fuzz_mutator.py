"""A seeded mutator over the curated scenarios, and the harness that runs one mutated file.

``mutate(rng, data) -> (text, kind)`` damages one scenario the way a hostile or careless user would
(deleted fields, wrong types, huge numbers, deep nesting, self-intersecting polygons, lane cycles,
NaN, truncation). ``run_case(path)`` does what the CLI does with it: load, then a few ticks of
closed loop and the metrics; the outcome is ``accepted`` (exit 0), ``rejected`` (a one-line user
error, exit 2), ``traceback`` (anything else) or ``hang`` (past the time limit). Used by
tests/test_fuzz.py (a few hundred cases) and bench/fuzz.py (thousands).
"""

from __future__ import annotations

import copy
import json
import random
import signal
import traceback
from contextlib import contextmanager
from pathlib import Path

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"

# in-range extremes by field name (scenarios/FORMAT.md "Valid ranges"): accepted, so they test the run
EDGE = {
    "x": (1e6, -1e6, 0.0),
    "y": (1e6, -1e6, 0.0),
    "heading": (1e3, -1e3, 3.14159),
    "vx": (100.0, -100.0, 0.0),
    "vy": (100.0, -100.0, 0.0),
    "speed_limit": (70.0, 1e-6),
    "length": (0.1, 30.0),
    "width": (0.1, 30.0),
    "wheelbase": (0.1, 30.0),
}
HUGE = (1e200, 1e300, 1e308, -1e308, 1e6 + 1, -1e7, 1e-300, -1.0, 0.0, 10**400, 2**64)
WRONG = ("text", True, None, [], {}, [1, 2], {"x": 1})
_DEEP = "__FUZZ_DEEP__"


def curated() -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(SCENARIOS.glob("*.json"))]


def _nodes(tree, path=()):
    """Every (path, value) in the tree, containers and leaves."""
    yield path, tree
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _nodes(v, (*path, k))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from _nodes(v, (*path, i))


def _column(path) -> str | None:
    """The field name of a per-frame value (``...track.vx[12]`` -> "vx")."""
    return path[-2] if len(path) >= 2 and isinstance(path[-1], int) and isinstance(path[-2], str) else None


def _set(tree, path, value):
    for k in path[:-1]:
        tree = tree[k]
    tree[path[-1]] = value


def _pick(rng, data, want=lambda p, v: True):
    # sample structure, not the thousands of per-frame numbers: one random index per list
    cands = [(p, v) for p, v in _nodes(_shrink(rng, data)) if p and want(p, v)]
    if not cands:
        return None
    path, _ = rng.choice(cands)
    return path


def _shrink(rng, tree):
    """The tree with each long list cut to one random element (keeps its original index in the path)."""
    if isinstance(tree, dict):
        return {k: _shrink(rng, v) for k, v in tree.items()}
    if isinstance(tree, list):
        if len(tree) > 3:
            i = rng.randrange(len(tree))
            return _Sparse({i: _shrink(rng, tree[i])})
        return [_shrink(rng, v) for v in tree]
    return tree


class _Sparse(dict):
    """A list seen through a few of its indices (so paths keep real indices)."""


def _lanes(data) -> list[dict]:
    """The lane objects still in the (possibly already damaged) tree."""
    m = data.get("map") if isinstance(data, dict) else None
    lanes = m.get("lanes") if isinstance(m, dict) else None
    return [ln for ln in lanes if isinstance(ln, dict)] if isinstance(lanes, list) else []


def _polygons(data):
    m = data.get("map") if isinstance(data, dict) else None
    m = m if isinstance(m, dict) else {}
    out = []
    for key, field in (("drivable_areas", "polygon"), ("crosswalks", "polygon"), ("lanes", "left_boundary")):
        items = m.get(key)
        for i, item in enumerate(items if isinstance(items, list) else []):
            if isinstance(item, dict) and isinstance(item.get(field), list) and len(item[field]) >= 3:
                out.append(("map", key, i, field))
    return out


def mutate(rng: random.Random, base: dict) -> tuple[str, str]:
    """One damaged copy of ``base`` as JSON text, and the name of the damage done."""
    data = copy.deepcopy(base)
    kind = rng.choice(
        ["delete", "wrong_type", "huge", "huge", "deep", "bowtie", "cycle", "nan", "truncate", "empty", "several"]
        + ["edge", "edge"]
    )
    n = rng.randint(2, 5) if kind == "several" else 1
    text = None
    for _ in range(n):
        k = (
            rng.choice(["delete", "wrong_type", "huge", "huge", "bowtie", "cycle", "empty", "edge"])
            if kind == "several"
            else kind
        )
        if k == "delete":
            path = _pick(rng, data, lambda p, v: isinstance(p[-1], str))
            if path:
                parent = data
                for key in path[:-1]:
                    parent = parent[key]
                parent.pop(path[-1], None)
        elif k == "wrong_type":
            path = _pick(rng, data)
            if path:
                _set(data, path, copy.deepcopy(rng.choice(WRONG)))
        elif k == "huge":
            path = _pick(rng, data, lambda p, v: isinstance(v, (int, float)) and not isinstance(v, bool))
            if path:
                value = rng.choice(HUGE)
                parent = data
                for key in path[:-1]:
                    parent = parent[key]
                if rng.random() < 0.3 and isinstance(parent, list):  # a whole column
                    parent[:] = [value] * len(parent)
                else:
                    _set(data, path, value)
            if rng.random() < 0.3:  # the reactive-mode hang: speed limit far beyond reason on a lane
                lanes = _lanes(data)
                if lanes:
                    rng.choice(lanes)["speed_limit"] = rng.choice((1e300, 1e30, 1e6))
        elif k == "edge":
            path = _pick(rng, data, lambda p, v: (isinstance(p[-1], str) and p[-1] in EDGE) or _column(p) in EDGE)
            if path:
                key = path[-1] if isinstance(path[-1], str) else _column(path)
                value = rng.choice(EDGE[key])
                parent = data
                for k2 in path[:-1]:
                    parent = parent[k2]
                if isinstance(parent, list) and rng.random() < 0.5:  # a whole track column
                    parent[:] = [value] * len(parent)
                else:
                    _set(data, path, value)
        elif k == "deep":
            path = _pick(rng, data)
            if path:
                _set(data, path, _DEEP)
        elif k == "bowtie":
            polys = _polygons(data)
            if polys:
                m, key, i, field = rng.choice(polys)
                pts = data[m][key][i][field]
                a, b = sorted(rng.sample(range(len(pts)), 2))
                pts[a], pts[b] = pts[b], pts[a]
        elif k == "cycle":
            lanes = _lanes(data)
            if lanes:
                ln = rng.choice(lanes)
                other = rng.choice(lanes)
                for a, b in ((ln, other), (other, ln), (ln, ln)):
                    if not isinstance(a.get("successors"), list):
                        a["successors"] = []
                    a["successors"].append(b.get("id"))
                ln["speed_limit"] = rng.choice((1e300, 50.0, 1e-9))
        elif k == "nan":
            path = _pick(rng, data, lambda p, v: isinstance(v, float))
            if path:
                _set(data, path, rng.choice((float("nan"), float("inf"), -float("inf"))))
        elif k == "empty":
            path = _pick(rng, data, lambda p, v: isinstance(v, (list, _Sparse)))
            if path:
                _set(data, path, [] if rng.random() < 0.5 else [rng.choice([[0.0, 0.0], 0.0, "a"])])
    text = json.dumps(data, separators=(",", ":"))
    if kind == "deep":
        depth = rng.choice((40, 1000, 5000, 100_000))
        text = text.replace(json.dumps(_DEEP), "[" * depth + "0" + "]" * depth, 1)
    if kind == "truncate":
        text = text[: rng.randrange(len(text))]
    return text, kind


class Hang(Exception):
    pass


@contextmanager
def time_limit(seconds: float):
    def on_alarm(signum, frame):
        raise Hang(f"past {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def run_case(
    path: Path, ticks: int = 3, mode: str = "nr", planner: str = "pdm-closed", limit_s: float = 10.0
) -> tuple[str, str]:
    """(outcome, detail): outcome is accepted | rejected | traceback | hang."""
    from coplanner_viz.errors import user_error_types
    from core.metrics import compute_metrics
    from core.planners import make_planner
    from core.scenario import load_scene
    from core.simulator import SimConfig, simulate

    try:
        with time_limit(limit_s):
            scene = load_scene(path)
            log = simulate(scene, make_planner(planner), SimConfig(mode=mode, ticks=ticks))
            compute_metrics(log)
    except Hang as err:
        return "hang", str(err)
    except user_error_types() as err:
        msg = str(err)
        if "\n" in msg or not msg.startswith(str(path)):
            return "traceback", f"rejection is not one line naming the file: {msg!r}"
        return "rejected", msg
    except Exception:  # noqa: BLE001 - the point is to count them
        return "traceback", traceback.format_exc(limit=-3)
    return "accepted", ""
