"""The benchmark's per-episode wall-clock limit: a hung episode is recorded as failed and the run goes on."""

import csv
import json
import time

import pytest

from coplanner_viz import watchdog
from coplanner_viz.__main__ import main
from core.baselines import PLANNERS


def test_limit_is_ten_times_the_median_of_the_same_column():
    limits = watchdog.EpisodeLimits(["idm", "coplanner"])
    assert list(limits.values) == [watchdog.COLD_LIMIT_S] * 2
    for wall in (1.0, 3.0):
        limits.observe({"planner": "idm", "wall_s": wall})
    assert limits.values[0] == watchdog.COLD_LIMIT_S  # two samples: still cold
    limits.observe({"planner": "idm", "wall_s": 2.5})
    limits.observe({"planner": "idm", "error": "x", "wall_s": 99.0})  # failures do not count
    assert limits.values[0] == pytest.approx(25.0)  # 10 x median(1, 3, 2.5)
    assert limits.values[1] == watchdog.COLD_LIMIT_S
    fixed = watchdog.EpisodeLimits(["idm"], fixed_s=4.0)
    fixed.observe({"planner": "idm", "wall_s": 100.0})
    assert fixed.values[0] == 4.0


def test_episode_limit_interrupts_a_python_loop():
    limits = watchdog.EpisodeLimits(["idm"], fixed_s=0.3)
    watchdog.install(limits.state())
    try:
        t0 = time.perf_counter()
        with pytest.raises(watchdog.EpisodeTimeout, match="past the episode limit of 0.3 s"):
            with watchdog.episode_limit("idm"):
                while True:
                    pass
        assert time.perf_counter() - t0 < 3.0
    finally:
        watchdog.install(None)


class _Hangs:
    name = "hangs"

    def reset(self, scene):
        self.scene = scene

    def plan(self, obs):
        while True:  # a planner stuck in a loop (the lane-cycle path extension did this)
            pass


def test_benchmark_records_a_hung_episode_and_goes_on(tmp_path, monkeypatch, capsys):
    import coplanner_viz.benchmark as benchmark

    real = benchmark.make_planner
    calls = []

    def make(name, **knobs):
        calls.append(name)
        return _Hangs() if len(calls) == 1 else real(name, **knobs)

    monkeypatch.setattr(benchmark, "make_planner", make)
    out = tmp_path / "bench"
    args = ["benchmark", "--split", "curated", "--limit", "2", "--planners", "idm", "--modes", "nr"]
    code = main([*args, "--workers", "1", "--ticks", "5", "--episode-timeout", "15", "--out", str(out)])
    assert code == 1  # one failed episode
    episodes = [json.loads(p.read_text()) for p in sorted((out / "episodes").glob("*.json"))]
    errors = [e for e in episodes if "error" in e]
    assert len(episodes) == 2 and len(errors) == 1
    assert errors[0]["error"].startswith("EpisodeTimeout: ran ") and "--episode-timeout" in errors[0]["error"]
    assert errors[0]["wall_s"] < 30
    assert len(list(csv.DictReader(open(out / "results.csv")))) == 1  # the other episode ran and was scored
    assert "1 failed episodes" in capsys.readouterr().out
    assert "idm" in PLANNERS
