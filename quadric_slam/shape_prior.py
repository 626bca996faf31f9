"""The shape prior on an ellipsoid's log-radii (the model is described in :mod:`quadric_slam.graph`).

Kept apart from the graph so that parsing a command-line prior does not import GTSAM.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ShapePrior:
    """A weak Gaussian prior on an object's log-radii (see the module docstring for the model).

    ``radius_m``: the typical (geometric-mean) radius, metres. ``size_sigma``: 1-sigma of the mean
    log-radius (dimensionless; 0.7 is a factor 2 in size). ``shape_sigma``: 1-sigma of each log-radius
    about the mean (0.3: an axis 35 % longer or shorter than the mean at 1 sigma). ``max_aspect``:
    the largest / smallest radius still plausible for such objects; callers re-solve an object with
    the prior when its free solution goes beyond it (:mod:`fusion.pipeline`).
    The default is fruit (apples to mangoes: radii 3-5 cm, aspect up to about 1.6).
    """

    radius_m: float = 0.04
    size_sigma: float = 0.7
    shape_sigma: float = 0.3
    max_aspect: float = 3.0

    def __post_init__(self) -> None:
        for name in ("radius_m", "size_sigma", "shape_sigma"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"shape prior {name} must be a positive number, got {v}")
        if not (math.isfinite(self.max_aspect) and self.max_aspect >= 1):
            raise ValueError(f"shape prior max_aspect must be at least 1, got {self.max_aspect}")

    @property
    def mean(self) -> np.ndarray:
        """The prior mean of the log-radii (3,): ``log(radius_m) 1``."""
        return np.full(3, math.log(self.radius_m))

    def covariance(self) -> np.ndarray:
        """``Sigma`` (3x3) of the log-radii: ``size_sigma^2 J + shape_sigma^2 (I - J)``, ``J = 1 1^T / 3``.

        ``J`` projects onto the mean direction (``m = 1^T s / 3``, so ``var(m) = size_sigma^2`` needs
        ``var(1^T s / sqrt 3) = 3 size_sigma^2``: the first term is ``3 size_sigma^2 J``), ``I - J`` onto
        the shape subspace.
        """
        j = np.full((3, 3), 1.0 / 3.0)
        return 3.0 * self.size_sigma**2 * j + self.shape_sigma**2 * (np.eye(3) - j)

    def factor(self, log_radii_key: int):
        """The prior as a GTSAM factor (``gtsam.PriorFactorVector``) on the ``log_radii_key`` Vector3."""
        import gtsam  # here, so that the command line can build a prior without loading GTSAM

        return gtsam.PriorFactorVector(log_radii_key, self.mean,
                                       gtsam.noiseModel.Gaussian.Covariance(self.covariance()))

    def plausible(self, radii: np.ndarray) -> bool:
        """True when the radii (m) are finite and positive with largest / smallest within ``max_aspect``."""
        r = np.asarray(radii, float)
        return bool(np.all(np.isfinite(r)) and r.min() > 0 and r.max() <= self.max_aspect * r.min())
