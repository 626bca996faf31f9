"""Validators of single JSON values, shared by every file reader (scene files, COCO sets, predictions).

Each takes the value and where it came from (``file``, ``entry``, ``field``) and returns the checked
Python value or raises :class:`~quadric_slam.errors.InputError` with a one-line reason. Numbers are
range-checked so that no later ``float()``, ``numpy`` or ``int64`` conversion can overflow: a
400-digit integer is an input error here, not an ``OverflowError`` in the middle of the work.
"""
from __future__ import annotations

import json
import math
from typing import Any

from .errors import InputError

#: the largest magnitude accepted for any number in the files (metres, pixels, scores...)
MAX_ABS_NUMBER = 1e15
#: ids must lie in [-MAX_ID, MAX_ID]: they are stored as int64 and may be compared as floats
MAX_ID = 2**53


def is_number(x: Any) -> bool:
    """A JSON number (int or float, not bool)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def short_repr(value: Any) -> str:
    """At most 40 characters of ``value`` as JSON (a huge integer is described by its digit count)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**30:
        return f"an integer of {len(str(abs(value)))} digits"
    try:
        return json.dumps(value)[:40]
    except (TypeError, ValueError):
        return repr(value)[:40]


def number(value: Any, file: str, entry: str | None, field: str | None, *, positive: bool = False) -> float:
    """A finite number with ``|x| <= MAX_ABS_NUMBER`` (and ``> 0`` when ``positive``) as float."""
    if not is_number(value):
        raise InputError(file, entry, field, f"must be a number, got {short_repr(value)}")
    if isinstance(value, int) and abs(value) > MAX_ABS_NUMBER:
        raise InputError(file, entry, field, f"is out of range (|x| <= {MAX_ABS_NUMBER:g}), got {short_repr(value)}")
    if not math.isfinite(value):
        raise InputError(file, entry, field, f"must be finite, got {value}")
    if abs(value) > MAX_ABS_NUMBER:
        raise InputError(file, entry, field, f"is out of range (|x| <= {MAX_ABS_NUMBER:g}), got {value:g}")
    if positive and value <= 0:
        raise InputError(file, entry, field, f"must be positive, got {value:g}")
    return float(value)


def integer(value: Any, file: str, entry: str | None, field: str | None) -> int:
    """A whole number (an integral float is accepted) with ``|x| <= MAX_ID``."""
    if not is_number(value) or (isinstance(value, float) and (not math.isfinite(value) or value != int(value))):
        raise InputError(file, entry, field, f"must be an integer, got {short_repr(value)}")
    if abs(value) > MAX_ID:
        raise InputError(file, entry, field, f"is out of range (|id| <= 2^53), got {short_repr(value)}")
    return int(value)


def json_id(value: Any, file: str, entry: str | None, field: str | None) -> int | str:
    """A COCO id: an integer within ``MAX_ID`` or a string."""
    if isinstance(value, str):
        return value
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(file, entry, field, f"must be an integer or string id, got {short_repr(value)}")
    return integer(value, file, entry, field)
