"""Figure: ``python -m coplanner_viz run EPISODE.json`` to the first tick in the viewer (target <= 10 s).

    python bench/bench_episode_first_frame.py EPISODE.json [--repeats 3]

Starts the command as a user would (no display: the web viewer; ``--no-panel``), and a headless native
viewer (lavapipe, mesa-vulkan-drivers) subscribed to the same gRPC proxy; the time is from launching the
command to that viewer holding tick 0 of the recording. Prints each repeat and the median.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import rerun as rr  # noqa: E402

from coplanner_viz.viewer import free_port, viewer_binary  # noqa: E402


def _listening(port: int) -> bool:
    import socket

    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def first_frame(episode: Path, env: dict, timeout: float = 120.0) -> float:
    grpc, web, probe = free_port(), free_port(), free_port()
    cmd = [sys.executable, "-m", "coplanner_viz", "run", str(episode), "--no-panel", "--web"]
    cmd += ["--viewer-port", str(grpc), "--web-port", str(web)]
    t0 = time.perf_counter()
    run = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    viewer = None
    try:
        while not _listening(grpc):
            if run.poll() is not None or time.perf_counter() - t0 > timeout:
                raise RuntimeError("the run's viewer did not start")
            time.sleep(0.05)
        url = f"rerun+http://127.0.0.1:{grpc}/proxy"
        viewer = subprocess.Popen(
            [viewer_binary(), url, "--headless", "--bind", "127.0.0.1", "--port", str(probe)],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        client = None
        while time.perf_counter() - t0 < timeout:
            try:
                client = client or rr.experimental.ViewerClient.connect(f"rerun+http://127.0.0.1:{probe}/proxy")
                for rec in client.get_state().recordings:
                    if any(t.name == "tick" for t in rec.timelines):
                        return time.perf_counter() - t0
            except Exception:
                client = None
            time.sleep(0.05)
        raise RuntimeError("no tick reached the viewer")
    finally:
        for p in (viewer, run):
            if p is not None and p.poll() is None:
                p.terminate()
                p.wait(10)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("episode", type=Path)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    tmp = tempfile.mkdtemp()
    env = dict(os.environ, XDG_CONFIG_HOME=tmp, XDG_DATA_HOME=tmp, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    env.pop("DISPLAY", None)
    times = []
    for i in range(args.repeats):
        times.append(first_frame(args.episode, env))
        print(f"repeat {i}: {times[-1]:.2f} s to the first tick in the viewer")
    print(f"median {statistics.median(times):.2f} s (target <= 10 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
