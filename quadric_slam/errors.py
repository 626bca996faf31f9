"""Error types shared by every layer.

A user's mistake in an input file raises :class:`InputError` (the command-line
tools turn it into exit status 2); its message names the file, the entry and
the field, e.g. ``poses.json: views[2].camera_to_world: not a rotation``.
"""
from __future__ import annotations


class InputError(ValueError):
    """Bad user input: names the file, the entry and the field."""

    def __init__(self, file: str, entry: str | None, field: str | None, problem: str):
        self.file = str(file)
        self.entry = entry
        self.field = field
        self.problem = problem
        where = ".".join(p for p in (entry, field) if p)
        super().__init__(f"{self.file}: {where}: {problem}" if where else f"{self.file}: {problem}")


class GeometryError(ValueError):
    """A geometric configuration with no valid answer (e.g. an ellipsoid behind the camera)."""


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (argparse turns the ``ArgumentTypeError`` into exit status 2)."""
    import argparse
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value
