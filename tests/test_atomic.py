"""Writes that fail cleanly: whole file or nothing, one OutputError line naming the path, no temporary file."""

import errno
import os
import subprocess
import sys
from pathlib import Path

import pytest

from core.atomic import atomic_path, atomic_write, check_writable
from core.errors import OutputError
from core.scenario import load_scene, save_scene
from tests.scene_builders import straight_road_scene

ROOT = Path(__file__).resolve().parents[1]
AV2 = ROOT.parent / "shared" / "data" / "av2" / "forecasting_0a1e6f0a"


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith((".tmp", ".probe")))


def test_write_replaces_whole_file_and_keeps_no_temporary(tmp_path):
    out = tmp_path / "a" / "b.json"
    atomic_write(out, "one")
    atomic_write(out, "two")
    assert out.read_text() == "two" and _leftovers(out.parent) == []
    assert oct(out.stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m


def test_failure_midway_leaves_the_old_file_and_no_temporary(tmp_path):
    out = tmp_path / "x.json"
    out.write_text("old")
    with pytest.raises(OutputError, match=rf"^{out}: cannot write: No space left on device$"):
        with atomic_path(out) as tmp:
            tmp.write_text("partial")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert out.read_text() == "old" and _leftovers(tmp_path) == []


def test_a_folder_as_output_is_one_line(tmp_path):
    (tmp_path / "x.json").mkdir()
    with pytest.raises(OutputError, match=r"x.json: is a folder, expected a file name$"):
        atomic_write(tmp_path / "x.json", "data")
    (tmp_path / "file").write_text("")
    with pytest.raises(OutputError, match=r"file/x.json: .*/file is a file, not a folder$"):
        atomic_write(tmp_path / "file" / "x.json", "data")
    assert _leftovers(tmp_path) == []


def test_a_symlink_is_written_through_and_stays_a_link(tmp_path):
    real = tmp_path / "real.json"
    real.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(real.name)
    atomic_write(link, "new")
    assert link.is_symlink() and os.readlink(link) == "real.json"
    assert real.read_text() == "new" and _leftovers(tmp_path) == []


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_a_symlink_to_a_full_device_fails_and_stays_a_link(tmp_path):
    link = tmp_path / "full.json"
    link.symlink_to("/dev/full")
    with pytest.raises(OutputError, match="No space left on device"):
        atomic_write(link, "x" * 10_000)
    assert link.is_symlink() and os.readlink(link) == "/dev/full"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_one_line(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(OutputError, match=r"cannot write in .*ro: Permission denied"):
            atomic_write(ro / "x.json", "data")
        with pytest.raises(OutputError):
            check_writable(ro / "x.rrd")
    finally:
        ro.chmod(0o755)


def test_save_scene_refuses_what_the_loader_would_refuse(tmp_path):
    import dataclasses

    import numpy as np

    from core.scenario import ScenarioError

    scene = straight_road_scene()
    save_scene(scene, tmp_path / "ok.json")
    assert load_scene(tmp_path / "ok.json").num_frames == scene.num_frames
    lane = scene.map.lanes["l0"]
    far = dataclasses.replace(lane, centerline=np.where(lane.centerline > 300, 1e308, lane.centerline))
    bad = dataclasses.replace(scene, map=dataclasses.replace(scene.map, lanes={**scene.map.lanes, "l0": far}))
    with pytest.raises(ScenarioError, match=r"bad.json: map.lanes\[0\].centerline\[\d+\]\[0\]: 1e\+308 is outside"):
        save_scene(bad, tmp_path / "bad.json")
    assert not (tmp_path / "bad.json").exists() and _leftovers(tmp_path) == []


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "coplanner_viz", *args], capture_output=True, text=True, timeout=300, cwd=ROOT
    )


def _one_line_exit_2(proc, expected):
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and expected in errors[0], proc.stderr


def test_cli_output_path_problems_are_one_line_exit_2(tmp_path):
    (tmp_path / "x.rrd").mkdir()
    (tmp_path / "afile").write_text("")
    run = ("run", "scenarios/merge.json", "--planner", "idm", "--headless", "--ticks", "2", "--save")
    _one_line_exit_2(_cli(*run, str(tmp_path / "x.rrd")), "x.rrd: is a folder, expected a file name")
    bench = ("benchmark", "--split", "curated", "--limit", "1", "--planners", "idm", "--modes", "nr", "--out")
    _one_line_exit_2(_cli(*bench, str(tmp_path / "afile")), "afile is a file, not a folder")
    if AV2.is_dir():
        (tmp_path / "s.json").mkdir()
        _one_line_exit_2(_cli("import", "av2", str(AV2), "-o", str(tmp_path / "s.json")), "s.json: is a folder")
    assert _leftovers(tmp_path) == []
