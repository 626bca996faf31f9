"""scripts/eval_3d.py: the matched objects split by what their detections are (clean / foreign / unmatched),
so the 3D table says how much of the position error is association."""
import dataclasses
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))
import eval_3d  # noqa: E402
from eval import fruit_scenes  # noqa: E402


def test_track_kind():
    assert eval_3d.track_kind(4, [4, 4, 4]) == "clean"
    assert eval_3d.track_kind(4, [4, 4, 7]) == "foreign"
    assert eval_3d.track_kind(4, [4, -1, 7]) == "foreign"  # another object's detection outranks a false one
    assert eval_3d.track_kind(4, [4, -1]) == "unmatched"
    assert eval_3d.track_kind(4, [7, 7]) == "foreign"


def _setting(objects: list[tuple[int, str, float, list[int]]]) -> dict:
    """One setting: matched objects ``(id = gt id, kind, position error cm, detections' GT ids)``."""
    report = {"objects": [{"id": i, "gt_id": i, "kind": k, "position_error_cm": p, "size_error_percent": 2 * p,
                           "rotation_error_deg": 10.0, "long_axis_error_deg": 10 * p} for i, k, p, _ in objects],
              "n_ground_truth": len(objects), "n_estimated": len(objects), "n_matched": len(objects),
              "false_objects": []}
    return {"setting": "s", "n_views": 3, "n_detections": 0, "n_localizable_gt": len(objects),
            "n_localizable_matched": len(objects), "n_all_views_gt": len(objects),
            "n_all_views_matched": len(objects), "n_matched_seen_in_fewer": 0, "n_false": 0, "pipeline_s": 0.0,
            "assoc_correct": 0, "assoc_placed": 1, "assoc_associable": 1,
            "gt_kinds_ratio": [[k, 0.7 if k == "pear" else 0.95] for _, k, _, _ in objects],
            "object_detections": [[i, len(g)] for i, _, _, g in objects],
            "object_track_gt": [[i, g] for i, _, _, g in objects], "report": report}


def test_the_summary_pools_each_kind_and_its_share_of_the_position_error():
    settings = [_setting([(0, "pear", 0.5, [0, 0, 0]), (1, "apple", 1.5, [1, 1]), (2, "pear", 6.0, [2, 0]),
                          (3, "pear", 2.0, [3, -1])])]
    s = eval_3d.summarise(settings)
    t = s["by_track_kind"]
    assert (t["clean"]["n"], t["foreign"]["n"], t["unmatched"]["n"]) == (2, 1, 1)
    assert t["clean"]["position_error_cm"] == pytest.approx(1.0)
    assert t["foreign"]["position_error_share"] == pytest.approx(6.0 / 10.0)
    assert t["clean"]["elongated_long_axis_error_deg"] == pytest.approx(5.0)  # the pear only, not the apple
    doc = {"command": "c", "weights_sha256": {}, "n_settings": 1,
           "rows": [{"label": "row", "summary": s, "settings": settings}]}
    md = eval_3d.markdown(doc)
    assert "Where the position error comes from" in md
    assert "| row | 2 / 1.00 / 2.0 / 5.0 / 20 % | 1 / 6.00 / 12.0 / 60.0 / 60 % | 1 / 2.00 / 4.0 / 20.0 / 20 % |" in md


def test_an_older_result_without_track_labels_gives_no_breakdown():
    settings = [_setting([(0, "pear", 0.5, [0, 0])])]
    del settings[0]["object_track_gt"]
    s = eval_3d.summarise(settings)
    assert s["by_track_kind"] == {}
    doc = {"command": "c", "weights_sha256": {}, "n_settings": 1, "rows": [{"label": "row", "summary": s}]}
    assert "Where the position error comes from" not in eval_3d.markdown(doc)


def test_a_wrong_known_association_is_a_foreign_track_with_the_large_error(tmp_path):
    """Exact GT ellipses with known object ids, two of them swapped in one view: those two objects are fused
    from another object's ellipse (foreign, centimetres off), every other one is clean (exact)."""
    assert fruit_scenes.main(["--out", str(tmp_path), "--only-3d", "--scenes-3d", "1", "--views-3d", "3",
                              "--views-3d-10", "0", "--seed", "5"]) == 0
    root = tmp_path / "scenes3d_3view"
    setting = eval_3d.list_settings(root)[0]
    seen = eval_3d.seen_in_views(root)[setting.name]
    in_all = sorted(i for i, views in seen.items() if len(views) == 3)
    assert len(in_all) >= 2
    swap = {in_all[0]: in_all[1], in_all[1]: in_all[0]}

    def known_ids(dets, cameras, gt):
        out = {}
        last = list(cameras)[-1]
        for name in cameras:
            ids = [r.id for r in gt if name in seen.get(r.id, ())]  # the order gt_ellipse_detections lists them
            out[name] = [dataclasses.replace(d, object_id=swap.get(i, i) if name == last else i)
                         for d, i in zip(dets[name], ids)]
        return out

    r = eval_3d.evaluate_setting(setting, "gt", True, None, None, seen, None, transform=known_ids)
    kinds = eval_3d._by_track_kind([r], [])
    errors = {o["gt_id"]: o["position_error_cm"] for o in r["report"]["objects"]}
    members = {i: g for i, g in r["object_track_gt"]}
    for gid in swap:
        assert eval_3d.track_kind(gid, members[gid]) == "foreign"
        assert errors[gid] > 0.5
    assert kinds["foreign"]["n"] == 2
    assert kinds["clean"]["n"] == len(errors) - 2
    assert kinds["clean"]["position_error_cm"] < 0.05
    assert kinds["foreign"]["position_error_share"] > 0.9
