"""SIGTERM and SIGHUP on a serving ``run`` end the Rerun viewer child too, and free its ports."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from coplanner_viz.viewer import free_port
from tests.test_viz_logging import REPO


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def _viewer_pids(port: int) -> list[int]:
    """Processes whose command line holds this gRPC port (our viewer child: ``rerun ... --port PORT``)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            args = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"--port" in args and str(port).encode() in args and any(a.endswith(b"rerun") for a in args[:1]):
            out.append(int(d.name))
    return out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_signal_ends_the_viewer_and_frees_its_ports(sig, tmp_path):
    grpc, web = free_port(), free_port()
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path), XDG_DATA_HOME=str(tmp_path), PYTHONPATH=str(REPO))
    env.pop("DISPLAY", None)
    cmd = [sys.executable, "-m", "coplanner_viz", "run", "scenarios/cut_in.json", "--planner", "idm", "--ticks", "5"]
    cmd += ["--no-panel", "--web", "--viewer-port", str(grpc), "--web-port", str(web)]
    # a run under nohup inherits an ignored SIGHUP and rightly keeps it (the user asked to survive a hang-up):
    # the child starts from the default disposition, however this test was launched
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(sig, signal.SIG_DFL),
    )
    try:
        t_end = time.monotonic() + 90
        lines = []
        while time.monotonic() < t_end:  # wait until it serves
            line = proc.stdout.readline()
            lines.append(line)
            if not line or line.startswith("serving"):
                break
        assert lines[-1].startswith("serving"), "".join(lines) + proc.stderr.read()
        assert _listening(grpc) and _listening(web) and _viewer_pids(grpc)
        proc.send_signal(sig)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, proc.stderr.read()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and (_viewer_pids(grpc) or _listening(grpc) or _listening(web)):
        time.sleep(0.1)
    survivors = _viewer_pids(grpc)
    for pid in survivors:  # do not leave it behind for the next test
        os.kill(pid, signal.SIGKILL)
    assert not survivors, "the viewer child survived"
    assert not _listening(grpc) and not _listening(web)
    for port in (grpc, web):  # and the next run can bind them
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", port))
