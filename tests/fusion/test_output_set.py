"""localize's outputs are one set: staged beside --out and moved in one step; interruptions never mix sets."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fusion.output_set import OUTPUT_NAMES, remove_stale_staging, staged_output
from quadric_slam.errors import InputError
from quadric_slam.scene_io import check_detections_hash, file_sha256
from eval.fusion_scenes import make_scene, write_scene


def _staging_left(parent: Path) -> list[str]:
    return [p.name for p in parent.iterdir() if ".staging." in p.name]


def test_a_set_replaces_the_old_one_and_keeps_the_users_files(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.json").write_text("old")  # an output of the old set that the new one lacks
    (out / "ellipsoids.json").write_text("old")
    (out / "my_notes.txt").write_text("mine")
    with staged_output(out) as staged:
        (staged.dir / "ellipsoids.json").write_text("new")
        (staged.dir / "report.md").write_text("new")
        assert not (out / "report.md").exists()  # nothing visible before the block ends
    assert sorted(p.name for p in out.iterdir()) == ["ellipsoids.json", "my_notes.txt", "report.md"]
    assert (out / "ellipsoids.json").read_text() == "new" and (out / "my_notes.txt").read_text() == "mine"
    assert _staging_left(tmp_path) == []
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o777 & ~umask  # ordinary folder permissions, not mkdtemp's 0700


def test_a_failure_inside_changes_nothing(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "ellipsoids.json").write_text("old")
    with pytest.raises(RuntimeError):
        with staged_output(out) as staged:
            (staged.dir / "ellipsoids.json").write_text("half")
            raise RuntimeError("late failure")
    assert (out / "ellipsoids.json").read_text() == "old"
    assert _staging_left(tmp_path) == []
    with pytest.raises(RuntimeError):  # and no --out at all when there was none
        with staged_output(tmp_path / "fresh") as staged:
            (staged.dir / "report.md").write_text("half")
            raise RuntimeError("late failure")
    assert not (tmp_path / "fresh").exists() and _staging_left(tmp_path) == []


def test_files_outside_out_and_stale_staging(tmp_path):
    out = tmp_path / "out"
    dead = tmp_path / ".out.staging.999999999.abcd"  # a run killed with SIGKILL
    dead.mkdir()
    alive = tmp_path / f".out.staging.{os.getppid()}.abcd"  # a run still going
    alive.mkdir()
    with staged_output(out) as staged:
        (staged.dir / "report.md").write_text("x")
        staged.outside(tmp_path / "rec" / "r.rrd").write_text("rrd")
    assert (tmp_path / "rec" / "r.rrd").read_text() == "rrd" and (out / "report.md").is_file()
    assert not dead.exists() and alive.exists()
    remove_stale_staging(out)
    assert alive.exists()


@pytest.fixture(scope="module")
def big_scene(tmp_path_factory) -> Path:
    """A scene large enough that localize runs for seconds, with two detection files (two sets)."""
    d = tmp_path_factory.mktemp("big")
    write_scene(make_scene(8, n_objects=30, n_views=5, width=320, height=240, noise_px=0.3), d, images="blank")
    data = json.loads((d / "detections.json").read_text())
    for view in data["views"]:
        view["detections"] = view["detections"][: max(0, len(view["detections"]) - 3)]
    (d / "detections_b.json").write_text(json.dumps(data))
    return d


def _run(scene: Path, out: Path, dets: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "fusion.localize", "--views", str(scene), "--poses",
                             str(scene / "poses.json"), "--detections", str(scene / dets), "--out", str(out),
                             "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            # xdist workers ignore SIGINT
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _check_one_set(out: Path, allowed: set[str]) -> str:
    """``out`` holds one complete set: its ellipsoids point into its detections; returns that set's hash."""
    names = {p.name for p in out.iterdir()}
    assert {"detections.json", "ellipsoids.json", "report.md", "fruit.csv", "recording.rrd"} <= names <= OUTPUT_NAMES
    assert not [n for n in names if n.startswith(".")]
    check_detections_hash(out / "ellipsoids.json", out / "detections.json")
    h = file_sha256(out / "detections.json")
    assert h in allowed
    return h


@pytest.fixture(scope="module")
def complete_sets(big_scene, tmp_path_factory) -> tuple[dict[str, Path], float]:
    """Each detection file's complete output set, and the longest run time (s)."""
    sets, durations = {}, []
    for dets in ("detections.json", "detections_b.json"):
        out = tmp_path_factory.mktemp("complete") / "out"
        t0 = time.perf_counter()
        proc = _run(big_scene, out, dets)
        assert proc.wait(timeout=300) == 0, proc.stderr.read()
        durations.append(time.perf_counter() - t0)
        sets[dets] = out
    return sets, max(durations)


def test_interruptions_leave_the_old_set_or_the_new_one(big_scene, complete_sets, tmp_path):
    """SIGINT and SIGTERM at random points of a run over an old set: always one complete set after."""
    import shutil

    sets, duration = complete_sets
    hashes = {file_sha256(out / "detections.json") for out in sets.values()}
    out = tmp_path / "out"
    shutil.copytree(sets["detections.json"], out)
    rng = np.random.default_rng(4)
    for k, sig in enumerate([signal.SIGINT, signal.SIGTERM, signal.SIGINT]):
        proc = _run(big_scene, out, "detections_b.json" if k % 2 == 0 else "detections.json")
        time.sleep(float(rng.uniform(0.3, 1.1)) * duration)
        proc.send_signal(sig)
        code = proc.wait(timeout=300)
        err = proc.stderr.read()
        # 0: done before the signal; 130: interrupted; -SIG: killed while Python was starting or finishing
        assert code in (0, 130, -signal.SIGINT, -signal.SIGTERM), err
        assert "Traceback" not in err
        _check_one_set(out, hashes)
        assert _staging_left(tmp_path) == []


def test_detections_hash_is_checked(big_scene, complete_sets):
    out = complete_sets[0]["detections_b.json"]
    check_detections_hash(out / "ellipsoids.json", out / "detections.json")
    doc = json.loads((out / "ellipsoids.json").read_text())
    assert doc["detections_sha256"] == file_sha256(out / "detections.json")
    with pytest.raises(InputError, match="detections_sha256"):
        check_detections_hash(out / "ellipsoids.json", big_scene / "detections.json")
