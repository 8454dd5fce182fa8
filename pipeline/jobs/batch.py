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
:mod:`pipeline.jobs.study`'s, a video's task on its worker :mod:`pipeline.jobs.video_task`'s.
"""

from __future__ import annotations

import contextlib
import logging
import time
import traceback
import uuid
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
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
from pipeline.jobs.layout import (
    RESULTS_ROOT,
    StudyDir,
)
from pipeline.jobs.lock import results_lock
from pipeline.jobs.process import ProcessJob
from pipeline.jobs.study import read_study, video_config, write_study_files
from pipeline.jobs.synth import SynthStudyJob, SynthStudyOutcome, run_synth_study
from pipeline.jobs.video_task import (
    StageEvent,
    VideoTask,
    cancel_name,
    clear_folder,
    process_video,
)
from pipeline.study import (
    BUG,
    CRASHED,
    ERROR,
    STATUSES,
    Study,
    VideoResult,
)

log = logging.getLogger("whip")

VIDEO_PRIORITY = 0
VIDEOS_PER_THREAD = 2  # videos in flight per worker thread: one running, one seceded or waiting


class BatchError(ClusterError):
    """The study cannot be run as asked (no cluster there, workers without the package, ...)."""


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
    figures : bool
        Draw each video's report figures (False: its text, tables and verdict only).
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
    figures: bool = True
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
            figures=job.figures,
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
            Event(cancel_name(tasks[0].topic), client=client).set()  # running videos stop at their next step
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
            clear_folder(root.video(video.name))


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
