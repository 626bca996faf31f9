"""Opening a ``localize`` recording in the Rerun viewer: ``--spawn`` (native window) and ``--serve`` (web).

Both run the Rerun viewer executable that the ``rerun-sdk`` wheel ships (``rerun_cli``; else ``rerun``
on PATH) on the finished ``.rrd`` file, after every output is written:

- ``--spawn``: ``rerun --bind 127.0.0.1 --port auto RECORDING.rrd``, detached, so the window outlives
  the command (the native viewer's own gRPC server listens on loopback only, on 9876 or a free port);
- ``--serve``: ``rerun --serve-web --bind 127.0.0.1 --port G --web-viewer-port W RECORDING.rrd``:
  the web viewer (HTTP, port ``W``) and its gRPC data server (port ``G``) both listen on the
  loopback interface only, on ports free at the time, so several runs can serve at once. The
  command prints the URL and serves until interrupted (Ctrl-C or SIGTERM), then stops the server.
  (``rerun.serve_web_viewer`` of the Python SDK 0.41 binds the web viewer to 0.0.0.0 and takes
  no address, hence the executable.)

:func:`check_viewer` runs before any work, so a run that cannot show its result fails at once.
"""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

from quadric_slam.errors import InputError

LOOPBACK = "127.0.0.1"
START_TIMEOUT_S = 60.0  # the web viewer's ports must be listening within this
SPAWN_GRACE_S = 1.5  # a spawned viewer that exits within this is reported
PORT_ATTEMPTS = 3  # fresh free ports tried when another process takes one first


@dataclass
class WebViewer:
    """A running ``rerun --serve-web`` process and the URL to open."""

    process: subprocess.Popen
    url: str
    web_port: int
    grpc_port: int


def rerun_binary() -> str | None:
    """The Rerun viewer executable: the one shipped in the ``rerun_cli`` package, else ``rerun`` on PATH."""
    try:
        import rerun_cli
    except ImportError:
        return shutil.which("rerun")
    exe = Path(rerun_cli.__file__).with_name("rerun.exe" if sys.platform == "win32" else "rerun")
    if exe.is_file() and os.access(exe, os.X_OK):
        return str(exe)
    return shutil.which("rerun")


def has_display() -> bool:
    """Whether a native window can open: always on macOS and Windows, else DISPLAY or WAYLAND_DISPLAY is set."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def check_viewer(spawn: bool, serve: bool) -> None:
    """Pre-flight for ``--spawn`` / ``--serve``: the viewer executable exists and, for ``--spawn``, a display.

    Raises :class:`InputError` (exit status 2, one line) before anything is read or written.
    """
    if not (spawn or serve):
        return
    flag = "--spawn" if spawn else "--serve"
    if spawn and not has_display():
        raise InputError(flag, None, None, "no display to open the viewer on (neither DISPLAY nor WAYLAND_DISPLAY "
                         "is set); use --serve and open the printed URL, or run without it and open "
                         "OUT/recording.rrd with `rerun` where there is a display")
    if rerun_binary() is None:
        raise InputError(flag, None, None, "the Rerun viewer executable was not found (it comes with "
                         "`pip install rerun-sdk`; or put `rerun` on PATH)")


def free_loopback_ports(n: int) -> list[int]:
    """``n`` distinct TCP ports free on 127.0.0.1 now (each bound to port 0, all held together, then released)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind((LOOPBACK, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def is_listening(port: int) -> bool:
    """Whether something accepts TCP connections on 127.0.0.1:``port``."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex((LOOPBACK, port)) == 0


def web_viewer_url(web_port: int, grpc_port: int) -> str:
    """The web viewer's URL, pointing it at the gRPC data server (both on 127.0.0.1)."""
    data = f"rerun+http://{LOOPBACK}:{grpc_port}/proxy"
    return f"http://{LOOPBACK}:{web_port}/?url={urllib.parse.quote(data, safe='')}"


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """Terminate ``proc`` (SIGTERM, then SIGKILL after ``timeout`` s) and reap it."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _last_line(log) -> str:
    log.seek(0)
    lines = [ln.strip() for ln in log.read().decode(errors="replace").splitlines() if ln.strip()]
    return lines[-1] if lines else "no output"


def _wait_listening(proc: subprocess.Popen, ports: list[int], timeout: float) -> bool:
    """Wait until every port listens (True) or ``proc`` exits or ``timeout`` passes (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        if all(is_listening(p) for p in ports):
            return True
        time.sleep(0.1)
    return False


def start_web_viewer(rrd: Path, exe: str, timeout: float = START_TIMEOUT_S) -> WebViewer:
    """Serve ``rrd`` with ``rerun --serve-web`` bound to 127.0.0.1 on free ports; RuntimeError if it cannot start."""
    last = "no attempt"
    for _ in range(PORT_ATTEMPTS):
        web, grpc = free_loopback_ports(2)
        log = tempfile.TemporaryFile()
        cmd = [exe, "--serve-web", "--bind", LOOPBACK, "--port", str(grpc), "--web-viewer-port", str(web), str(rrd)]
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
        if _wait_listening(proc, [web, grpc], timeout):
            return WebViewer(proc, web_viewer_url(web, grpc), web, grpc)
        stop_process(proc)
        last = _last_line(log)
    raise RuntimeError(f"the Rerun web viewer did not start: {last}")


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def serve_until_interrupted(viewer: WebViewer, prog: str) -> None:
    """Print the URL and keep serving until Ctrl-C / SIGTERM (or the server exits); then stop the server."""
    print(f"{prog}: web viewer at {viewer.url} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        while viewer.process.poll() is None:
            time.sleep(0.2)
        print(f"{prog}: warning: the web viewer stopped by itself (status {viewer.process.returncode})",
              file=sys.stderr)
    except KeyboardInterrupt:
        pass
    finally:
        stop_process(viewer.process)
        signal.signal(signal.SIGTERM, previous)


def spawn_command(exe: str, rrd: Path) -> list[str]:
    """The native viewer on ``rrd``, its gRPC server on loopback only (port 9876, or a free one when taken)."""
    return [exe, "--bind", LOOPBACK, "--port", "auto", str(rrd)]


def spawn_viewer(rrd: Path, exe: str, prog: str, grace: float = SPAWN_GRACE_S) -> subprocess.Popen:
    """Open ``rrd`` in the native viewer (detached); warn with its last line if it exits within ``grace`` s."""
    log = tempfile.TemporaryFile()
    proc = subprocess.Popen(spawn_command(exe, rrd), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        code = proc.wait(grace)
    except subprocess.TimeoutExpired:
        return proc
    if code != 0:
        print(f"{prog}: warning: the Rerun viewer exited at once (status {code}: {_last_line(log)}); "
              f"open {rrd} with `rerun` where there is a display", file=sys.stderr)
    return proc


def open_viewer(rrd: Path, spawn: bool, serve: bool, prog: str) -> None:
    """After every output is written: ``--spawn`` opens the native viewer, ``--serve`` serves until interrupted."""
    if not (spawn or serve):
        return
    exe = rerun_binary()
    if exe is None:  # check_viewer ran first; only a vanished install gets here
        raise RuntimeError("the Rerun viewer executable disappeared during the run")
    if spawn:
        spawn_viewer(rrd, exe, prog)
    if serve:
        serve_until_interrupted(start_web_viewer(rrd, exe), prog)
