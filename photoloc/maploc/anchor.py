"""The tracker's anchor beside the flow (issue 27): one job at a time on a worker thread, each tagged with the
frame it was computed on and the stream's epoch (photoloc.maploc.tracker bumps it on every reset, lost frame and
relocalization), so that a result is only ever applied to the stream it was computed for.

    submit(job)    start the anchor of one frame (the worker must be idle: `busy` says)
    poll(epoch)    a finished job -> AnchorOutcome: its result, or the worker's exception as text, or "stale"
                   when the stream's epoch moved on since it was submitted (the result is dropped); None while
                   it runs or when nothing was submitted. Never waits.

Synchronous (asynchronous=False): submit runs the job at once on the caller's thread and poll returns it: the
same answers, in the same order, every run (tests). OpenCV's SIFT, the matcher's BLAS and PoseLib release the GIL:
on two cores the anchor costs the flow little wall time once numpy's OpenBLAS runs on one thread
(photoloc.cpu.one_blas_thread, set when the worker starts).
"""

from __future__ import annotations

import traceback
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable

from photoloc.cpu import one_blas_thread

__all__ = ["AnchorJob", "AnchorOutcome", "AnchorWorker"]


@dataclass(frozen=True)
class AnchorJob:
    """What an anchor needs from its frame: epoch: the stream's epoch at submission; frame: the frame's index in
    the stream (Tracker.frames); data: the caller's inputs (grey image, intrinsics, size, the frame's pose...)."""

    epoch: int
    frame: int
    data: Any


@dataclass(frozen=True)
class AnchorOutcome:
    """A finished job: result (None when it raised or is stale); error: the exception, one line ("" when none);
    stale: the epoch moved on since submission (the result is not to be applied)."""

    job: AnchorJob
    result: Any = None
    error: str = ""
    stale: bool = False


class AnchorWorker:
    """Runs run(job.data) for one AnchorJob at a time, on a thread (asynchronous) or at once (not)."""

    def __init__(self, run: Callable[[Any], Any], asynchronous: bool = True):
        self._run = run
        self.asynchronous = asynchronous
        self._pool: ThreadPoolExecutor | None = None
        self._job: AnchorJob | None = None
        self._future: Future | None = None
        self._done: AnchorOutcome | None = None  # synchronous: the job's outcome, until polled

    @property
    def busy(self) -> bool:
        """A job was submitted and not yet polled."""
        return self._job is not None

    def submit(self, job: AnchorJob) -> None:
        if self.busy:
            raise RuntimeError("AnchorWorker.submit: a job is already running (poll it first)")
        self._job = job
        if not self.asynchronous:
            self._future, self._done = None, self._call(job)
            return
        if self._pool is None:
            one_blas_thread()  # OpenBLAS's spinning threads would take the core the stream's thread needs
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="photoloc-anchor")
        self._future = self._pool.submit(self._call, job)

    def _call(self, job: AnchorJob) -> AnchorOutcome:
        try:
            return AnchorOutcome(job, self._run(job.data))
        except Exception as exc:  # reported by the tracker in the frame's note; tracking goes on from flow
            where = traceback.extract_tb(exc.__traceback__)[-1]
            return AnchorOutcome(job, None, f"{type(exc).__name__}: {exc} ({where.filename}:{where.lineno})")

    def poll(self, epoch: int) -> AnchorOutcome | None:
        """The finished job's outcome (stale when job.epoch != epoch), else None. Never waits."""
        if self._job is None:
            return None
        if self._future is not None:
            if not self._future.done():
                return None
            outcome = self._future.result()  # _call catches the job's exceptions
        else:
            outcome = self._done
        self._job, self._future, self._done = None, None, None
        if outcome.job.epoch != epoch:
            return AnchorOutcome(outcome.job, None, outcome.error, stale=True)
        return outcome

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the running job (tests, the end of a stream); True when none runs (any more)."""
        if self._future is None:
            return True
        try:
            self._future.exception(timeout)
        except TimeoutError:
            return False
        return True

    def close(self) -> None:
        """Stop the thread (a running job finishes; its result is dropped)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        self._job, self._future, self._done = None, None, None
