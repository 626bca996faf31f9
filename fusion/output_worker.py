"""A helper process that writes ``localize``'s two slowest outputs while the main process does the rest.

The Rerun recording and the size plot need large imports that nothing else in a run does (``rerun``
about 1 s and ``matplotlib`` about 0.9 s on this 2-core CPU, plus 0.3-0.5 s each to draw). An
:class:`OutputWorker` is a process *spawned* (not forked: the parent may hold GTSAM's and OpenBLAS's
threads) when ``localize`` has read its inputs. It imports both packages while the fusion runs on the
other core, and then writes the files the main process hands it (:meth:`OutputWorker.submit`), while
the main process writes the JSON files and the mesh. The outputs are the same files either way.

A worker pays off only when the fusion takes longer than its imports, so ``localize`` starts one only
for runs of at least :data:`WORKER_MIN_DETECTIONS` detections (:func:`worth_a_worker`) and otherwise
writes everything itself, as it does wherever a process cannot be started.

Ctrl-C belongs to the main process: the worker is started with SIGINT ignored (an ignored signal stays
ignored across ``exec``, and Python keeps it so), so an interrupt never prints a traceback from it. The
main process terminates the worker when it stops early (:meth:`OutputWorker.close`), and a job that
fails in the worker raises the same exception in the main process (:meth:`OutputWorker.wait`).
"""
from __future__ import annotations

import importlib
import multiprocessing
import pickle
import signal
import threading
from collections.abc import Mapping

import numpy as np

#: a run with fewer detections than this writes every output itself (its fusion is shorter than a
#: worker's imports: 2,000 detections fuse in about 1 s here)
WORKER_MIN_DETECTIONS = 2000
#: images larger than this in all (bytes) are not copied to a worker (the recording is then written inline)
WORKER_MAX_IMAGE_BYTES = 512 * 2**20
#: the modules a worker imports as soon as it starts, and the jobs it runs (module, function)
PRELOAD = ("rerun", "matplotlib.figure", "matplotlib.backends.backend_agg")
JOBS = {"plot": ("fusion.fruit_table", "write_plot"), "recording": ("fusion.localize", "write_recording")}
_JOIN_S = 5.0


def worth_a_worker(n_detections: int, images: Mapping[str, np.ndarray | None]) -> bool:
    """Whether a run of ``n_detections`` detections with these images should write through a worker."""
    size = sum(int(im.nbytes) for im in images.values() if im is not None)
    return n_detections >= WORKER_MIN_DETECTIONS and size <= WORKER_MAX_IMAGE_BYTES


def _serve(conn) -> None:
    """The worker's loop: preload, then run ``(module, function, kwargs)`` messages until ``None``, answering
    each with ``None`` (done) or the exception it raised."""
    for name in PRELOAD:
        importlib.import_module(name)
    while True:
        msg = conn.recv()
        if msg is None:
            return
        module, fn, kwargs = msg
        try:
            getattr(importlib.import_module(module), fn)(**kwargs)
            conn.send(None)
        except Exception as exc:
            try:
                conn.send(exc)
            except (pickle.PicklingError, TypeError, AttributeError):  # an exception that cannot travel
                conn.send(RuntimeError(f"{type(exc).__name__}: {exc}"))


class OutputWorker:
    """One spawned process that runs the jobs of :data:`JOBS` (see the module docstring).

    ``submit(job, **kwargs)`` sends a job and returns at once; ``wait()`` blocks until every job sent has
    finished and raises the first job's exception; ``close()`` ends the process (terminating it when jobs
    are still running). Use as a context manager, which closes it.
    """

    def __init__(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._pending = 0
        self._process = ctx.Process(target=_serve, args=(child,), name="localize-output-worker", daemon=True)
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # the child inherits "ignored"
        try:
            self._process.start()
        finally:
            signal.signal(signal.SIGINT, previous)
        child.close()

    @classmethod
    def start(cls) -> OutputWorker | None:
        """A new worker, or None where none can be started (not the main thread, no processes)."""
        if threading.current_thread() is not threading.main_thread():
            return None  # signal.signal works only there
        try:
            return cls()
        except (OSError, ValueError, RuntimeError):
            return None

    def submit(self, job: str, **kwargs) -> None:
        if job not in JOBS:
            raise KeyError(f"no output job {job!r} (known: {', '.join(JOBS)})")
        self._conn.send((*JOBS[job], kwargs))
        self._pending += 1

    def wait(self) -> None:
        first = None
        while self._pending:
            try:
                answer = self._conn.recv()
            except EOFError:  # the process died (killed, out of memory)
                self._pending = 0
                raise RuntimeError(f"the output worker stopped (exit code {self._process.exitcode})") from None
            self._pending -= 1
            if answer is not None and first is None:
                first = answer
        if first is not None:
            raise first

    def close(self) -> None:
        if self._process.is_alive():
            if self._pending:
                self._process.terminate()
            else:
                try:
                    self._conn.send(None)
                except OSError:
                    self._process.terminate()
        self._process.join(_JOIN_S)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()
        self._conn.close()

    def __enter__(self) -> OutputWorker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
