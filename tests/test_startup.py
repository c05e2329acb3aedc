"""coplanner_viz.startup: a start-up runs without garbage collection, and collection is on again after it."""

from __future__ import annotations

import gc
import subprocess
import sys
from pathlib import Path

import pytest

from coplanner_viz import startup
from coplanner_viz.startup import paused_gc

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _unfrozen(monkeypatch):
    monkeypatch.setattr(startup, "_frozen", False)  # as in a fresh process
    yield
    gc.unfreeze()  # the frozen objects back to the collector: the rest of the suite as before
    gc.enable()


def test_no_collection_inside_then_the_survivors_frozen_and_collection_on():
    runs = []
    gc.callbacks.append(lambda phase, info: runs.append(phase))
    try:
        frozen = gc.get_freeze_count()
        with paused_gc():
            assert not gc.isenabled()
            kept = [[i] for i in range(50_000)]  # far past the youngest generation's threshold (700)
            assert runs == []
        assert gc.isenabled() and gc.get_freeze_count() >= frozen + len(kept)
    finally:
        gc.callbacks.pop()


def test_only_the_first_span_of_a_process_freezes():
    with paused_gc():
        pass
    frozen = gc.get_freeze_count()
    with paused_gc():  # a test suite calling main() again: its garbage since is not frozen
        garbage = [[i] for i in range(10_000)]
    assert gc.isenabled() and gc.get_freeze_count() == frozen and len(garbage) == 10_000


def test_collection_is_on_again_after_an_error():
    with pytest.raises(ValueError), paused_gc():
        raise ValueError("a user's mistake during start-up")
    assert gc.isenabled()


def test_a_caller_that_turned_collection_off_keeps_it_off():
    gc.disable()
    frozen = gc.get_freeze_count()
    with paused_gc():
        with paused_gc():  # nested: the outer span owns it
            pass
        assert not gc.isenabled()
    assert not gc.isenabled() and gc.get_freeze_count() == frozen


def test_simulate_collects_after_its_start_up():
    """A whole `simulate` start-up makes only a handful of collections (~570 without the pause), and the ticks
    after it collect as usual."""
    code = (
        "import gc, sys\n"
        "runs = []\n"
        "gc.callbacks.append(lambda phase, info: runs.append(phase == 'start'))\n"
        "from coplanner_viz.__main__ import main\n"
        "main(['simulate', 'scenarios/merge.json', '--ticks', '2', '--planner', 'idm', '--json'])\n"
        "print(sum(runs), gc.isenabled(), gc.get_freeze_count() > 10_000, file=sys.stderr)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    runs, enabled, frozen = out.stderr.split()
    assert int(runs) < 50 and enabled == "True" and frozen == "True"
