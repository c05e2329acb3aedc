"""Fixtures shared by several test modules."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def merge_generator():
    """(the shipped Generator, its features of scenarios/merge.json at the start frame)."""
    from core.generator import Generator  # noqa: PLC0415 - torch only for the tests that ask for it
    from core.observation import observation_from_log  # noqa: PLC0415
    from core.scenario import load_scene  # noqa: PLC0415

    gen = Generator.load()
    scene = load_scene(ROOT / "scenarios" / "merge.json")
    return gen, gen.build_features(observation_from_log(scene, scene.start_frame))
