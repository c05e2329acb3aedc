"""``open --screenshot`` renders a produced merge recording and refuses one the viewer cannot load (exit 2).

Needs a Vulkan driver (Debian's mesa-vulkan-drivers: lavapipe); skipped cleanly without one.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import rerun as rr

from tests.test_viz_logging import REPO, checkpoint  # noqa: F401

ICDS = ("/usr/share/vulkan/icd.d/lvp_icd.x86_64.json", "/usr/share/vulkan/icd.d/lvp_icd.aarch64.json")
pytestmark = pytest.mark.skipif(
    not any(Path(p).is_file() for p in ICDS), reason="no lavapipe Vulkan driver (apt-get install mesa-vulkan-drivers)"
)


def _cli(*args, tmp: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp / "xdg"), XDG_DATA_HOME=str(tmp / "xdg"), PYTHONPATH=str(REPO))
    env.pop("DISPLAY", None)
    cmd = [sys.executable, "-m", "coplanner_viz", *map(str, args)]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=180)


def test_screenshot_of_a_merge_recording(tmp_path, checkpoint):  # noqa: F811
    rrd, png = tmp_path / "merge.rrd", tmp_path / "merge.png"
    res = _cli("run", "scenarios/merge.json", "--headless", "--ticks", 3, "--K", 2, "--N", 2, "--steps", 2,
               "--checkpoint", checkpoint, "--save", rrd, tmp=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr
    res = _cli("open", rrd, "--screenshot", png, "--tick", 2, "--window-size", "800x450", tmp=tmp_path)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"screenshot: {png} (tick 2)"
    head = png.read_bytes()
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) > 20_000  # a rendered layout, not an empty frame


def test_screenshot_of_a_recording_without_data_is_exit_2(tmp_path):
    empty = tmp_path / "empty.rrd"
    rec = rr.RecordingStream("coplanner_viz")
    rec.save(str(empty))
    rec.disconnect()
    png = tmp_path / "empty.png"
    res = _cli("open", empty, "--screenshot", png, tmp=tmp_path)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        f"error: {empty}: the viewer did not load the recording: the recording holds no data on any timeline"
    ]
    assert not png.exists()
