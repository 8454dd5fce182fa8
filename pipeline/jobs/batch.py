"""``whip batch``: a study of many videos through Dask distributed, on this machine or a cluster.

Every video goes through ``whip process`` (:func:`pipeline.jobs.process.run_process`:
the same stages, the same per-stage cache, the same lock on its results
folder) as one Dask task, into ``results/<study>/<video name>/``. Inside a
video, the tracking ranges of a long video and the orders of a sweep are
Dask tasks too (through the executor seam of :func:`run_process`), so one
large sweep spreads over the cluster as well. While its small tasks run, a
video's task secedes from its worker's thread pool, so they can run on the
slot it held; the small tasks have a higher priority than videos, and the
client keeps at most two videos per worker thread in flight, so a worker
holds a bounded number of videos and its memory stays flat.

Results are written by the worker holding the video's lock, with atomic
writes; the study's own files (study.csv, study.parquet, study.html,
study.json) are written here, by the client. A video that fails gets an
error row with its one-line message and the rest go on; a worker that dies
has its task retried by Dask (``distributed.scheduler.allowed-failures``
times); Ctrl-C cancels every task, and a re-run resumes from each video's
stage cache. Dask is imported lazily (importing this module costs nothing
until a cluster is used); the cluster and the Executor over it are
:mod:`pipeline.jobs.cluster`'s, reading and writing the study's own files
:mod:`pipeline.jobs.study`'s.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import logging
import os
import socket
import threading
import time
import traceback
import uuid
from collections import deque
from collections.abc import Callable, Mapping
from concurrent import futures as cf
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from pipeline.config import Config, ConfigError
from pipeline.errors import PipelineError
from pipeline.jobs.cluster import (
    ClusterError,
    ClusterInfo,
    DaskExecutor,
    dask_cluster,
    one_line,
    quiet_dask,
)
from pipeline.jobs.common import read_json
from pipeline.jobs.layout import (
    RESULTS_ROOT,
    ResultsDir,
    StudyDir,
)
from pipeline.jobs.lock import LockError, results_lock
from pipeline.jobs.process import ProcessJob, run_process
from pipeline.jobs.study import read_study, video_config, write_study_files
from pipeline.jobs.synth import SynthStudyJob, SynthStudyOutcome, run_synth_study
from pipeline.study import (
    BUG,
    CRASHED,
    ERROR,
    STATUSES,
    Study,
    VideoResult,
    outcome_status,
)

log = logging.getLogger("whip")

VIDEO_PRIORITY = 0
SUBTASK_PRIORITY = 10  # a video's tracking ranges and orders run before more videos start
VIDEOS_PER_THREAD = 2  # videos in flight per worker thread: one running, one seceded or waiting
CANCEL_POLL_S = 1.0  # how often a video's task asks whether the study was cancelled
PROGRESS_EVERY_S = 1.0  # how often a video's task reports a long stage's progress
PARTIAL_MARK = ".part."  # in the temporary names of pipeline.storage's atomic writes


# Matplotlib's pyplot and rerun's recording keep process-wide state: in a worker with several threads
# (``dask worker`` gives one per core by default), one video at a time writes its report and recording.
_REPORT_LOCK = threading.Lock()


class BatchError(ClusterError):
    """The study cannot be run as asked (no cluster there, workers without the package, ...)."""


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
            cancelled = Event(_cancel_name(self.task.topic)).is_set()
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


def _cancel_name(topic: str) -> str:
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


def _clear_folder(results: ResultsDir) -> str | None:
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
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    trim(0)
    return True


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
        took_over = _clear_folder(ResultsDir(task.results_dir))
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


# ---------------------------------------------------------------- the study, from the client


@dataclass(frozen=True)
class BatchJob:
    """What ``whip batch`` was asked to do.

    Attributes
    ----------
    study : Path
        A folder of videos, a folder with videos.csv/videos.toml, or a study table.
    calibration : Path, optional
        The calibration of rows that give none.
    config_file : Path, optional
        The study's whip.toml the config came from (each video's own is applied over it).
    orders : tuple of int, optional
        Overrides ``[fit] orders`` for every video.
    out : Path, optional
        The study's results folder (default ``results/<study name>``).
    recording : bool
        Write each video's rerun recording.
    scheduler : str, optional
        Address of a running Dask scheduler; None starts a local cluster.
    workers : int, optional
        Worker processes of the local cluster (default: the machine's cores).
    dashboard : str, optional
        Serve the local cluster's Dask dashboard at this address (":8787"; needs bokeh).
    """

    study: Path
    calibration: Path | None = None
    config_file: Path | None = None
    orders: tuple[int, ...] | None = None
    out: Path | None = None
    recording: bool = True
    scheduler: str | None = None
    workers: int | None = None
    dashboard: str | None = None


@dataclass(frozen=True)
class BatchOutcome:
    """What ``whip batch`` did and wrote."""

    study: Study
    results_dir: Path
    table_csv: Path
    table_parquet: Path
    report_html: Path
    manifest: Path
    videos: dict[str, VideoResult]
    cluster: ClusterInfo
    wall_s: float

    @property
    def counts(self) -> dict[str, int]:
        """Videos per status."""
        counts = dict.fromkeys(STATUSES, 0)
        for result in self.videos.values():
            counts[result.status] += 1
        return counts


StageCallback = Callable[[StageEvent], None]
VideoCallback = Callable[[VideoResult, int, int], None]
"""``on_video(result, done, total)``: called as each video finishes."""


def _tasks(
    study: Study, job: BatchJob, config: Config, root: StudyDir, topic: str
) -> tuple[list[VideoTask], dict[str, VideoResult]]:
    """Each video's task, and the results of videos whose config cannot be read (their error rows)."""
    tasks, refused = [], {}
    for video in study.videos:
        try:
            own = video_config(config, video.config)
        except ConfigError as error:
            refused[video.name] = VideoResult(name=video.name, status=ERROR, message=one_line(error))
            continue
        results_dir = root.video(video.name).root
        process_job = ProcessJob(
            video=video.video,
            calibration=video.calibration,
            orders=job.orders,
            results_dir=results_dir,
            recording=job.recording,
            config_file=video.config or (Path(job.config_file).absolute() if job.config_file else None),
        )
        tasks.append(VideoTask(video.name, process_job, own, topic, results_dir))
    return tasks, refused


def _collect(task: VideoTask, future: Any) -> VideoResult:
    """A finished video's result; a task Dask could not finish becomes its error row."""
    from distributed import KilledWorker

    try:
        result = future.result()
    except KilledWorker:
        import dask

        tries = int(dask.config.get("distributed.scheduler.allowed-failures")) + 1
        return VideoResult(
            name=task.name,
            status=CRASHED,
            message=f"the worker running it died {tries} times (out of memory, or a crash in a library); "
            "see the workers' logs, and re-run to try it again",
            youngs_modulus_pa=task.config.whip.youngs_modulus_pa,
        )
    except Exception as error:
        return VideoResult(
            name=task.name,
            status=BUG,
            message=f"internal error: {type(error).__name__}: {one_line(error)} (a bug; see study.json)",
            traceback="".join(traceback.format_exception(error)),
            youngs_modulus_pa=task.config.whip.youngs_modulus_pa,
        )
    return result if isinstance(result, VideoResult) else _collect_unexpected(task, result)


def _collect_unexpected(task: VideoTask, result: object) -> VideoResult:
    return VideoResult(
        name=task.name, status=BUG, message=f"internal error: a video returned {type(result).__name__}"
    )


def _window(client: Any) -> int:
    """Videos in flight: two per worker thread (at least two while workers are still joining)."""
    return max(2, VIDEOS_PER_THREAD * sum(client.nthreads().values()))


def _run_videos(
    client: Any, tasks: list[VideoTask], *, on_result: Callable[[VideoResult], None]
) -> dict[str, VideoResult]:
    """Submit the videos a window at a time; their results as they finish. Ctrl-C cancels them all."""
    from distributed import Event, as_completed

    queue = deque(tasks)
    running: dict[Any, VideoTask] = {}
    completed = as_completed()
    results: dict[str, VideoResult] = {}

    def submit_more() -> None:
        window = _window(client)
        while queue and len(running) < window:
            task = queue.popleft()
            # The video's name in its key shows it in Dask's dashboard; the suffix keeps runs apart.
            key = f"whip-video-{task.name}-{uuid.uuid4().hex[:8]}"
            future = client.submit(process_video, task, pure=False, priority=VIDEO_PRIORITY, key=key)
            running[future] = task
            completed.add(future)

    try:
        submit_more()
        for future in completed:
            task = running.pop(future)
            results[task.name] = _collect(task, future)
            on_result(results[task.name])
            submit_more()
    except BaseException:
        with quiet_dask(), contextlib.suppress(Exception):
            Event(_cancel_name(tasks[0].topic), client=client).set()  # running videos stop at their next step
            client.cancel(list(running))
        raise
    return results


def _stage_handler(on_stage: StageCallback | None) -> Callable[[Any], None]:
    def handle(event: Any) -> None:
        _, message = event
        if on_stage is None or not isinstance(message, dict):
            return
        with contextlib.suppress(Exception):  # a display must not break the study
            on_stage(
                StageEvent(
                    video=str(message.get("video")),
                    stage=str(message.get("stage")),
                    cached=message.get("cached"),
                    seconds=message.get("seconds"),
                    done=message.get("done"),
                    total=message.get("total"),
                )
            )

    return handle


def run_batch(
    job: BatchJob,
    config: Config,
    *,
    on_start: Callable[[Study, ClusterInfo], None] | None = None,
    on_stage: StageCallback | None = None,
    on_video: VideoCallback | None = None,
) -> BatchOutcome:
    """Run every video of a study through ``whip process`` on a Dask cluster; write the study's tables.

    Parameters
    ----------
    config : Config
        The study's configuration; a video's own whip.toml is applied over it.
    on_start, on_stage, on_video : callable, optional
        Progress: the study and its cluster; a video's stage advanced or
        finished (called from Dask's event thread); a video finished.

    Raises
    ------
    StudyError, BatchError, ConfigError
        Before any video runs: the table, the cluster or the config is unusable.
    KeyboardInterrupt
        After cancelling every video (their finished stages are kept).
    """
    started = time.perf_counter()
    study = read_study(job.study, calibration=job.calibration)
    root = StudyDir(
        Path(job.out).absolute() if job.out else StudyDir.for_study(study.name, RESULTS_ROOT.absolute()).root
    )
    topic = f"whip-batch-{uuid.uuid4().hex[:12]}"
    tasks, results = _tasks(study, job, config, root, topic)
    try:
        with (
            results_lock(root.locked_folder) as took_over,
            dask_cluster(scheduler=job.scheduler, workers=job.workers, dashboard=job.dashboard) as (
                client,
                cluster,
            ),
        ):
            if took_over:
                log.warning("%s: %s", root.root, took_over)
            if on_start is not None:
                on_start(study, cluster)
            _run_study(client, tasks, results, len(study.videos), on_stage=on_stage, on_video=on_video)
            return _write_study(study, job, config, root, results, cluster, time.perf_counter() - started)
    except KeyboardInterrupt:
        if job.scheduler is None:
            _tidy_after_interrupt(root, study)
        raise


def _run_study(
    client: Any,
    tasks: list[VideoTask],
    results: dict[str, VideoResult],
    total: int,
    *,
    on_stage: StageCallback | None,
    on_video: VideoCallback | None,
) -> None:
    """Run the tasks into ``results`` (which holds the videos refused before running), saying progress."""

    def record(result: VideoResult) -> None:
        results[result.name] = result
        if on_video is not None:
            on_video(result, len(results), total)

    for result in list(results.values()):
        results.pop(result.name)
        record(result)
    if not tasks:
        return
    client.subscribe_topic(tasks[0].topic, _stage_handler(on_stage))
    try:
        _run_videos(client, tasks, on_result=record)
    finally:
        with contextlib.suppress(Exception):
            client.unsubscribe_topic(tasks[0].topic)


def _tidy_after_interrupt(root: StudyDir, study: Study) -> None:
    """After Ctrl-C stopped the local workers: release the locks they held and drop their temporary files.

    The workers are gone, so nothing writes there any more; this leaves each
    folder as a finished stage left it, and the re-run needs no take-over.
    """
    for video in study.videos:
        with contextlib.suppress(PipelineError, OSError):
            _clear_folder(root.video(video.name))


def _write_study(
    study: Study,
    job: BatchJob,
    config: Config,
    root: StudyDir,
    results: Mapping[str, VideoResult],
    cluster: ClusterInfo,
    wall_s: float,
) -> BatchOutcome:
    cluster_record = {
        "description": cluster.description,
        "scheduler": cluster.scheduler,
        "workers": cluster.workers,
        "threads": cluster.threads,
        "dashboard": cluster.dashboard,
    }
    write_study_files(
        study,
        root,
        results,
        config=config,
        config_file=job.config_file,
        cluster=cluster_record,
        wall_s=wall_s,
    )
    return BatchOutcome(
        study=study,
        results_dir=root.root,
        table_csv=root.table_csv,
        table_parquet=root.table_parquet,
        report_html=root.report_html,
        manifest=root.manifest,
        videos={v.name: results[v.name] for v in study.videos if v.name in results},
        cluster=cluster,
        wall_s=wall_s,
    )


def run_batch_synth(
    job: SynthStudyJob, config: Config, *, scheduler: str | None = None, workers: int | None = None
) -> tuple[SynthStudyOutcome, ClusterInfo]:
    """``whip batch --synth``: render the synthetic study with the cluster's workers."""
    with (
        dask_cluster(scheduler=scheduler, workers=workers) as (client, cluster),
        DaskExecutor(client) as pool,
    ):
        outcome = run_synth_study(job, config, executor=pool)
    return outcome, cluster
