"""Validation at import: ``import`` prints what was assumed and what is wrong; ``inspect`` shows it on the timeline."""

from __future__ import annotations

import json

from coplanner_viz import entities as E
from coplanner_viz.__main__ import main
from core.importers import import_av2
from core.importers.validate import import_warnings
from tests.test_importers import _write_sensor_log
from tests.test_viz_logging import _rerun_config, read_rrd  # noqa: F401 - the fixture isolates Rerun's config


def test_import_prints_assumptions_and_warnings_and_saves_them(tmp_path, capsys):
    folder = _write_sensor_log(tmp_path / "noisy", box_in_ego=(3.0, 0.0))  # a car inside the ego box
    out = tmp_path / "noisy.json"
    assert main(["import", "av2", str(folder), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "assumed speed_limits: 15.0 m/s on lanes, 11.0 m/s on connectors" in text
    assert "assumed traffic_lights: none" in text
    assert "warning (frame 20): agent car-1 (vehicle) overlaps the ego at the start by" in text
    saved = json.loads(out.read_text())["metadata"]
    assert saved["import_warnings"][0]["frame"] == 20 and "car-1" in saved["import_warnings"][0]["text"]
    assert set(saved["assumed"]) >= {"traffic_lights", "speed_limits", "stop_lines", "route"}


def test_a_drive_off_the_drivable_area_is_counted_in_frames(tmp_path):
    from dataclasses import replace

    scene = import_av2(_write_sensor_log(tmp_path / "log"))
    assert import_warnings(scene) == []
    # move the logged ego 3 m sideways (off the 4 m lane) for 6 simulated frames
    xy = scene.ego.track.xy.copy()
    xy[24:30, 0] += 3.0
    moved = replace(scene, ego=replace(scene.ego, track=replace(scene.ego.track, xy=xy)))
    (w,) = [w for w in import_warnings(moved) if "drivable" in w["text"]]
    assert w["frame"] == 24 and "in 6 of 15 simulated frames" in w["text"]


def test_inspect_puts_import_warnings_on_the_timeline(tmp_path, capsys):
    folder = _write_sensor_log(tmp_path / "noisy", box_in_ego=(3.0, 0.0))
    scen = tmp_path / "noisy.json"
    assert main(["import", "av2", str(folder), "-o", str(scen)]) == 0
    data = json.loads(scen.read_text())
    data["metadata"]["import_warnings"].append({"frame": 27, "text": "a late problem"})
    scen.write_text(json.dumps(data))
    rrd = tmp_path / "inspect.rrd"
    assert main(["inspect", str(scen), "--headless", "--save", str(rrd)]) == 0
    rows = read_rrd(rrd).rows["/" + E.VALIDATION]
    texts = {(r.get(E.TL_FRAME), str(r.get("TextLog:text"))) for r in rows}
    flat = " ".join(t for _, t in texts)
    assert "assumed speed_limits" in flat and "overlaps the ego at the start" in flat
    assert any(f == 27 and "a late problem" in t for f, t in texts), texts
