"""Frame scheduling for tracking: sampling the background, splitting a video into ranges for workers.

Tracking keeps 4:2:0 frames in their planes and converts only the window it
searches; the background samples are read the same way, so both go through
the same colour conversion.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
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
    """About ``count`` frames (BGR arrays) spread evenly through the video, in this process.

    Every stride-th frame of one sequential pass (only those are converted),
    unless the keyframes are dense enough to seek to instead
    (:func:`seek_samples`).
    """
    samples = seek_samples(path, count, frame_count, keyframes_or_none(path))
    if samples is not None:
        return samples
    if frame_count is None:
        frame_count = sum(1 for _ in FrameReader(path, pixel_format="gray"))
    stride = sample_stride(frame_count, count)
    try:
        samples = _read_samples(path, 0, frame_count, stride)[:count]
        if len(samples) == min(count, len(range(0, frame_count, stride))):
            return samples
    except VideoError:
        pass  # no timestamps or missing frames: count frames as they decode
    reader = FrameReader(path, pixel_format=TRACKING_PIXELS)
    return [bgr_pixels(frame) for index, frame in enumerate(reader) if index % stride == 0][:count]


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
    (every stride-th frame), read by the ``executor``'s workers and by this process while they start.

    The targets are split in ``workers`` ranges and each range in its keyframe intervals, one task
    each, decoded from its keyframe to its last sample only and seeking to the next keyframe after it:
    the frames after an interval's last sample are never decoded (a sixth of them for 31 samples of
    3000 frames with keyframes every 250). A tracking pool's workers are forked from a server that
    first imports the tracker (about a second) and this process would wait meanwhile, a core idle:
    it reads the intervals that no worker has taken yet instead, from the last, and the workers take
    theirs from the first. The same frames, in the same order, sooner. Only a pool's own futures
    (processes' or threads') say whether a worker has taken their task, their cancel failing once one
    has; another executor's (a cluster's, whose futures follow tasks they cannot see start) are waited
    for, not read again here.

    Raises
    ------
    VideoError
        If the video has no timestamps to seek by, or frames are missing.
    """
    stride = sample_stride(total, count)
    groups = [
        group
        for start, stop in ranges(total, workers, stride, keyframes)
        for group in _keyframe_groups(range(-(-start // stride) * stride, stop, stride), keyframes)
    ]
    futures = [executor.submit(_read_samples, video, low, high, stride, threads=1) for low, high in groups]
    read_here: dict[int, list[np.ndarray]] = {}
    if isinstance(executor, (ProcessPoolExecutor, ThreadPoolExecutor)):
        for index in reversed(range(len(futures))):
            if futures[index].cancel():  # not started by a worker: read here
                low, high = groups[index]
                read_here[index] = _read_samples(video, low, high, stride, threads=1)
    samples = [
        frame
        for index, future in enumerate(futures)
        for frame in (read_here[index] if index in read_here else future.result())
    ]
    expected = len(range(0, total, stride))
    if len(samples) != expected:
        raise VideoError(f"{video}: sampling gave {len(samples)} frames, expected {expected}")
    return samples[:count]


def _keyframe_groups(targets: range, keyframes: list[int] | None) -> list[tuple[int, int]]:
    """The ``targets`` (a range with a step) as (first, last + 1) runs, one per keyframe interval they
    fall in (one run without ``keyframes``)."""
    if not targets:
        return []
    if not keyframes:
        return [(targets[0], targets[-1] + 1)]
    keys = np.asarray(sorted(keyframes))
    interval = np.searchsorted(keys, np.asarray(targets), side="right")
    runs = np.split(np.asarray(targets), np.flatnonzero(np.diff(interval)) + 1)
    return [(int(run[0]), int(run[-1]) + 1) for run in runs]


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
