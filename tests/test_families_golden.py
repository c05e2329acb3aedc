"""Golden hashes of generated scenes: refactors of core/families must not move a single bit.

A change that alters a scene on purpose (new physics, a new draw) must bump GENERATOR_VERSION and
re-record these with ``python tests/test_families_golden.py``. Hashes are of the raw float bytes, so
they assume the same numpy/shapely builds as the shared venv.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import sys

import numpy as np
import pytest

from core.families import FAMILIES, HARD_FAMILIES, generate_scene, generate_scene_outcomes
from core.families.splits import SEED_BASE

PER_SPLIT = 5  # scenes per family and split (seeds SEED_BASE[split] + 0..4)
SPLITS = {"train": FAMILIES, "val": FAMILIES, "test-hard": FAMILIES, "hard": HARD_FAMILIES}

GOLDEN: dict[str, str] = {
    "merge/train": "a79a95e387bcdb9e",
    "unprotected_left/train": "5e482a84dc86f054",
    "cut_in/train": "4cdae608862603bd",
    "lead_brake/train": "a5660ecbce718905",
    "pedestrian_crossing/train": "a318b2da610645b3",
    "lane_change/train": "f0b16f6cc975da59",
    "signalised_intersection/train": "9e55458e13dfee77",
    "narrow_passing/train": "a80608d3a354f01b",
    "merge/val": "f30d423c9263547d",
    "unprotected_left/val": "6ec813e17e64ab54",
    "cut_in/val": "153ed031081738c2",
    "lead_brake/val": "f1f39170d678b1ec",
    "pedestrian_crossing/val": "9d2aa81df47560ea",
    "lane_change/val": "9e5b088b43daa779",
    "signalised_intersection/val": "4c7529f6e8f8ed78",
    "narrow_passing/val": "9f1e5affef70f2e4",
    "merge/test-hard": "78380792b7aa0fbc",
    "unprotected_left/test-hard": "4ae302fb49c0c253",
    "cut_in/test-hard": "d77387c5e887b2df",
    "lead_brake/test-hard": "c2e3b52742148ec8",
    "pedestrian_crossing/test-hard": "4e93c964601b0660",
    "lane_change/test-hard": "8c4c73285f4052ac",
    "signalised_intersection/test-hard": "44a90c534618701d",
    "narrow_passing/test-hard": "09047fc006ac29c8",
    "hesitant_crossing/hard": "15799b9470550f71",
}


def _feed(h, x) -> None:
    """Every value reachable from x, in a fixed order, typed so that 1 and 1.0 or "1" differ."""
    if isinstance(x, np.ndarray):
        h.update(f"nd{x.dtype}{x.shape}".encode())
        h.update(np.ascontiguousarray(x).tobytes())
    elif dataclasses.is_dataclass(x):
        h.update(type(x).__name__.encode())
        for f in dataclasses.fields(x):
            h.update(f.name.encode())
            _feed(h, getattr(x, f.name))
    elif isinstance(x, dict):
        h.update(b"{")
        for k, v in x.items():
            _feed(h, k)
            _feed(h, v)
        h.update(b"}")
    elif isinstance(x, (list, tuple)):
        h.update(b"[")
        for v in x:
            _feed(h, v)
        h.update(b"]")
    elif isinstance(x, enum.Enum):
        h.update(f"e{x.value}".encode())
    else:
        h.update(f"{type(x).__name__}{x!r}".encode())


def digest(family: str, split: str) -> str:
    """One hash over the split's first PER_SPLIT scenes of family, and every outcome of the first."""
    h = hashlib.sha256()
    base = SEED_BASE[split]
    for seed in range(base, base + PER_SPLIT):
        _feed(h, generate_scene(family, seed))
    for scene in generate_scene_outcomes(family, base).values():
        _feed(h, scene)
    return h.hexdigest()[:16]


CASES = [(f, s) for s, fams in SPLITS.items() for f in fams]


@pytest.mark.parametrize(("family", "split"), CASES)
def test_scenes_bitwise_unchanged(family, split):
    assert digest(family, split) == GOLDEN[f"{family}/{split}"]


if __name__ == "__main__":  # print a fresh GOLDEN table
    sys.stdout.write("GOLDEN: dict[str, str] = {\n")
    for f, s in CASES:
        sys.stdout.write(f'    "{f}/{s}": "{digest(f, s)}",\n')
    sys.stdout.write("}\n")
