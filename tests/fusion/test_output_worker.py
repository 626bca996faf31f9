"""``localize``'s output worker (fusion/output_worker.py): the recording and the size plot written by a helper
process are the files ``localize`` writes itself; a failing job raises in the main process and leaves no
output; Ctrl-C is the main process's alone."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

import fusion.output_worker as output_worker
from eval.fusion_scenes import make_scene, write_scene
from fusion.localize import main
from fusion.output_worker import OutputWorker, worth_a_worker


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    scene = make_scene(3, n_objects=8, n_views=3, noise_px=0.5, false_rate=0.2, width=320, height=240)
    return write_scene(scene, tmp_path_factory.mktemp("scene"), images="blank")


def _run(d: Path, out: Path) -> int:
    return main(["--views", str(d), "--poses", str(d / "poses.json"), "--detections", str(d / "detections.json"),
                 "--gt", str(d / "gt.json"), "--out", str(out), "--quiet"])


def _entities(path: Path) -> dict[str, set[str]]:
    """entity -> the names of its columns, over every chunk of a recording."""
    out: dict[str, set[str]] = {}
    for chunk in RrdReader(path).stream():
        out.setdefault(chunk.entity_path, set()).update(f.name for f in chunk.to_record_batch().schema)
    return out


def test_only_large_runs_use_a_worker():
    small = {"a": np.zeros((480, 640, 3), np.uint8)}
    assert not worth_a_worker(output_worker.WORKER_MIN_DETECTIONS - 1, small)
    assert worth_a_worker(output_worker.WORKER_MIN_DETECTIONS, small)
    assert worth_a_worker(output_worker.WORKER_MIN_DETECTIONS, {"a": None})
    huge = {f"v{k}": np.zeros((3000, 4000, 3), np.uint8) for k in range(16)}  # 576 MB of photos
    assert not worth_a_worker(10 * output_worker.WORKER_MIN_DETECTIONS, huge)


def test_the_worker_writes_the_files_localize_writes_itself(scene_dir, tmp_path, monkeypatch):
    started = []
    real_start = OutputWorker.start.__func__

    def counting_start(cls):
        w = real_start(cls)
        started.append(w)
        return w

    assert _run(scene_dir, tmp_path / "inline") == 0
    assert not started
    monkeypatch.setattr(output_worker, "WORKER_MIN_DETECTIONS", 0)
    monkeypatch.setattr(OutputWorker, "start", classmethod(counting_start))
    assert _run(scene_dir, tmp_path / "worker") == 0
    assert len(started) == 1 and started[0] is not None
    assert started[0]._process.poll() is not None  # closed when the run ended
    inline, worker = tmp_path / "inline", tmp_path / "worker"
    assert sorted(p.name for p in inline.iterdir()) == sorted(p.name for p in worker.iterdir())
    for name in ("fruit_sizes.png", "ellipsoids.json", "ellipsoids.ply", "report.md", "fruit.csv"):
        assert (inline / name).read_bytes() == (worker / name).read_bytes(), name
    # a recording holds a random id and times, so compare what it logs
    logged = _entities(worker / "recording.rrd")
    assert logged == _entities(inline / "recording.rrd")
    assert any(e.endswith("/detections") for e in logged) and "/world/ellipsoids" in logged


def test_a_failing_job_raises_in_the_main_process(tmp_path):
    (tmp_path / "a_file").write_text("not a folder")
    with OutputWorker() as w:
        w.submit("plot", path=tmp_path / "a_file" / "fruit_sizes.png", rows=[])
        with pytest.raises(OSError):
            w.wait()
        # the worker goes on: a later job runs
        w.submit("plot", path=tmp_path / "fruit_sizes.png", rows=[])
        w.wait()
    assert (tmp_path / "fruit_sizes.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(KeyError, match="no output job"):
        OutputWorker.submit(w, "email", to="nobody")


def test_a_failing_worker_leaves_no_output(scene_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(output_worker, "WORKER_MIN_DETECTIONS", 0)
    monkeypatch.setitem(output_worker.JOBS, "plot", ("os", "no_such_function"))
    out = tmp_path / "out"
    assert _run(scene_dir, out) == 1
    assert "internal error: AttributeError" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.iterdir())  # nothing written, no staging folder left


def test_ctrl_c_is_the_main_process_s(tmp_path):
    w = OutputWorker()
    try:
        # the terminal's SIGINT goes to the foreground process group: the worker is in a session of its own
        assert os.getsid(w._process.pid) != os.getsid(0)
        assert os.getpgid(w._process.pid) != os.getpgid(0)
        w.submit("plot", path=tmp_path / "p.png", rows=[])
        w.wait()
    finally:
        w.close()
    assert (tmp_path / "p.png").is_file() and w._process.returncode == 0


def test_a_worker_whose_main_process_is_gone_ends(tmp_path):
    w = OutputWorker()
    w._jobs.close()  # what the end of the main process does to the job pipe
    assert w._process.wait(30) == 0
    w._answers.close()


def test_closing_with_a_job_running_terminates_the_worker(tmp_path):
    w = OutputWorker()
    w.submit("plot", path=tmp_path / "p.png", rows=[{"diameter0_mm": 1.0, "diameter1_mm": 1.0,
                                                      "diameter2_mm": 1.0}] * 10)
    w.close()  # e.g. Ctrl-C in the main process while the worker draws
    assert w._process.poll() is not None
