"""The weak-detection score of the association: its default, importable without GTSAM.

Used by :class:`fusion.association.AssociationConfig` (``seed_min_score``) and by :mod:`fusion.localize` to
build its parser (``--seed-min-score``) without loading the association's GTSAM-backed verification.
"""

SEED_MIN_SCORE = 0.2
"""Detections scoring below this are weak: they join objects, never seed them. Chosen on the four
validation scene sets (data/val3d_{512,128}, seed 7, and data/val3d8_{512,128}, seed 8: 357 fruit seen
in all 3 views; localize's score threshold 0.1) for two detectors, the shipped soup of stages 8 and 9
and a candidate soup of stages 8-11 (results/val3d/seed_min_score/README.md): 0.2 finds 343 and 343 of
the 357 with 27 and 22 false objects, where 0.4 (the default before, chosen with an older detector and
calibration) found 326 and 331 with 19 and 15, and 0.25 / 0.3 find fewer with as many false objects."""
