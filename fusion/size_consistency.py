"""Size consistency: a two-view object much larger than the scene's well-seen objects is doubted.

Two ellipses of *different* fruit, each seen in one view only, pair up whenever their viewing rays
pass close to each other and the sizes they imply at that depth agree: a sphere at the rays' meeting
point projects onto both, so the two views cannot refute the pair (the epipolar-tangency test of
:mod:`fusion.verification` passes for round fruit). A third view could, but in a three-view setting
it often shows neither fruit (leaves), and :mod:`fusion.negative_evidence` needs two such views. The
size can: the pair's meeting point lies off the fruit, and the radius it implies (apparent size x
depth) then tends to come out larger than the fruit of the same scene that three or more views
fix. Measured on validation scenes (``scripts/eval_3d.py``, the track kinds of its tables): the
two-view objects fused from another object's detection (*foreign*) or matched to no fruit were
larger than the scene's median well-seen object (median log-ratio +0.07 to +0.08), the correctly
fused ones were not (-0.02 to -0.03).

:func:`oversized_two_view_objects` flags the two-view objects whose mean radius exceeds
``MAX_TWO_VIEW_SIZE_RATIO`` x the median mean radius of the objects fused from at least three
detections, when there are at least ``MIN_REFERENCE_OBJECTS`` of those (otherwise nothing is
flagged: no reference), and whose two ellipses the refined ellipsoid does not fit exactly (its
reprojection RMS above ``MIN_MISFIT_REL`` x the detections' mean radius ``sqrt(a b)``): a larger
fruit seen with exact ellipses in two views fits them to the pixel and is kept, a pair of ellipses of
two different fruit never quite does. With a detector's noise nearly every two-view object misses
by more than that, so there the size decides. How the values were chosen:
``results/val3d/two_view_size_check.md``.

It assumes the objects of one scene are of a similar size (one crop, one cultivar). Where they are
not (a melon among cherries), turn it off (``localize --two-view-size-ratio 0``).

Units: those of the scene (metres, or a scale-free reconstruction's own): only ratios are compared.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from quadric_slam.ellipsoid import Ellipsoid

MAX_TWO_VIEW_SIZE_RATIO = 1.15
"""A two-view object whose mean radius exceeds this x the reference (median) radius is doubted."""
MIN_REFERENCE_OBJECTS = 2
"""Objects fused from >= 3 detections needed for a reference radius (fewer: no object is doubted)."""
MIN_MISFIT_REL = 0.02
"""Only a two-view object whose reprojection RMS exceeds this x its detections' mean radius is doubted."""


def mean_radius(ellipsoid: Ellipsoid) -> float:
    """The mean of the three semi-axes, in the scene's units."""
    return float(np.mean(ellipsoid.radii))


def oversized_two_view_objects(ellipsoids: Sequence[Ellipsoid], n_detections: Sequence[int],
                               misfit_rel: Sequence[float], max_ratio: float = MAX_TWO_VIEW_SIZE_RATIO,
                               min_reference: int = MIN_REFERENCE_OBJECTS,
                               min_misfit_rel: float = MIN_MISFIT_REL) -> tuple[np.ndarray, float | None]:
    """``(flags, reference)``: per object, True for a two-detection object whose mean radius exceeds
    ``max_ratio`` x ``reference`` and whose ``misfit_rel`` (reprojection RMS / the detections' mean radius
    ``sqrt(a b)``, both pixels) exceeds ``min_misfit_rel``; ``reference`` is the median mean radius (the scene's
    units) of the objects with >= 3 detections (None, and no flag, when there are fewer than ``min_reference``)."""
    radii = np.array([mean_radius(e) for e in ellipsoids], float)
    counts = np.asarray(n_detections, np.int64)
    well_seen = radii[counts >= 3]
    if len(well_seen) < max(1, min_reference):
        return np.zeros(len(radii), bool), None
    reference = float(np.median(well_seen))
    misfit = np.asarray(misfit_rel, float)
    return (counts == 2) & (radii > max_ratio * reference) & (misfit > min_misfit_rel), reference
