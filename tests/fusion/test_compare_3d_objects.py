"""scripts/compare_3d_objects.py: the per-object comparison of two eval_3d results."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def write_results(path: Path, objects: list[tuple[int, str, float, float]]) -> Path:
    """One setting, row 1, objects ``(gt_id, kind, position cm, long axis deg)``; pears are elongated."""
    report = {"objects": [{"gt_id": g, "kind": k, "position_error_cm": p, "size_error_percent": 5.0,
                           "long_axis_error_deg": a} for g, k, p, a in objects],
              "by_kind": {"pear": {"elongated": True}, "apple": {"elongated": False}}}
    rows = [{"settings": []}, {"settings": [{"setting": "s0", "report": report}]}]
    path.write_text(json.dumps({"rows": rows}))
    return path


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "compare_3d_objects.py"), *args],
                          capture_output=True, text=True, cwd=ROOT)


def test_compares_the_shared_objects_and_scores_the_long_axis_of_elongated_kinds_only(tmp_path):
    before = write_results(tmp_path / "a.json",
                           [(0, "pear", 1.0, 30.0), (1, "apple", 2.0, 80.0), (2, "pear", 4.0, 9.0)])
    after = write_results(tmp_path / "b.json",
                          [(0, "pear", 0.5, 10.0), (1, "apple", 1.0, 5.0), (3, "apple", 3.0, 1.0)])
    r = run(str(before), str(after))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == "matched: 3 before, 3 after, 2 by both"
    assert "position_error_cm (2 objects): mean 1.500 -> 0.750" in r.stdout
    assert "long_axis_error_deg (1 objects): mean 30.000 -> 10.000" in r.stdout  # the apple's is left out
    assert "before only: 1 objects, mean position error 4.00 cm" in r.stdout
    assert "after only: 1 objects, mean position error 3.00 cm" in r.stdout


def test_a_file_that_is_not_an_eval_3d_result_is_named_in_one_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"rows": [{}]}))
    r = run(str(bad), str(bad))
    assert r.returncode != 0 and str(bad) in r.stderr and "Traceback" not in r.stderr
