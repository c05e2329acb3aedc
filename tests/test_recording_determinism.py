"""One seed gives one recording: two debugger runs' contents are equal, read back through Rerun's reader,
once the wall-clock values (series/timing/*, log_time, row ids, recording properties) are left out."""

import re

import pytest

from coplanner_viz.__main__ import main
from coplanner_viz.rrd_contents import contents, differences


@pytest.fixture(autouse=True)
def _rerun_config(tmp_path_factory, monkeypatch):
    cfg = tmp_path_factory.getbasetemp() / "xdg"
    monkeypatch.setenv("XDG_CONFIG_HOME", str(cfg))
    monkeypatch.setenv("XDG_DATA_HOME", str(cfg))


def _record(tmp_path, name, seed, ticks=3):
    path = tmp_path / f"{name}.rrd"
    argv = [
        "run",
        "scenarios/merge.json",
        "--headless",
        "--ticks",
        str(ticks),
        "--seed",
        str(seed),
        "--save",
        str(path),
    ]
    assert main(argv) == 0
    return path


def test_same_seed_gives_equal_recordings_and_another_seed_does_not(tmp_path):
    import rerun as rr

    first, second = _record(tmp_path, "a", 0), _record(tmp_path, "b", 0)
    a, b = contents(first), contents(second)
    assert differences(a, b) == []
    assert sum(len(rows) for rows in a.values()) > 100 and any(e.startswith("/world") for e in a)
    # what was left out is really there, and really differs between the runs
    raw = {c.entity_path for c in rr.chunk.RrdReader(str(first)).stream().to_chunks()}
    assert any(e.startswith("/series/timing/") for e in raw)
    # wall time stays out of the text logs
    decisions = a["/log/decisions"]
    assert len(decisions) == 3 and not any(re.search(r"\d ms\b", row) for row in decisions)
    # the comparison can fail: another seed samples other futures
    assert differences(a, contents(_record(tmp_path, "c", 1)))
