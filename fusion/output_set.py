"""``localize``'s outputs as one set: staged beside ``--out`` and moved into place in one step.

Every output of a run is written into a staging folder ``.OUT.staging.PID.XXXX`` next to ``--out``
(same filesystem). When all are written, :func:`commit` puts the set in place with the termination
signals held back:

1. entries of the old ``--out`` that are not ``localize`` outputs (a user's own files) move into the
   staging folder, so they survive;
2. the staging folder and ``--out`` are exchanged in one ``renameat2(RENAME_EXCHANGE)`` (Linux; a
   rename pair elsewhere), or the staging folder is renamed to ``--out`` when there was none;
3. a ``--rrd`` outside ``--out`` is renamed into place;
4. the old set, now in the staging path, is deleted.

So after an interruption (SIGINT, SIGTERM) or a failure at any point, ``--out`` holds the complete
earlier set or the complete new one, never a mix, and no staging folder is left (a run killed with
SIGKILL leaves one, which the next run removes: its PID is gone).
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import os
import re
import shutil
import signal
import tempfile
from collections.abc import Iterator
from pathlib import Path

#: every file ``localize`` writes into ``--out`` (a user's other files there are kept)
OUTPUT_NAMES = frozenset({"detections.json", "ellipsoids.json", "report.md", "report.json", "fruit.csv",
                          "fruit_sizes.png", "ellipsoids.ply", "recording.rrd"})
_STAGING = re.compile(r"^\.(?P<name>.+)\.staging\.(?P<pid>\d+)\.[^.]+$")
_HELD_SIGNALS = {signal.SIGINT, signal.SIGTERM} | ({signal.SIGHUP} if hasattr(signal, "SIGHUP") else set())
_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_staging(out: Path) -> None:
    """Delete staging folders of ``out`` left by runs that no longer exist (killed with SIGKILL)."""
    parent = out.parent
    if not parent.is_dir():
        return
    for entry in parent.iterdir():
        m = _STAGING.match(entry.name)
        if (m and m["name"] == out.name and entry.is_dir() and int(m["pid"]) != os.getpid()
                and not _pid_alive(int(m["pid"]))):
            shutil.rmtree(entry, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2``); False where the system cannot."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError, TypeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EPERM, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT / SIGTERM / SIGHUP arrive after the block, not inside it."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def commit(stage: Path, out: Path, external: dict[Path, Path] | None = None) -> None:
    """Put the staged set ``stage`` at ``out`` in one step (module docstring); ``external`` maps staged
    files to their places outside ``out`` (``--rrd``). Afterwards ``stage`` holds the old set or nothing."""
    with _signals_held():
        if out.is_dir():
            for entry in list(out.iterdir()):
                if entry.name not in OUTPUT_NAMES and not (stage / entry.name).exists():
                    os.rename(entry, stage / entry.name)  # the user's own files move with the new set
        for staged, target in (external or {}).items():
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(staged, target)
        if not out.exists():
            os.rename(stage, out)
        elif not _exchange(stage, out):
            old = stage.with_name(stage.name + ".old")
            os.rename(out, old)
            os.rename(stage, out)
            os.rename(old, stage)


class StagedSet:
    """The staging folder of one run (``dir``) and the staged files that go outside ``--out``."""

    def __init__(self, stage: Path):
        self.dir = stage
        self.external: dict[Path, Path] = {}

    def outside(self, target: str | os.PathLike) -> Path:
        """A staging path for a file that belongs at ``target`` outside ``--out`` (``--rrd``)."""
        staged = self.dir / f".external.{len(self.external)}.{Path(target).name}"
        self.external[staged] = Path(os.path.abspath(target))
        return staged


@contextlib.contextmanager
def staged_output(out: str | os.PathLike) -> Iterator[StagedSet]:
    """Yield a fresh :class:`StagedSet` beside ``out``; write every output into its ``dir`` (or at
    :meth:`StagedSet.outside` paths). When the block ends normally the set is committed to ``out``
    (:func:`commit`); on an exception nothing changes. The staging folder is always removed."""
    out = Path(os.path.abspath(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(out)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.staging.{os.getpid()}.", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(stage, 0o777 & ~umask)  # the folder becomes --out: ordinary permissions, not mkdtemp's 0700
    staged = StagedSet(stage)
    try:
        yield staged
        commit(stage, out, staged.external)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
