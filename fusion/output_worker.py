"""A helper process that writes ``localize``'s two slowest outputs while the main process does the rest.

The Rerun recording and the size plot need large imports that nothing else in a run does (``rerun``
about 1 s and ``matplotlib`` about 0.9 s on this 2-core CPU, plus 0.3-0.5 s each to draw). An
:class:`OutputWorker` is a fresh Python process (``python -m fusion.output_worker``: not a fork, since
the main process may hold GTSAM's and OpenBLAS's threads, and not ``multiprocessing``'s spawn, which
would import the caller's ``__main__`` again) started when ``localize`` has read its inputs. It imports
both packages while the fusion runs on the other core, and then writes the files the main process hands
it (:meth:`OutputWorker.submit`, pickled over a pipe), while the main process writes the JSON files and
the mesh. The outputs are the same files either way.

A worker pays off only when the fusion takes longer than its imports, so ``localize`` starts one only
for runs of at least :data:`WORKER_MIN_DETECTIONS` detections (:func:`worth_a_worker`) and otherwise
writes everything itself, as it does wherever a process cannot be started.

Ctrl-C belongs to the main process: the worker runs in a session of its own, so the terminal's
interrupt never reaches it (and never prints a traceback from it). The main process terminates the
worker when it stops early (:meth:`OutputWorker.close`); a worker whose main process is gone ends at
the end of its job pipe. A job that fails in the worker raises the same exception in the main process
(:meth:`OutputWorker.wait`).
"""
from __future__ import annotations

import importlib
import os
import pickle
import queue
import subprocess
import sys
import threading
from collections.abc import Mapping
from multiprocessing.connection import Connection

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


def _serve(jobs: Connection, answers: Connection) -> None:
    """The worker's loop: preload, then run ``(module, function, kwargs)`` messages until ``None`` (or until
    the main process is gone), answering each with ``None`` (done) or the exception it raised. Ends the
    process at once then (``os._exit``: the unloading of rerun and matplotlib would keep ``close`` waiting)."""
    for name in PRELOAD:
        importlib.import_module(name)
    while True:
        try:
            msg = jobs.recv()
        except EOFError:
            msg = None
        if msg is None:  # every job's files are written and closed: skip the interpreter's slow teardown
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)
        module, fn, kwargs = msg
        try:
            getattr(importlib.import_module(module), fn)(**kwargs)
            answers.send(None)
        except Exception as exc:
            try:
                answers.send(exc)
            except (pickle.PicklingError, TypeError, AttributeError):  # an exception that cannot travel
                answers.send(RuntimeError(f"{type(exc).__name__}: {exc}"))


class OutputWorker:
    """One helper process that runs the jobs of :data:`JOBS` (see the module docstring).

    ``submit(job, **kwargs)`` sends a job and returns at once; ``wait()`` blocks until every job sent has
    finished and raises the first job's exception; ``close()`` ends the process (terminating it when jobs
    are still running). Use as a context manager, which closes it.
    """

    def __init__(self) -> None:
        # two pipes (jobs in, answers out) passed by descriptor: the worker's stdout and stderr stay the
        # user's; the worker runs in a session of its own, so a Ctrl-C at the terminal reaches only this
        # process, which ends the worker (close); it also ends by itself when this process is gone (EOF)
        job_r, job_w = os.pipe()
        ans_r, ans_w = os.pipe()
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-m", __name__, str(job_r), str(ans_w)], pass_fds=(job_r, ans_w),
                stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        except BaseException:
            for fd in (job_w, ans_r):
                os.close(fd)
            raise
        finally:
            os.close(job_r)
            os.close(ans_w)
        self._jobs = Connection(job_w, readable=False)
        self._answers = Connection(ans_r, writable=False)
        self._pending = 0
        # jobs are sent by a thread: a message larger than the pipe's buffer would otherwise block this
        # process until the worker has finished its previous job and reads it
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._sender = threading.Thread(target=self._send_all, name="output-worker-sender", daemon=True)
        self._sender.start()

    def _send_all(self) -> None:
        while True:
            msg = self._outbox.get()
            try:
                self._jobs.send(msg)
            except OSError:  # the worker is gone: wait() reports it
                return
            if msg is None:
                return

    @classmethod
    def start(cls) -> OutputWorker | None:
        """A new worker, or None where no process can be started."""
        try:
            return cls()
        except OSError:
            return None

    def submit(self, job: str, **kwargs) -> None:
        if job not in JOBS:
            raise KeyError(f"no output job {job!r} (known: {', '.join(JOBS)})")
        self._outbox.put((*JOBS[job], kwargs))
        self._pending += 1

    def wait(self) -> None:
        first = None
        while self._pending:
            try:
                answer = self._answers.recv()
            except EOFError:  # the process died (killed, out of memory)
                self._pending = 0
                raise RuntimeError(f"the output worker stopped (exit code {self._process.wait()})") from None
            self._pending -= 1
            if answer is not None and first is None:
                first = answer
        if first is not None:
            raise first

    def close(self) -> None:
        if self._pending and self._process.poll() is None:
            self._process.terminate()  # jobs still running: the main process stops early
        self._outbox.put(None)  # the worker's signal to end (and the sender's)
        try:
            self._process.wait(_JOIN_S)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        self._sender.join(_JOIN_S)  # it returns once the pipe is closed at the other end
        self._jobs.close()
        self._answers.close()

    def __enter__(self) -> OutputWorker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


if __name__ == "__main__":  # the worker process: python -m fusion.output_worker JOBS_FD ANSWERS_FD
    _serve(Connection(int(sys.argv[1]), writable=False), Connection(int(sys.argv[2]), readable=False))
