"""``benchmark --split real`` / ``--scenes``: real logs found, imported once, cached, and run as benchmark items."""

from __future__ import annotations

import pickle

import pytest

from coplanner_viz.__main__ import main
from coplanner_viz.errors import UserError
from coplanner_viz.real_logs import find_sources, real_items, scene_items
from tests.test_importers import _scenarionet_dict, _write_sensor_log


def _data_folder(root):
    _write_sensor_log(root / "av2" / "log_a")
    (root / "sn").mkdir(parents=True)
    (root / "sn" / "hand.pkl").write_bytes(pickle.dumps(_scenarionet_dict(dt=0.1), protocol=4))
    (root / "sn" / "broken.pkl").write_bytes(b"\x80\x04not a pickle")
    return root


def test_every_log_is_found_imported_once_and_a_broken_one_is_reported(tmp_path, capsys):
    root = _data_folder(tmp_path / "data")
    assert [(k, p.name) for k, p in find_sources(root)] == [
        ("av2", "log_a"),
        ("scenarionet", "broken.pkl"),
        ("scenarionet", "hand.pkl"),
    ]
    cache = tmp_path / "cache"
    items = real_items(root, cache)
    assert len(items) == 2 and all(i.endswith(".json") for i in items)
    out = capsys.readouterr().out
    assert "real: skipped" in out and "broken.pkl" in out and "\n" == out[-1] and out.count("\n") == 1
    stamps = {i: (cache / i.split("/")[-1]).stat().st_mtime_ns for i in items}
    assert real_items(root, cache) == items  # cached: nothing imported again
    assert {i: (cache / i.split("/")[-1]).stat().st_mtime_ns for i in items} == stamps
    (root / "sn" / "hand.pkl").write_bytes(pickle.dumps(_scenarionet_dict(dt=0.1, duration=6.0), protocol=4))
    again = real_items(root, cache)
    assert again[0] == items[0] and again[1] != items[1]  # a changed source is imported again


def test_scenes_glob_must_match(tmp_path):
    with pytest.raises(UserError, match="no .json scenario matches"):
        scene_items(str(tmp_path / "*.json"))


def test_benchmark_runs_a_users_own_imported_logs(tmp_path, capsys):
    root = _data_folder(tmp_path / "data")
    for name, folder in (("a", root / "av2" / "log_a"),):
        assert main(["import", "av2", str(folder), "-o", str(tmp_path / "mine" / f"{name}.json")]) == 0
    out = tmp_path / "bench"
    code = main(
        ["benchmark", "--scenes", str(tmp_path / "mine" / "*.json"), "--planners", "expert", "--modes", "nr"]
        + ["--workers", "1", "--out", str(out)]
    )
    assert code == 0
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].startswith("expert,nr,av2-sensor-testlog")


def test_a_corrupt_file_is_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"\x80\x04\x95garbage")
    assert main(["import", "scenarionet", str(bad), "-o", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "bad.pkl" in err and "Traceback" not in err
