"""Frame scheduling for tracking: sampling the background, splitting a video into ranges for workers.

Tracking keeps 4:2:0 frames in their planes and converts only the window it
searches; the background samples are read the same way, so both go through
the same colour conversion.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterable, Iterator
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import cv2
import numpy as np

from pipeline.camera import Anchor, CameraModel
from pipeline.config import ExecutionParams, TrackParams, WhipSpec
from pipeline.jobs.common import Progress, process_pool
from pipeline.records import PlanarFrame, bgr_pixels
from pipeline.track import FrameTrack, TrackContext, prepare, track_chunk
from pipeline.video import FrameReader, VideoError, keyframe_indices, read_range

TRACKING_PIXELS = "planar"
# What a tracking worker imports, for a pool whose workers are forked from a process that imported it
# once (:func:`tracking_pool`): the script that started this process (a worker runs it before its first
# task: the ``whip`` script imports the CLI) and this module (its tasks and everything they call).
WORKER_PRELOAD = ("__main__", "pipeline.jobs.frames")


def _read_samples(path: Path, start: int, stop: int, stride: int, *, threads: int = 0) -> list[np.ndarray]:
    """Frames start, start + stride, ... below stop as BGR arrays, each converted as it is read.

    Converted one by one, the planes of no more than one frame are held beside the arrays.
    """
    frames = read_range(path, start, stop, stride=stride, threads=threads, pixel_format=TRACKING_PIXELS)
    return [bgr_pixels(frame) for frame in frames]


def sample_stride(frame_count: int, count: int) -> int:
    """Spacing of about ``count`` samples spread over the whole of ``frame_count`` frames.

    Rounded up, so that the samples reach the end of a short video too (rounded
    down, 31 samples of a 60-frame video would be its first half).
    """
    return max(1, -(-frame_count // count))


def keyframes_or_none(video: Path) -> list[int] | None:
    """The video's keyframe indices, or None when its packets carry no timestamps."""
    try:
        return keyframe_indices(video)
    except VideoError:
        return None


def sample_frames(path: Path, count: int, frame_count: int | None) -> list[np.ndarray]:
    """About ``count`` frames (BGR arrays) spread through the video, in this process.

    The frames of :func:`sample_runs` (only those are converted): every
    stride-th frame of one sequential pass, or, in a video long enough for
    that to decode a keyframe interval more, two whole intervals and a
    keyframe, each interval read after a seek; unless the keyframes are dense
    enough to seek to instead (:func:`seek_samples`).
    """
    keyframes = keyframes_or_none(path)
    samples = seek_samples(path, count, frame_count, keyframes)
    if samples is not None:
        return samples
    if frame_count is None:
        frame_count = sum(1 for _ in FrameReader(path, pixel_format="gray"))
    stride = sample_stride(frame_count, count)
    runs = sample_runs(frame_count, count, keyframes)
    wanted = [index for run in runs for index in run]
    try:
        if wanted == list(range(0, frame_count, stride)):
            samples = _read_samples(path, 0, frame_count, stride)[:count]  # one pass, as it always was
        else:
            samples = [frame for run in runs for frame in _read_samples(path, run.start, run.stop, run.step)]
        if len(samples) == min(count, len(wanted)):
            return samples
    except VideoError:
        pass  # no timestamps or missing frames: count frames as they decode
    reader = FrameReader(path, pixel_format=TRACKING_PIXELS)
    targets = set(wanted)
    return [bgr_pixels(frame) for index, frame in enumerate(reader) if index in targets][:count]


def sample_runs(frame_count: int, count: int, keyframes: list[int] | None) -> list[range]:
    """The background samples' frame indices, sorted, as one range per keyframe interval they fall in.

    The samples need the whip at different places (for the median, every
    pixel free of it in most of them; for the pivot, its base at many
    angles), through the whole video. Every ``stride``-th frame
    (:func:`sample_stride`) is the most even spread, but a sample costs
    decoding from its keyframe: an interval whose last sample is ``o`` frames
    after its keyframe costs ``o + 1`` frames (2427 of 3000 frames for 31
    samples with keyframes every 250).

    The cheaper samples: two windows, whole keyframe intervals each sampled
    evenly as a clip one interval long is (the whip at every phase of its
    motion there, whatever the video's period), the first interval (the
    fall, when filmed as the README says) and the one holding the video's
    middle frame; each holds just under half the samples, so that a whip at
    rest through one window (a long wait before release) does not pass for
    the background on its own. The one or two samples left are the
    keyframes of later intervals, the last included, so that the samples
    span the whole video. The pass then costs about two intervals (3000
    frames: 479 frames). Samples only near each keyframe would be cheaper
    still but show the whip only at those instants: a whip swinging back and
    forth in about two intervals showed two poses, and its base turning by 9
    degrees could not fix the pivot (benchmarks/bench_sampling.py). Every
    keyframe and smaller windows (495 frames) put 12 of the 31 samples at
    those two poses and the pivot from the motion 0.26 px off (every 97th
    frame: 0.02-0.12 px over 9 phases; these samples: 0.11 px). Two windows
    make that pivot's fit less steady all the same: tracked from it, the loop's
    stations are 0.264 px off on average (every 97th frame from 4 phases:
    0.223-0.231 px; two windows placed elsewhere: 0.219-0.275 px); with
    ``pivot_mm`` given they are as before (0.258 against 0.261 px).

    Every stride-th frame is kept where the windows would save less than the
    longest keyframe interval (what one seek of a tracking worker can cost:
    not worth the even spread), so every clip within one or two intervals
    (the bundled sample, the rendered test scenes) keeps its samples
    exactly, and where the video has no two long enough intervals for them.

    Parameters
    ----------
    frame_count : int
        Frames in the video.
    count : int
        Samples asked for (``[track.segment] background_frames``).
    keyframes : list of int or None
        The video's keyframe indices (:func:`keyframes_or_none`); None keeps
        every stride-th frame, as one run.

    Returns
    -------
    list of range
        Non-empty ranges of frame indices in [0, frame_count), each within one
        keyframe interval, in order; ``len(range(0, frame_count, stride))``
        indices in all (at most ``count``).
    """
    stride = sample_stride(frame_count, count)
    even = range(0, frame_count, stride)
    if not keyframes:
        return [even] if even else []
    starts = np.asarray(sorted({0, *(k for k in keyframes if 0 < k < frame_count)}))
    lengths = np.diff([*starts, frame_count])
    runs = _keyframe_runs(even, starts)
    # Each window just under half the samples; the one or two left over at keyframes.
    per_window = (len(even) - 1) // 2
    left = len(even) - 2 * per_window
    middle = int(np.searchsorted(starts, frame_count // 2, side="right")) - 1
    others = [index for index in range(len(starts)) if index not in (0, middle)]
    if per_window < 2 or middle == 0 or len(others) < left:
        return runs
    chosen = {0: per_window, middle: per_window}
    for position in np.linspace(len(others) - 1, 0, left + 1)[:-1]:  # the last first, then back
        chosen[others[round(position)]] = 1
    moved = []
    for index, size in sorted(chosen.items()):
        first, step = int(starts[index]), (int(lengths[index]) - 1) // (size - 1) if size > 1 else 1
        if step < 1:
            return runs  # an interval too short for its window
        moved.append(range(first, first + step * (size - 1) + 1, step))
    if decode_cost(runs, starts) - decode_cost(moved, starts) <= lengths.max():
        return runs
    return moved


def decode_cost(runs: list[range], keyframes: list[int] | np.ndarray) -> int:
    """Frames decoded to read the ``runs`` (:func:`sample_runs`), each from the keyframe at or before its
    first frame (frame 0 without one) to its last frame."""
    starts = np.asarray(sorted({0, *keyframes}))
    firsts = starts[np.searchsorted(starts, [run[0] for run in runs], side="right") - 1]
    return int(sum(run[-1] - first + 1 for first, run in zip(firsts, runs, strict=True)))


def seek_samples(
    path: Path, count: int, frame_count: int | None, keyframes: list[int] | None
) -> list[np.ndarray] | None:
    """The samples by seeking, when every evenly spaced target has a keyframe within half a stride.

    A keyframe decodes on its own, so then sampling costs ``count`` frames
    (all-intra footage, or keyframes at least every stride) with the same
    spread as a sequential pass; otherwise None.
    """
    if not frame_count or frame_count < 2 * count or not keyframes:
        return None
    keys = np.asarray(keyframes)
    targets = np.linspace(0, frame_count - 1, count)
    nearest = keys[np.abs(keys[None, :] - targets[:, None]).argmin(axis=1)]
    if np.abs(nearest - targets).max() > 0.5 * frame_count / count:
        return None
    try:
        samples = [_read_samples(path, int(index), int(index) + 1, 1) for index in np.unique(nearest)]
    except VideoError:
        return None  # no timestamps
    if not all(samples):
        return None  # a frame missing where it was expected
    return [frame for (frame,) in samples]


def _reporting(
    frames: Iterable[np.ndarray | PlanarFrame], every: int, total: int | None, progress: Progress | None
) -> Iterator[np.ndarray | PlanarFrame]:
    """The frames, calling ``progress(count, total)`` after every ``every`` of them."""
    for count, frame in enumerate(frames, start=1):
        yield frame
        if progress is not None and count % every == 0:
            progress(count, total)


def _pool_samples(
    executor: Executor, video: Path, total: int, count: int, workers: int, keyframes: list[int] | None
) -> list[np.ndarray]:
    """The ``count`` background samples of a ``total``-frame video, as :func:`sample_frames` reads them
    (the frames of :func:`sample_runs`), read by the ``executor``'s workers and by this process.

    The targets are split in ``workers`` ranges and each range in its keyframe intervals, one read
    each, decoded from its keyframe to its last sample only and seeking to the next keyframe after it:
    the frames after an interval's last sample are never decoded. A tracking pool's workers are forked
    from a server that first imports the tracker (about a second and a half with the compiled kernels),
    and a long video's samples may take less than that to read (two keyframe intervals), so the reads
    are handed out as readers become free: a worker is known to be free once a future it ran is done
    (first a no-op each, submitted from a thread since a pool's first submit waits for its fork
    server, which also starts the pool), and takes the cheapest read left; this process,
    whenever no worker is free, reads the dearest left itself. The same frames, in the same order, and
    no read given twice: nothing is cancelled, so this holds for any executor's futures (a cluster's
    cannot say whether their task has started).

    Raises
    ------
    VideoError
        If the video has no timestamps to seek by, or frames are missing.
    """
    stride = sample_stride(total, count)
    runs = sample_runs(total, count, keyframes)
    groups = [
        part
        for start, stop in ranges(total, workers, stride, keyframes)
        for run in runs
        if (part := _within(run, start, stop))
    ]
    keys = [0, *(keyframes or [])]
    left = sorted(range(len(groups)), key=lambda index: decode_cost([groups[index]], keys))  # cheapest first
    free: list[Future] = []
    # Submitted from a thread: a process pool's first submit waits while its fork server imports the
    # tracker (it forks the first worker), and this process reads meanwhile.
    starter = threading.Thread(target=_start_workers, args=(executor, workers, free), daemon=True)
    starter.start()
    futures: dict[int, Future] = {}
    read_here: dict[int, list[np.ndarray]] = {}
    try:
        while left:
            done = next((future for future in free if future.done()), None)
            index = left.pop(0 if done is not None else -1)
            group = groups[index]
            if done is None:
                read_here[index] = _read_samples(video, group.start, group.stop, group.step, threads=1)
                continue
            free.remove(done)
            futures[index] = executor.submit(
                _read_samples, video, group.start, group.stop, group.step, threads=1
            )
            free.append(futures[index])
    except BaseException:
        # A Ctrl-C (or a failed read) while the pool starts waits for the workers being started, so that
        # the pool's exit stops them whole (a server forking a worker for a parent gone prints a traceback).
        starter.join()
        raise
    samples = [
        frame
        for index in range(len(groups))
        for frame in (read_here[index] if index in read_here else futures[index].result())
    ]
    expected = sum(len(run) for run in runs)
    if len(samples) != expected:
        raise VideoError(f"{video}: sampling gave {len(samples)} frames, expected {expected}")
    return samples[:count]


def _worker_ready() -> bool:
    """A no-op task: done once a worker has run it (and, for a pool not started yet, started it)."""
    return True


def _start_workers(executor: Executor, workers: int, free: list[Future]) -> None:
    """Append to ``free`` one no-op future per worker, as each is submitted (each submit may start one).

    Ctrl-C is held in this thread, and so in the processes it starts (a pool's fork server, its workers,
    which drop it once they ignore it), as the main thread's submit holds it
    (:class:`pipeline.jobs.common.WorkerPool`); the main thread takes it.
    """
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    for _ in range(workers):
        try:
            free.append(executor.submit(_worker_ready))
        except Exception:
            # The pool could not start a worker (shut down by a failing caller, or its fork server gone
            # with a Ctrl-C): this process then reads every sample itself, and the tracking that follows
            # meets the same failure in this process, which reports it.
            return


def _within(run: range, start: int, stop: int) -> range:
    """The indices of ``run`` (a range with a positive step) in [start, stop), as a range."""
    first = run.start + max(0, -(-(start - run.start) // run.step)) * run.step
    return range(first, min(run.stop, stop), run.step)


def _keyframe_runs(targets: range, keyframes: list[int] | np.ndarray) -> list[range]:
    """The ``targets`` (a range with a step) split where a keyframe falls between two of them: one range
    per keyframe interval they fall in, with their step."""
    if not targets:
        return []
    interval = np.searchsorted(np.asarray(sorted(keyframes)), np.asarray(targets), side="right")
    edges = [0, *(np.flatnonzero(np.diff(interval)) + 1).tolist(), len(targets)]
    return [targets[low:high] for low, high in pairwise(edges)]


def _track_range(
    video: Path, start: int, stop: int, context: TrackContext, params: TrackParams, tip_run: bool = True
) -> list:
    """In a worker: decode frames start .. stop - 1 of the video and track them, one frame at a time."""
    # One thread per worker: the pool already keeps every core busy, and OpenCV's own threads on the
    # small windows tracked would only contend with the other workers for them.
    cv2.setNumThreads(1)
    return track_chunk(
        read_range(video, start, stop, threads=1, pixel_format=TRACKING_PIXELS),
        context,
        params,
        tip_run=tip_run,
    )


def ranges(count: int, parts: int, minimum: int, keyframes: list[int] | None = None) -> list[tuple[int, int]]:
    """Contiguous ranges covering frames 0 .. count - 1, about ``count / parts`` long.

    With ``keyframes``, each range starts at the keyframe nearest its even
    split point, so a worker's seek lands on its first frame instead of
    decoding up to a keyframe interval of frames that another worker tracks.
    """
    size = max(minimum, -(-count // parts))
    starts = list(range(0, count, size))
    if keyframes:
        keys = np.asarray([k for k in keyframes if 0 < k < count])
        if keys.size:
            snapped = {int(keys[np.abs(keys - start).argmin()]) for start in starts[1:]}
            starts = [0, *sorted(k for k in snapped if k >= minimum and count - k >= minimum)]
    stops = [*starts[1:], count]
    return list(zip(starts, stops, strict=True))


@dataclass(frozen=True)
class TrackedFrames:
    """What :func:`track_video` found: the context, every frame's track and how decoding went."""

    context: TrackContext
    frames: list[FrameTrack]
    decoded: int
    stopped_by: str | None


def tracking_pool(workers: int) -> Executor:
    """The default executor for tracking: ``workers`` processes forked from one that imported
    :data:`WORKER_PRELOAD` once (:func:`pipeline.jobs.common.process_pool`)."""
    return process_pool(workers, preload=WORKER_PRELOAD)


def splits(execution: ExecutionParams, total: int | None) -> bool:
    """Whether a video of ``total`` frames is worth splitting between ``execution.workers`` processes."""
    return bool(
        execution.workers > 1 and total and total >= execution.workers * execution.min_frames_per_worker
    )


def track_video(
    video: Path,
    camera: CameraModel,
    anchor: Anchor | None,
    spec: WhipSpec,
    params: TrackParams,
    execution: ExecutionParams,
    *,
    total: int | None,
    executor: Executor | None = None,
    progress: Progress | None = None,
    tip_run: bool = True,
) -> TrackedFrames:
    """Sample the background, prepare the context and track every frame of ``video``.

    ``tip_run`` as for :func:`pipeline.track.track_frame` (only a known exposure needs it).

    With an ``executor`` and a declared frame count, its workers do both
    passes: each decodes its own contiguous ranges (starting at keyframes),
    first keeping every stride-th frame for the background, then tracking;
    no frames cross between processes but the samples, and memory stays flat.
    Otherwise, or if the video cannot be split (no timestamps, a varying
    frame rate, a truncated file), everything runs in this process, frame by frame.
    """
    if executor is not None and total:
        try:
            return _track_with(
                executor, video, camera, anchor, spec, params, execution, total, progress, tip_run
            )
        except VideoError:
            pass  # fall back to one process, which reads what decodes and says so
    samples = sample_frames(video, params.segment.background_frames, total)
    context = prepare(camera, spec, samples, params, anchor=anchor)
    reader = FrameReader(video, pixel_format=TRACKING_PIXELS)
    # Frames stream through one at a time: holding even a few dozen lets glibc's heap grow for good.
    frames = _reporting(reader, execution.chunk_frames, total, progress)
    done = track_chunk(frames, context, params, tip_run=tip_run)
    return TrackedFrames(context, done, reader.decoded, reader.stopped_by)


def _track_with(
    executor: Executor,
    video: Path,
    camera: CameraModel,
    anchor: Anchor | None,
    spec: WhipSpec,
    params: TrackParams,
    execution: ExecutionParams,
    total: int,
    progress: Progress | None,
    tip_run: bool = True,
) -> TrackedFrames:
    keyframes = keyframes_or_none(video)
    count = params.segment.background_frames
    samples = seek_samples(video, count, total, keyframes)
    if samples is None:
        samples = _pool_samples(executor, video, total, count, execution.workers, keyframes)
    context = prepare(camera, spec, samples, params, anchor=anchor)
    del samples
    pieces = ranges(total, 8 * execution.workers, execution.chunk_frames, keyframes)
    futures = [
        executor.submit(_track_range, video, start, stop, context, params, tip_run) for start, stop in pieces
    ]
    done: list[FrameTrack] = []
    for future, (start, stop) in zip(futures, pieces, strict=True):
        result = future.result()
        if len(result) != stop - start:
            raise VideoError(f"{video}: range {start}-{stop} gave {len(result)} frames")
        done.extend(result)
        if progress is not None:
            progress(len(done), total)
    return TrackedFrames(context, done, len(done), None)
