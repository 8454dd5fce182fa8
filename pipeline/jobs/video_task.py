"""A study's video on a Dask worker: ``whip process`` as one task, its small tasks on the cluster.

The task (:func:`process_video`) runs :func:`pipeline.jobs.process.run_process`
on one video; its tracking ranges and the orders of its sweep go to the whole
cluster through a seceding :class:`~pipeline.jobs.cluster.DaskExecutor` with a
higher priority than videos. The task reports its stages to the client, asks
about once a second whether the study was cancelled, takes over the lock a
dead worker left on its results folder, never raises (a failure is its
result's status) and hands the memory it freed back to the system when it
ends. The client side, which submits the videos and writes the study's files,
is :mod:`pipeline.jobs.batch`.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import gc
import logging
import os
import socket
import threading
import time
import traceback
from collections.abc import Callable
from concurrent import futures as cf
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from pipeline.config import Config
from pipeline.errors import PipelineError
from pipeline.jobs.cluster import (
    DaskExecutor,
    one_line,
)
from pipeline.jobs.common import read_json
from pipeline.jobs.layout import (
    ResultsDir,
)
from pipeline.jobs.lock import LockError, results_lock
from pipeline.jobs.process import ProcessJob, run_process
from pipeline.study import (
    BUG,
    ERROR,
    VideoResult,
    outcome_status,
)

log = logging.getLogger("whip")

SUBTASK_PRIORITY = 10  # a video's tracking ranges and orders run before more videos start
CANCEL_POLL_S = 1.0  # how often a video's task asks whether the study was cancelled
PROGRESS_EVERY_S = 1.0  # how often a video's task reports a long stage's progress
PARTIAL_MARK = ".part."  # in the temporary names of pipeline.storage's atomic writes


# Matplotlib's pyplot and rerun's recording keep process-wide state: in a worker with several threads
# (``dask worker`` gives one per core by default), one video at a time writes its report and recording.
_REPORT_LOCK = threading.Lock()


class BatchCancelledError(Exception):
    """Raised inside a video's task when the study was cancelled (Ctrl-C on the client)."""


# ---------------------------------------------------------------- an Executor over Dask


def _subtask_executor(workers: int) -> cf.Executor:
    """The executor a video's task hands to ``whip process``: its small tasks, on the whole cluster."""
    return DaskExecutor(priority=SUBTASK_PRIORITY, seceding=True)


# ---------------------------------------------------------------- a video, on a worker


@dataclass(frozen=True)
class StageEvent:
    """A video's stage finished (``seconds`` and ``cached`` set) or advanced (``done`` of ``total``)."""

    video: str
    stage: str
    cached: bool | None = None
    seconds: float | None = None
    done: int | None = None
    total: int | None = None

    @property
    def text(self) -> str:
        if self.cached:
            return f"{self.stage} cached"
        if self.seconds is not None:
            return f"{self.stage} done in {self.seconds:.1f} s"
        return f"{self.stage} {self.done}/{self.total or '?'}"


@dataclass(frozen=True)
class VideoTask:
    """One video's ``whip process`` as a Dask task."""

    name: str
    job: ProcessJob
    config: Config
    topic: str
    results_dir: Path


class _Reporter:
    """Inside a video's task: sends its stages to the client and stops when the study is cancelled."""

    def __init__(self, task: VideoTask) -> None:
        self.task = task
        self.checked_s = time.monotonic()
        self.reported_s = 0.0
        self.reporting = False

    def release(self) -> None:
        """Let another video of this worker write its report (see ``_REPORT_LOCK``)."""
        if self.reporting:
            self.reporting = False
            _REPORT_LOCK.release()

    def _send(self, **message: Any) -> None:
        from distributed import get_worker

        with contextlib.suppress(Exception):  # progress is a courtesy, never a failure
            get_worker().log_event(self.task.topic, {"video": self.task.name, **message})

    def check(self, *, now: bool = False) -> None:
        """Raise :class:`BatchCancelledError` when the client cancelled the study (polled, cheaply)."""
        if not now and time.monotonic() - self.checked_s < CANCEL_POLL_S:
            return
        from distributed import Event

        self.checked_s = time.monotonic()
        try:
            cancelled = Event(cancel_name(self.task.topic)).is_set()
        except Exception:  # the scheduler is busy or gone: Dask itself stops the task then
            cancelled = False
        if cancelled:
            raise BatchCancelledError(self.task.name)

    def stage_done(self, stage: str, cached: bool, seconds: float) -> None:
        self._send(stage=stage, cached=cached, seconds=seconds)
        if stage == "fit":  # the report and the recording come next
            _REPORT_LOCK.acquire()
            self.reporting = True
        elif stage == "report":
            self.release()
        self.check()

    def progress_for(self, stage: str) -> Callable[[int, int | None], None]:
        def progress(done: int, total: int | None) -> None:
            if time.monotonic() - self.reported_s >= PROGRESS_EVERY_S:
                self.reported_s = time.monotonic()
                self._send(stage=stage, done=done, total=total)
            self.check()

        return progress


def cancel_name(topic: str) -> str:
    return f"{topic}-cancel"


def _remove_partial_files(results: ResultsDir) -> list[Path]:
    """Temporary files of atomic writes left by a process that was killed; only with the lock held."""
    removed = [p for p in results.root.rglob(f"*{PARTIAL_MARK}*") if p.is_file()]
    for path in removed:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
    return removed


def _live_workers() -> set[tuple[str, int]]:
    """(host name, pid) of every worker of the cluster this task runs on."""
    from distributed import get_client

    return set(get_client().run(_whoami).values())


def _whoami() -> tuple[str, int]:
    return socket.gethostname(), os.getpid()


def _held_by_lost_worker(results: ResultsDir, live: Callable[[], set[tuple[str, int]]]) -> bool:
    """Whether the folder's lock was left by a batch worker on another host that is no longer a worker.

    :func:`results_lock` takes over a lock whose process is gone on the same
    host; across hosts it cannot tell, but the study's own lock makes the
    study's run the only batch writing here, so a lock of a batch worker
    (``whip batch`` or ``dask worker`` in its command) that the cluster no
    longer has is one a dead worker left.
    """
    try:
        holder = read_json(results.lock, "a lock file")
    except PipelineError:
        return False
    if not isinstance(holder, dict):
        return False
    command = str(holder.get("command", ""))
    if holder.get("host") == socket.gethostname() or not ("batch" in command or "dask" in command):
        return False
    return (str(holder.get("host")), int(holder.get("pid", -1))) not in live()


def clear_folder(results: ResultsDir) -> str | None:
    """Before a video runs again: take over a lock a dead worker left and remove its temporary files.

    Returns the take-over message, if any (nothing to do for a new folder).
    """
    if not results.root.is_dir():
        return None
    for attempt in range(2):
        try:
            with results_lock(results) as took_over:
                removed = _remove_partial_files(results)
            if removed:
                log.debug("%s: removed %d temporary files of an interrupted run", results.root, len(removed))
            return took_over
        except LockError:
            if attempt or not _held_by_lost_worker(results, _live_workers):
                raise
            results.lock.unlink(missing_ok=True)
    return None


def _worker_name() -> str:
    from distributed import get_worker

    try:
        return str(get_worker().address)
    except ValueError:
        return f"{socket.gethostname()}:{os.getpid()}"


def release_freed_memory() -> bool:
    """Give the memory a finished video freed back to the system; whether it could be (glibc only).

    A video's task runs on a new thread every time: it secedes from the worker's
    pool while its small tasks run, and Dask starts a thread in its place. glibc
    serves each new thread from a malloc arena of its own and keeps the pages a
    video freed in it, so without a trim a worker grew by about 5 MB a video
    (``benchmarks/bench_batch.py``'s memory table); ``malloc_trim`` hands those
    pages back, from every arena. Elsewhere than glibc this does nothing.
    """
    gc.collect()
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True


@functools.cache
def _malloc_trim() -> Callable[[int], int] | None:
    """glibc's ``malloc_trim`` from the symbols this process already has, or None without glibc."""
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError, TypeError):  # not glibc (macOS, musl), or no global symbols (Windows)
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


def process_video(task: VideoTask) -> VideoResult:
    """On a worker: ``whip process`` one video of the study; its failure becomes its result, never raised.

    A :class:`PipelineError` (an input to fix) gives status ``error``, any
    other exception status ``bug`` with the traceback. Only a cancelled
    study raises (:class:`BatchCancelledError`).
    """
    started = time.perf_counter()
    reporter = _Reporter(task)
    common: dict[str, Any] = {
        "name": task.name,
        "youngs_modulus_pa": task.config.whip.youngs_modulus_pa,
        "worker": _worker_name(),
    }
    try:
        reporter.check(now=True)
        took_over = clear_folder(ResultsDir(task.results_dir))
        outcome = run_process(
            task.job,
            task.config,
            progress_for=reporter.progress_for,
            stage_done=reporter.stage_done,
            executor_for=_subtask_executor,
        )
    except BatchCancelledError:
        raise
    except PipelineError as error:
        return VideoResult(
            status=ERROR, message=one_line(error), wall_s=time.perf_counter() - started, **common
        )
    except Exception as error:
        return VideoResult(
            status=BUG,
            message=f"internal error: {type(error).__name__}: {one_line(error)} (a bug; see study.json)",
            traceback=traceback.format_exc(),
            wall_s=time.perf_counter() - started,
            **common,
        )
    finally:
        reporter.release()
        release_freed_memory()
    status, message = outcome_status(outcome.verdict, outcome.failed_orders)
    warnings = ((f"{outcome.results_dir}: {took_over}",) if took_over else ()) + outcome.warnings
    return VideoResult(
        status=status,
        message=message,
        fits=tuple(replace(fit, model_stations_m=None) for fit in outcome.fits),
        verdict=outcome.verdict,
        cache_hits=dict(outcome.cache_hits),
        warnings=warnings,
        wall_s=time.perf_counter() - started,
        **common,
    )
