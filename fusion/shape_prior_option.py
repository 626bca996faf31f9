"""The ``--shape-prior`` option: the default prior and its command-line form (no GTSAM import).

Used by :mod:`fusion.localize` to build its parser and by :mod:`fusion.pipeline` (which re-exports it).
"""
from __future__ import annotations

from quadric_slam.errors import InputError
from quadric_slam.shape_prior import ShapePrior

DEFAULT_SHAPE_PRIOR = ShapePrior()  # fruit: 4 cm, size sigma 0.7 (x2), shape sigma 0.3, plausible up to 3:1
SHAPE_PRIOR_MODES = ("auto", "always")


SHAPE_PRIOR_FIELDS = ("radius", "size_sigma", "shape_sigma", "max_aspect")


def parse_shape_prior(text: str, source: str = "--shape-prior") -> ShapePrior | None:
    """A :class:`ShapePrior` from its command-line form; ``off`` gives None.

    Forms: ``fruit`` (the default prior), ``off``, a bare radius in metres (``0.03``), or
    comma-separated ``key=value`` pairs over the fruit default, keys ``radius`` (m), ``size_sigma``,
    ``shape_sigma``, ``max_aspect`` (e.g. ``radius=0.05,max_aspect=2``). Raises
    :class:`quadric_slam.errors.InputError` naming ``source`` for anything else.
    """
    t = text.strip().lower()
    if t == "off":
        return None
    if t == "fruit":
        return DEFAULT_SHAPE_PRIOR
    values = {"radius": DEFAULT_SHAPE_PRIOR.radius_m, "size_sigma": DEFAULT_SHAPE_PRIOR.size_sigma,
              "shape_sigma": DEFAULT_SHAPE_PRIOR.shape_sigma, "max_aspect": DEFAULT_SHAPE_PRIOR.max_aspect}
    items = [x.strip() for x in t.split(",") if x.strip()]
    if not items:
        raise InputError(source, None, None, "expected 'fruit', 'off', a radius in metres or key=value pairs")
    for k, item in enumerate(items):
        key, sep, val = item.partition("=")
        if not sep:
            key, val = ("radius", key) if k == 0 else (key, "")
        if key not in SHAPE_PRIOR_FIELDS:
            raise InputError(source, None, key, f"unknown key (expected one of {', '.join(SHAPE_PRIOR_FIELDS)})")
        try:
            values[key] = float(val)
        except ValueError:
            raise InputError(source, None, key, f"expected a number, got {val!r}") from None
    try:
        return ShapePrior(values["radius"], values["size_sigma"], values["shape_sigma"], values["max_aspect"])
    except ValueError as exc:
        raise InputError(source, None, None, str(exc)) from None


def shape_prior_arg(text: str) -> ShapePrior | None:
    """argparse type for ``--shape-prior`` (:func:`parse_shape_prior`; argparse exits with status 2)."""
    import argparse

    try:
        return parse_shape_prior(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
