"""Start and stop the bundled Rerun viewer binary ourselves, bound to 127.0.0.1 unless told otherwise.

``rr.serve_*`` and ``ViewerClient.spawn`` bind every interface, so the debugger never uses them: it runs
``rerun_cli/rerun`` (the native viewer, or ``--serve-web`` on a machine without a display) with
``--bind HOST`` and streams to its gRPC proxy.
"""

from __future__ import annotations

import atexit
import ipaddress
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import rerun as rr

from .errors import UserError

try:  # the rerun-sdk wheel ships the native viewer binary beside this package
    import rerun_cli
except ImportError:  # pragma: no cover - a rerun install without it: the viewer on PATH
    rerun_cli = None


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def viewer_binary() -> str:
    """Path of the viewer binary shipped in the rerun-sdk wheel (not the Python shim in venv/bin)."""
    if rerun_cli is not None:
        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.exists():
            return str(exe)
    found = shutil.which("rerun")
    if found is None:
        raise UserError("the Rerun viewer binary was not found (pip install rerun-sdk)")
    return found


def check_port_free(host: str, port: int, option: str) -> None:
    """Raise UserError (one line) when host:port cannot be bound; port 0 means any port."""
    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        # like the servers themselves: a port left in TIME_WAIT by a previous run counts as free
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as err:
            reason = "already in use" if err.errno in (98, 48, 10048) else err.strerror
            raise UserError(f"{option} {port} on {host}: {reason} (choose another with {option})") from None


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def url_host(host: str) -> str:
    """A browsable host for a bind address: the loopback for the all-interfaces wildcard, IPv6 bracketed."""
    try:
        if not host or ipaddress.ip_address(host).is_unspecified:
            return "127.0.0.1"
    except ValueError:  # a host name
        return host
    return f"[{host}]" if ":" in host else host


def _wait_listening(host: str, port: int, proc: subprocess.Popen, timeout: float) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            err = (
                (proc.stderr.read().decode(errors="replace").strip().splitlines() or ["no output"])[-1]
                if proc.stderr
                else ""
            )
            raise UserError(f"the Rerun viewer exited with code {proc.returncode}: {err}")
        try:
            with socket.create_connection((url_host(host).strip("[]"), port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    proc.terminate()
    raise UserError(f"the Rerun viewer did not listen on {host}:{port} within {timeout:.0f} s")


@dataclass
class Viewer:
    """A running viewer child process; ``grpc_url`` is where a RecordingStream connects."""

    proc: subprocess.Popen
    grpc_url: str
    url: str  # what to print for the user: the web viewer's address, or the gRPC address of the native one
    web: bool

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def start_viewer(
    host: str = "127.0.0.1",
    grpc_port: int = 9876,
    web_port: int = 9090,
    web: bool | None = None,
    files: tuple[str, ...] = (),
    timeout: float = 20.0,
    wait: bool = True,
) -> Viewer:
    """Start the native viewer (with a display) or the web viewer (``web`` or no display).

    Both host a gRPC proxy on host:grpc_port; the web viewer is served on host:web_port.
    files: .rrd files to load. Raises UserError for a busy port or a viewer that fails to start.
    wait False: return at once (the viewer comes up while the caller loads); ``viewer.ready()`` waits.
    """
    web = (not has_display()) if web is None else web
    check_port_free(host, grpc_port, "--viewer-port")
    if web:
        check_port_free(host, web_port, "--web-port")
    cmd = [viewer_binary(), *files, "--bind", host, "--port", str(grpc_port), "--hide-welcome-screen"]
    if web:
        cmd += ["--serve-web", "--web-viewer-port", str(web_port)]
    env = dict(os.environ)
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=env,
        start_new_session=True,  # Ctrl-C reaches us first; we flush, then end the viewer
    )
    h = url_host(host)
    grpc_url = f"rerun+http://{h}:{grpc_port}/proxy"
    url = f"http://{h}:{web_port}/?url={quote(grpc_url, safe='')}" if web else grpc_url
    viewer = Viewer(proc, grpc_url, url, web)
    atexit.register(viewer.stop)  # whatever ends us, the viewer goes too
    end_on_signals()

    def ready() -> Viewer:
        _wait_listening(host, grpc_port, proc, timeout)
        if web:
            _wait_listening(host, web_port, proc, timeout)
        if proc.stderr is not None:
            _drain(proc)
        return viewer

    viewer.ready = ready
    return ready() if wait else viewer


def url_at(viewer: Viewer, timeline: str, t: int) -> str:
    """Where to look at ``t`` on ``timeline`` when the viewer cannot be moved there remotely (``jump_viewer``).

    Native viewer: its data URL with a ``#when=`` fragment. The web viewer (Rerun 0.41) ignores a ``#when=``
    fragment on a proxy's (or an .rrd file's) URL and opens at the end of the recording (tests/test_viz_browser.py
    checks this in chromium), and it takes no remote commands: its plain address and the tick to type into its
    time panel's box, instead of a link that would not open there."""
    if not viewer.web:
        return f"{viewer.grpc_url}#when={timeline}@{int(t)}"
    return f"{viewer.url} (it opens at the end: set {timeline} {int(t)} in the time panel's box, bottom right)"


def end_on_signals() -> None:
    """SIGTERM and SIGHUP end us like Ctrl-C: KeyboardInterrupt unwinds the ``finally`` blocks that flush the
    recording and stop the viewer child (it runs in its own session, so no signal reaches it by itself)."""
    if threading.current_thread() is not threading.main_thread():
        return

    def interrupt(signum, _frame):
        raise KeyboardInterrupt(signal.Signals(signum).name)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(sig) in (signal.SIG_DFL, None):  # leave a handler someone else installed
            signal.signal(sig, interrupt)


def _drain(proc: subprocess.Popen) -> None:
    """Keep reading the viewer's stderr so a chatty viewer never blocks on a full pipe."""

    def pump():
        for _ in iter(proc.stderr.readline, b""):
            pass

    threading.Thread(target=pump, daemon=True).start()


def screenshot(
    rrd: str | Path,
    png: str | Path,
    window_size: str = "1600x900",
    host: str = "127.0.0.1",
    timeline: str | None = None,
    at: int | None = None,
    timeout: float = 60.0,
    settle: float = 2.0,
) -> dict:
    """Render a recording headless (native viewer on a Vulkan driver) to a PNG, after checking it loaded.

    The viewer's own ``--screenshot-to`` takes its picture before a file has loaded (the PNG then shows
    "Failed to load File ... Data source finished without loading a recording" and it still exits 0), so
    we drive it instead: load, wait until the recording has data, move the time cursor to ``at`` on
    ``timeline`` (default: the end of the active timeline), then screenshot. Raises UserError (exit 2)
    with the viewer's own error when the recording does not load. Returns where the cursor was.
    """
    port = free_port(host)
    cmd = [viewer_binary(), str(rrd), "--headless", "--bind", host, "--port", str(port), "--window-size", window_size]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)  # fmt: skip
    viewer = Viewer(proc, f"rerun+http://{url_host(host)}:{port}/proxy", "", web=False)
    try:
        _wait_listening(host, port, proc, timeout)
        t0 = time.monotonic()
        client = rec = None
        why = f"nothing loaded within {timeout:.0f} s"
        while time.monotonic() - t0 < timeout and proc.poll() is None:
            try:
                client = client or rr.experimental.ViewerClient.connect(viewer.grpc_url)
                state = client.get_state()
                errors = [e.message for e in client.get_logs() if e.level == "ERROR"]
            except Exception:
                client = None
                time.sleep(0.2)
                continue
            if errors:
                why = errors[-1]
                break
            rec = next((r for r in state.recordings if r.timelines), None)
            if rec is not None and not state.loading:
                break
            if state.recordings and not state.loading and time.monotonic() - t0 > 5:
                why = "the recording holds no data on any timeline"
                break
            time.sleep(0.25)
        if rec is None:
            raise UserError(f"{rrd}: the viewer did not load the recording: {why}")
        line = next((t for t in rec.timelines if t.name == (timeline or rec.current_timeline)), rec.timelines[0])
        at = line.end if at is None else int(at)
        if line.time_type in ("duration", "timestamp"):  # the state reports nanoseconds, set_time takes seconds
            client.set_time(line.name, **{line.time_type: at * 1e-9}, play_state="paused")
        else:
            client.set_time(line.name, sequence=at, play_state="paused")
        time.sleep(settle)
        # a large recording's views fill in chunk by chunk after it "loaded" (a view shows "(empty)" or
        # "Loading..." until then): take the picture once two in a row are the same
        shot, t_end = client.take_screenshot(), time.monotonic() + timeout
        while time.monotonic() < t_end:
            time.sleep(1.0)
            again = client.take_screenshot()
            if again == shot:
                break
            shot = again
        Path(png).write_bytes(shot)
        return {"timeline": line.name, "time": at, "start": line.start, "end": line.end}
    finally:
        viewer.stop()
