"""Error types shared by every layer.

A user's mistake in an input file raises :class:`InputError` (the command-line
tools turn it into exit status 2); its message names the file, the entry and
the field, e.g. ``poses.json: views[2].camera_to_world: not a rotation``.
"""
from __future__ import annotations

from collections.abc import Callable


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


#: set this environment variable to 1 to see the traceback of an internal error
DEBUG_ENV = "ELLIPSE_RCNN_DEBUG"


def report_internal_error(prog: str, exc: BaseException) -> int:
    """Print one line for a fault of our own (not the user's), with the traceback only when
    ``ELLIPSE_RCNN_DEBUG=1``; returns exit status 1."""
    import os
    import sys
    import traceback

    first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
    print(f"{prog}: internal error: {type(exc).__name__}{': ' + first if first else ''} "
          f"(please report it; {DEBUG_ENV}=1 shows the traceback)", file=sys.stderr)
    if os.environ.get(DEBUG_ENV) == "1":
        traceback.print_exception(exc)
    return 1


def run_command(prog: str, body: Callable[[], int], *, error_prefix: str = "error: ",
                failures: tuple[type[Exception], ...] = ()) -> int:
    """Run a command's ``body`` and turn what it raises into the project's exit statuses.

    ``body()`` returns the exit status. An :class:`InputError` (the user's mistake) prints one line,
    ``{error_prefix}{message}``, and gives 2; an exception of a type in ``failures`` (a run that failed
    in a way the user can act on, e.g. a training run that diverged) prints the same line and gives 1;
    Ctrl-C prints ``{prog}: interrupted`` and gives 130; anything else is a fault of our own
    (:func:`report_internal_error`: one line, exit status 1)."""
    import sys

    try:
        return body()
    except InputError as exc:
        print(f"{error_prefix}{exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except failures as exc:
        print(f"{error_prefix}{exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # a fault of our own: one line (the traceback with ELLIPSE_RCNN_DEBUG=1)
        return report_internal_error(prog, exc)


def check_output_file(path: str, flag: str, *, folder_checked: bool = False) -> None:
    """InputError unless ``path`` can be written as a file: not a folder, its folder exists (or can be
    made below an existing writable folder) and is writable. Run before any work starts.

    ``folder_checked``: the folder was checked already (a file that goes with an output folder checked by
    :func:`check_output_dir`): only the not-a-folder test, no second write probe."""
    from pathlib import Path

    p = Path(path)
    if p.is_dir():
        raise InputError(str(p), None, None, f"{flag} names a folder, not a file")
    if not folder_checked:
        check_output_dir(p.parent, flag)  # outputs are replaced by rename, so the folder must be writable


def check_output_dir(path, flag: str, *, beside: bool = False) -> None:
    """InputError unless folder ``path`` exists and is writable, or can be created: its nearest existing
    ancestor is a writable folder (not a file).

    ``beside``: the folder's outputs are staged next to it and moved into place (``localize``'s output set),
    so its parent must be writable too. Each distinct folder is probed once (for an ``--out`` not yet made,
    the folder and its parent come down to the same existing ancestor)."""
    import os
    from pathlib import Path

    p = Path(os.path.abspath(path))
    if p.exists() and not p.is_dir():
        raise InputError(str(path), None, None, f"{flag}: exists and is not a folder")
    probed: list[Path] = []
    for folder in (p, p.parent) if beside else (p,):
        q = folder
        while not q.exists():
            q = q.parent
        if not q.is_dir():
            raise InputError(str(path), None, None, f"{flag}: {str(q)!r} is a file, so the folder cannot be made")
        if q not in probed:
            _probe_writable(q, path, flag)
            probed.append(q)


def _probe_writable(folder, path, flag: str) -> None:
    """Create and remove a file in ``folder``: the only test that also holds for root, immutable folders
    and read-only filesystems (``os.access`` says yes to root everywhere)."""
    import os
    import tempfile

    try:
        fd, probe = tempfile.mkstemp(prefix=".write-probe.", dir=folder)
    except OSError as exc:
        raise InputError(str(path), None, None,
                         f"{flag}: {str(folder)!r} is not writable ({exc.strerror or exc})") from None
    os.close(fd)
    os.unlink(probe)
