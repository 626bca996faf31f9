"""eval/association_metrics.py: each localized object's detection labels, and the detection-level association
precision / recall built on them."""
from types import SimpleNamespace

import numpy as np

from eval.association_metrics import association_precision_recall, object_track_labels


def result(objects: list[tuple[int, list[tuple[str, int]]]], unlocalized=()) -> SimpleNamespace:
    return SimpleNamespace(objects=[SimpleNamespace(id=i, detections=d) for i, d in objects],
                           unlocalized=[SimpleNamespace(detections=d, reason=r) for d, r in unlocalized])


TRUTH = {"a": np.array([0, 1, -1]), "b": np.array([1, 0, 2]), "c": np.array([0, 2])}


def test_each_object_lists_the_gt_object_of_each_of_its_detections():
    res = result([(7, [("a", 0), ("b", 1), ("c", 0)]), (3, [("a", 1), ("b", 0), ("c", 1)]), (5, [("a", 2), ("b", 2)])])
    assert object_track_labels(res, TRUTH) == [(7, [0, 0, 0]), (3, [1, 1, 2]), (5, [-1, 2])]


def test_precision_counts_only_the_majority_object_of_the_largest_track_of_each_label():
    # object 7: three detections of GT 0; object 3: two of GT 1 and one of GT 2; object 5: a false one and GT 2
    res = result([(7, [("a", 0), ("b", 1), ("c", 0)]), (3, [("a", 1), ("b", 0), ("c", 1)]), (5, [("a", 2), ("b", 2)])])
    correct, placed, associable = association_precision_recall(res, TRUTH)
    assert placed == 8
    # GT 0: 3 (object 7); GT 1: 2 (object 3's majority; its GT 2 detection is not correct); GT 2: 1 (object 5,
    # whose other detection is false)
    assert correct == 3 + 2 + 1
    assert associable == 3 + 2 + 2  # every GT object with detections in at least two views
