"""``localize`` and the viewer: 2D ellipses in their object's colour, the fruit table in the recording,
``--spawn`` failing before any work, ``--serve`` on loopback-only free ports (fusion/viewer.py)."""
from __future__ import annotations

import ipaddress
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

import fusion.localize
import fusion.viewer
from fusion.localize import main, recording_markdown
from quadric_slam import rerun_log
from eval.fusion_scenes import make_scene, write_scene

ROOT = Path(__file__).resolve().parents[2]
URL_RE = re.compile(r"web viewer at "
                    r"(http://127\.0\.0\.1:(\d+)/\?url=rerun%2Bhttp%3A%2F%2F127\.0\.0\.1%3A(\d+)%2Fproxy)")


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    """Six objects in three views, with false detections (some give no object)."""
    scene = make_scene(5, n_objects=6, n_views=3, noise_px=0.5, false_rate=0.3, width=320, height=240)
    return write_scene(scene, tmp_path_factory.mktemp("scene"), images="blank")


def _args(d: Path, out: Path, *extra: str) -> list[str]:
    return ["--views", str(d), "--poses", str(d / "poses.json"), "--detections", str(d / "detections.json"),
            "--out", str(out), "--quiet", *extra]


def _rgba(packed: int) -> tuple[int, int, int, int]:
    return ((packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255, packed & 255)


def _recorded(path: Path) -> dict[str, dict[str, list]]:
    """entity -> column -> first row, over every chunk."""
    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        for f in batch.schema:
            out.setdefault(chunk.entity_path, {})[f.name] = batch.column(f.name).to_pylist()[0]
    return out


def _column(cols: dict[str, list], suffix: str):
    return next(v for k, v in cols.items() if k.endswith(suffix))


# ----------------------------------------------------------------------------- the recording


def test_2d_ellipses_take_their_objects_colour_and_the_table_is_logged(scene_dir, tmp_path):
    out = tmp_path / "out"
    assert main(_args(scene_dir, out)) == 0
    doc = json.loads((out / "ellipsoids.json").read_text())
    dets = json.loads((out / "detections.json").read_text())
    owner = {(n, k): o["id"] for o in doc["ellipsoids"] for n, k in o["detections"]}
    unlocalized = {(n, k) for u in doc["unlocalized"] for n, k in u["detections"]}
    assert doc["ellipsoids"] and unlocalized, "the scene must have both (change the seed otherwise)"
    rec = _recorded(out / "recording.rrd")
    checked = 0
    for view in dets["views"]:
        name = view["image"]
        cols = rec["/" + rerun_log.camera_entity(name) + "/image/detections"]
        colours = [_rgba(c) for c in _column(cols, "LineStrips2D:colors")]
        labels = _column(cols, "LineStrips2D:labels")
        assert len(colours) == len(view["detections"])
        for k, c in enumerate(colours):
            if (name, k) in owner:
                assert c[:3] == tuple(rerun_log.object_colors([owner[name, k]])[0]), (name, k)
                assert labels[k] == f"#{owner[name, k]}"
            else:
                assert (name, k) in unlocalized
                assert c[:3] == rerun_log.UNLOCALIZED_COLOR and labels[k] == ""
            checked += 1
    assert checked == sum(len(v["detections"]) for v in dets["views"])
    table = _column(rec["/" + rerun_log.REPORT_ENTITY], "TextDocument:text")
    assert table == [recording_markdown((out / "report.md").read_text())]
    for o in doc["ellipsoids"]:
        assert f"| {o['id']} | " in table[0]
    assert "![" not in table[0]


def test_recording_markdown_drops_only_the_image_link():
    text = "# Fruit found\n\npara\n\n![fruit sizes](fruit_sizes.png)\n\n| id |\n|---|\n| 0 |\n"
    assert recording_markdown(text) == "# Fruit found\n\npara\n\n\n| id |\n|---|\n| 0 |\n"


# ----------------------------------------------------------------------------- --spawn


def _no_work(*a, **k):
    raise AssertionError("work started before the viewer pre-flight")


def test_spawn_without_display_fails_first_with_one_line_and_writes_nothing(scene_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(fusion.localize, "load_poses", _no_work)
    monkeypatch.setattr(fusion.localize, "run_detector", _no_work)
    out = tmp_path / "out"
    args = ["--views", str(scene_dir), "--poses", str(scene_dir / "poses.json"), "--out", str(out), "--spawn"]
    t0 = time.perf_counter()
    assert main(args) == 2
    assert time.perf_counter() - t0 < 2.0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("localize: error: --spawn: no display"), err
    assert not out.exists()


@pytest.mark.parametrize("flag", ["--spawn", "--serve"])
def test_missing_viewer_executable_fails_first(scene_dir, tmp_path, monkeypatch, capsys, flag):
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(fusion.viewer, "rerun_binary", lambda: None)
    monkeypatch.setattr(fusion.localize, "load_poses", _no_work)
    assert main(_args(scene_dir, tmp_path / "out", flag)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        f"localize: error: {flag}: the Rerun viewer executable was not found"), err
    assert not (tmp_path / "out").exists()


def _fake_viewer(tmp_path: Path, body: str) -> Path:
    exe = tmp_path / "fake_rerun"
    exe.write_text(f"#!/bin/sh\n{body}\n")
    exe.chmod(0o755)
    return exe


def test_spawn_opens_the_finished_recording(scene_dir, tmp_path, monkeypatch, capsys):
    argv_file = tmp_path / "argv.txt"
    exe = _fake_viewer(tmp_path, f'printf "%s\\n" "$@" > {argv_file}\nsleep 3')
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(fusion.viewer, "rerun_binary", lambda: str(exe))
    out = tmp_path / "out"
    assert main(_args(scene_dir, out, "--spawn")) == 0
    assert argv_file.read_text().splitlines() == ["--bind", "127.0.0.1", "--port", "auto", str(out / "recording.rrd")]
    assert (out / "recording.rrd").is_file()
    assert "viewer exited" not in capsys.readouterr().err


def test_spawned_viewer_that_dies_at_once_is_reported(scene_dir, tmp_path, monkeypatch, capsys):
    exe = _fake_viewer(tmp_path, 'echo "no Vulkan adapter found" >&2\nexit 3')
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(fusion.viewer, "rerun_binary", lambda: str(exe))
    assert main(_args(scene_dir, tmp_path / "out", "--spawn")) == 0
    err = capsys.readouterr().err
    assert "the Rerun viewer exited at once (status 3: no Vulkan adapter found)" in err


# ----------------------------------------------------------------------------- --serve


def _children(pid: int) -> list[int]:
    """Every descendant of ``pid`` (from /proc/*/stat)."""
    parent = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parent[int(stat.parent.name)] = int(fields[1])
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").glob("*"):
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    return inodes


def _address(hex_addr: str) -> str:
    raw = bytes.fromhex(hex_addr)
    words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))  # each 32-bit word is little-endian
    return str(ipaddress.ip_address(words))


def _listening(pids: list[int]) -> set[tuple[str, int]]:
    """(address, port) of every TCP socket in LISTEN state owned by ``pids``."""
    inodes = set().union(*(_socket_inodes(p) for p in pids))
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not Path(table).exists():
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:
                addr, port = f[1].split(":")
                out.add((_address(addr), int(port, 16)))
    return out


def _ctrl_c_as_in_a_terminal() -> None:
    """In the child: SIGINT as a terminal delivers it. pytest-xdist workers ignore SIGINT, and a Python started
    with SIGINT ignored keeps ignoring it (no KeyboardInterrupt), which is not what a user at a terminal has."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start_serving(scene_dir: Path, out: Path) -> tuple[subprocess.Popen, list[str], threading.Event]:
    """``localize --serve`` in a subprocess; its stderr lines are collected in the background."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "fusion.localize", *_args(scene_dir, out, "--serve")], cwd=ROOT,
                            env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True,
                            preexec_fn=_ctrl_c_as_in_a_terminal)
    lines: list[str] = []
    seen = threading.Event()

    def read() -> None:
        for line in proc.stderr:
            lines.append(line)
            if URL_RE.search(line):
                seen.set()

    threading.Thread(target=read, daemon=True).start()
    return proc, lines, seen


def _url(proc: subprocess.Popen, lines: list[str], seen: threading.Event, timeout: float = 180.0) -> re.Match:
    if not seen.wait(timeout):
        proc.kill()
        pytest.fail(f"no URL printed: {''.join(lines)}")
    return next(m for m in map(URL_RE.search, lines) if m)


def _fetch(url: str) -> tuple[int, bytes]:
    with urllib.request.urlopen(url, timeout=20) as r:
        return r.status, r.read(2000)


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads the socket tables of /proc (Linux)")
def test_two_serve_runs_at_once_listen_on_loopback_only_and_stop_on_ctrl_c(scene_dir, tmp_path):
    runs = [_start_serving(scene_dir, tmp_path / f"out{i}") for i in range(2)]
    try:
        matches = [_url(*r) for r in runs]
        ports = [(int(m.group(2)), int(m.group(3))) for m in matches]
        assert len({p for pair in ports for p in pair}) == 4, ports  # free ports, none shared
        for (proc, _, _), (web, grpc) in zip(runs, ports):
            listening = _listening([proc.pid, *_children(proc.pid)])
            assert ("127.0.0.1", web) in listening and ("127.0.0.1", grpc) in listening, listening
            assert {addr for addr, _ in listening} == {"127.0.0.1"}, listening  # nothing on 0.0.0.0 or ::
        for m in matches:
            status, body = _fetch(m.group(1))
            assert status == 200 and b"<html" in body.lower()
        for proc, _, _ in runs:
            proc.send_signal(signal.SIGINT)
        for proc, lines, _ in runs:
            assert proc.wait(180) == 0, "".join(lines)  # generous: a loaded CI machine is slow to stop the servers
        for web, grpc in ports:
            assert not fusion.viewer.is_listening(web) and not fusion.viewer.is_listening(grpc)
    finally:
        for proc, _, _ in runs:
            for child in _children(proc.pid):
                os.kill(child, signal.SIGKILL)
            proc.kill()
            proc.wait()


def test_free_loopback_ports_are_distinct_and_bindable():
    import socket

    ports = fusion.viewer.free_loopback_ports(3)
    assert len(set(ports)) == 3
    for p in ports:
        with socket.socket() as s:
            s.bind(("127.0.0.1", p))
    assert fusion.viewer.web_viewer_url(8000, 9000) == \
        "http://127.0.0.1:8000/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9000%2Fproxy"
