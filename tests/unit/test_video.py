"""Keyframes, strided range reads, planar frames and the background's sampling, on videos made in the test."""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from itertools import pairwise
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.jobs import frames as scheduling
from pipeline.records import PlanarFrame, bgr_pixels
from pipeline.video import FrameReader, _pixels, keyframe_indices, read_range, write_video

FRAMES = 60


def clip(path, keyframe_interval: int):
    """A 60-frame clip whose frames all differ (smooth blobs that move), and its decoded frames."""
    rng = np.random.default_rng(3)
    base = cv2.resize(
        rng.integers(0, 255, (12, 20, 3), dtype=np.uint8), (320, 192), interpolation=cv2.INTER_CUBIC
    )
    frames = [np.roll(base, 4 * index, axis=1) for index in range(FRAMES)]
    write_video(path, frames, 120.0, keyframe_interval=keyframe_interval)
    return [bgr_pixels(frame) for frame in FrameReader(path, pixel_format=scheduling.TRACKING_PIXELS)]


def same_frames(got, expected) -> bool:
    """Equal counts and pixels (frames read for tracking compared through their BGR conversion)."""
    return len(got) == len(expected) and all(
        np.array_equal(bgr_pixels(a), b) for a, b in zip(got, expected, strict=True)
    )


@pytest.fixture(scope="module")
def dense(tmp_path_factory):
    path = tmp_path_factory.mktemp("dense") / "dense.mp4"
    return path, clip(path, 5)


@pytest.fixture(scope="module")
def sparse(tmp_path_factory):
    path = tmp_path_factory.mktemp("sparse") / "sparse.mp4"
    return path, clip(path, 40)


def test_keyframes_are_where_the_encoder_put_them(dense, sparse):
    assert keyframe_indices(dense[0]) == list(range(0, FRAMES, 5))
    assert keyframe_indices(sparse[0]) == [0, 40]


def test_a_strided_range_is_the_same_frames_as_a_sequential_read(sparse):
    path, decoded = sparse
    strided = list(read_range(path, 13, 50, stride=7, threads=1, pixel_format="planar"))
    assert same_frames(strided, decoded[13:50:7])
    swscaled = list(read_range(path, 13, 50, stride=7, threads=1))
    assert same_frames(swscaled, list(FrameReader(path))[13:50:7])


def test_samples_seek_to_keyframes_when_every_target_has_one_near(dense):
    path, decoded = dense
    samples = scheduling.sample_frames(path, 6, FRAMES)
    # Targets 0, 11.8, 23.6, 35.4, 47.2, 59: the keyframes within half a stride (5 frames).
    assert same_frames(samples, [decoded[index] for index in (0, 10, 25, 35, 45, 55)])


def test_samples_come_from_one_pass_when_it_costs_no_more_than_a_keyframe_interval(sparse):
    """4 samples, stride 15: 0, 15, 30 after keyframe 0 and 45 after 40, 31 + 6 = 37 frames decoded,
    within the longest interval (40): every stride-th frame, as always."""
    path, decoded = sparse
    assert scheduling.sample_runs(FRAMES, 4, [0, 40]) == [range(0, 31, 15), range(45, 46, 15)]
    samples = scheduling.sample_frames(path, 4, FRAMES)
    assert same_frames(samples, decoded[::15])


def test_samples_stay_every_stride_th_frame_without_a_second_interval_for_a_window(sparse):
    """6 samples, stride 10: 0-30 and 40-50 decode 31 + 11 = 42 frames, over the longest interval
    (40), but the middle frame (30) is in the first interval, so no second window: every stride-th
    frame stays."""
    path, decoded = sparse
    assert scheduling.sample_runs(FRAMES, 6, keyframe_indices(path)) == [range(0, 31, 10), range(40, 51, 10)]
    assert same_frames(scheduling.sample_frames(path, 6, FRAMES), decoded[::10])


@pytest.fixture(scope="module")
def gops(tmp_path_factory):
    path = tmp_path_factory.mktemp("gops") / "gops.mp4"
    return path, clip(path, 12)


def test_samples_are_two_windows_and_a_keyframe_when_one_pass_costs_more(gops):
    """15 samples, stride 4, keyframes every 12: 3 samples up to 8 frames into each of 5 intervals, 45
    frames decoded. Instead: 7 (under half of 15) through the first interval and 7 through the one
    holding the middle frame (30: 24-35), (12 - 1) // 6 = 1 apart, and the last keyframe:
    7 + 7 + 1 = 15 frames, a saving over the longest interval (12)."""
    path, decoded = gops
    keyframes = keyframe_indices(path)
    assert keyframes == [0, 12, 24, 36, 48]
    runs = scheduling.sample_runs(FRAMES, 15, keyframes)
    targets = [*range(7), *range(24, 31), 48]
    assert [index for run in runs for index in run] == targets
    assert scheduling.decode_cost(runs, keyframes) == brute_cost(targets, keyframes) == 15
    assert brute_cost(list(range(0, FRAMES, 4)), keyframes) == 45
    assert same_frames(scheduling.sample_frames(path, 15, FRAMES), [decoded[index] for index in targets])
    with ThreadPoolExecutor(2) as pool:
        samples = scheduling._pool_samples(pool, path, FRAMES, 15, 2, keyframes)
    assert same_frames(samples, [decoded[index] for index in targets])


@pytest.mark.parametrize("count", [6, 9])  # strides 10 and 7
def test_pool_sampling_gives_the_sequential_samples(dense, sparse, gops, count):
    """Each keyframe interval (or, without keyframes, each worker's range) is one task, decoded up to
    its last sample only; the samples are the frames of :func:`sample_runs`, as one process reads them."""
    for path, decoded in (dense, sparse, gops):
        for keyframes in (keyframe_indices(path), None):
            targets = [index for run in scheduling.sample_runs(FRAMES, count, keyframes) for index in run]
            with ThreadPoolExecutor(2) as pool:
                samples = scheduling._pool_samples(pool, path, FRAMES, count, 2, keyframes)
            assert same_frames(samples, [decoded[index] for index in targets])
            if keyframes is None:
                assert targets == list(range(0, FRAMES, scheduling.sample_stride(FRAMES, count)))
    # The one-process read of the sparse clip (no keyframe near enough to every target to seek to).
    targets = [
        index for run in scheduling.sample_runs(FRAMES, count, keyframe_indices(sparse[0])) for index in run
    ]
    assert same_frames(scheduling.sample_frames(sparse[0], count, FRAMES), [sparse[1][i] for i in targets])


def test_pool_sampling_reads_here_what_no_worker_has_taken(dense):
    """With the one worker busy, this process reads every interval itself: the same frames."""
    path, decoded = dense
    release = threading.Event()
    with ThreadPoolExecutor(1) as pool:
        busy = pool.submit(release.wait)
        samples = scheduling._pool_samples(pool, path, FRAMES, 6, 2, keyframe_indices(path))
        release.set()
        assert busy.result()
    assert same_frames(samples, decoded[::10][:6])


class _RelayExecutor(Executor):
    """Futures that follow tasks run elsewhere and never show them running (as a cluster's do)."""

    def __init__(self) -> None:
        self.inner = ThreadPoolExecutor(1)
        self.relays: list[Future] = []

    def submit(self, fn, /, *args, **kwargs):
        relay: Future = Future()
        self.relays.append(relay)
        self.inner.submit(lambda: relay.cancelled() or relay.set_result(fn(*args, **kwargs)))
        return relay


def test_pool_sampling_reads_each_interval_once_whatever_the_executors_futures_say(dense, monkeypatch):
    """A cluster's futures can be cancelled while their task runs, so sampling cancels none: every
    interval is read exactly once, by the executor or here, and the samples are the same frames."""
    path, decoded = dense
    reads: list[tuple[int, int]] = []
    read = scheduling._read_samples

    def counted(video, start, stop, stride, *, threads=0):
        reads.append((start, stop))
        return read(video, start, stop, stride, threads=threads)

    monkeypatch.setattr(scheduling, "_read_samples", counted)
    executor = _RelayExecutor()
    samples = scheduling._pool_samples(executor, path, FRAMES, 6, 2, keyframe_indices(path))
    executor.inner.shutdown()
    assert len(reads) > 1  # one read per keyframe interval
    assert len(set(reads)) == len(reads)  # none read twice
    assert not any(relay.cancelled() for relay in executor.relays)
    assert same_frames(samples, decoded[::10][:6])


def test_pool_sampling_gives_free_workers_the_cheapest_reads(gops, monkeypatch):
    """Workers that are up take reads as they come free, cheapest first, while this process reads the
    dearest: with the executor's worker free from the start, it reads the cheapest interval."""
    path, decoded = gops
    keyframes = keyframe_indices(path)
    here = threading.get_ident()
    where: dict[tuple[int, int], bool] = {}
    read = scheduling._read_samples

    def recorded(video, start, stop, stride, *, threads=0):
        where[start, stop] = threading.get_ident() == here
        if where[start, stop]:
            time.sleep(0.2)  # a read here outlasts the starter thread's submit however loaded the machine
        return read(video, start, stop, stride, threads=threads)

    monkeypatch.setattr(scheduling, "_read_samples", recorded)
    with ThreadPoolExecutor(1) as pool:
        pool.submit(int).result()  # the worker thread is up
        samples = scheduling._pool_samples(pool, path, FRAMES, 15, 1, keyframes)
    runs = scheduling.sample_runs(FRAMES, 15, keyframes)
    assert same_frames(samples, [decoded[index] for run in runs for index in run])
    costs = {key: scheduling.decode_cost([range(key[0], key[1])], keyframes) for key in where}
    cheapest = min(costs, key=costs.__getitem__)
    assert not where[cheapest]  # a worker's
    assert len(where) == len(runs)


def test_tracking_workers_are_forked_with_the_tracker_already_imported(sparse):
    """The tracking pool's workers come from the fork server, which imported the tracker once; they
    sample the same frames as this process."""
    path, decoded = sparse
    # eval: a builtin, so unpickling the task imports nothing that would answer the question itself.
    imported = "'pipeline.jobs.frames' in __import__('sys').modules"
    with scheduling.tracking_pool(2) as pool:
        first = [pool.submit(eval, imported) for _ in range(2)]
        parents = {pool.submit(os.getppid).result() for _ in range(4)}
        part = pool.submit(scheduling._read_samples, path, 0, FRAMES, 10, threads=1).result()
    assert all(future.result() for future in first)
    assert os.getpid() not in parents and len(parents) == 1
    assert same_frames(part, decoded[::10])


def test_sampling_stops_each_keyframe_interval_at_its_last_sample():
    assert scheduling._keyframe_runs(range(0, 60, 7), [0, 40]) == [range(0, 36, 7), range(42, 57, 7)]
    assert scheduling._keyframe_runs(range(40, 40, 7), [0]) == []
    # Decoded from each run's keyframe to its last frame: 0-35 and 40-56.
    assert scheduling.decode_cost([range(0, 36, 7), range(42, 57, 7)], [0, 40]) == 36 + 17
    assert scheduling._within(range(3, 60, 7), 20, 40) == range(24, 39, 7)
    assert scheduling._within(range(3, 60, 7), 0, 3) == range(3, 3, 7)


KEYFRAME_INTERVAL = 250  # libx264's default, as write_video encodes


def brute_cost(targets: list[int], keyframes: list[int]) -> int:
    """Frames decoded for ``targets``, independently of the module: per keyframe interval, from its
    keyframe through its last target."""
    last: dict[int, int] = {}
    for target in targets:
        key = max(k for k in keyframes if k <= target)
        last[key] = max(last.get(key, target), target)
    return sum(end - key + 1 for key, end in last.items())


def test_sampling_a_long_video_decodes_a_fifth_of_the_frames_spread_through_it():
    """3000 frames, keyframes every 250, 31 samples: every 97th frame decodes 2427 frames. Instead:
    15 through the first interval and 15 through the one holding frame 1500, (250 - 1) // 14 = 17
    apart, and the last keyframe: 239 + 239 + 1 = 479 frames, under a quarter."""
    keyframes = list(range(0, 3000, KEYFRAME_INTERVAL))
    even = list(range(0, 3000, 97))
    assert brute_cost(even, keyframes) == 2427
    runs = scheduling.sample_runs(3000, 31, keyframes)
    targets = [index for run in runs for index in run]
    assert targets == [*range(0, 239, 17), *range(1500, 1739, 17), 2750]
    assert brute_cost(targets, keyframes) == scheduling.decode_cost(runs, keyframes) == 479
    assert brute_cost(targets, keyframes) <= 2427 / 4
    per_interval = np.bincount(np.searchsorted(keyframes, targets, side="right") - 1)
    assert per_interval.max() < 31 / 2


def test_the_bundled_sample_keeps_every_stride_th_frame():
    """252 frames, keyframes at 0 and 250: every 9th frame (0-243) decodes 244 frames, within one
    keyframe interval: today's samples exactly, so its tracks do not move."""
    sample = Path(__file__).resolve().parents[2] / "videos" / "sample.mp4"
    keyframes = keyframe_indices(sample)
    assert keyframes == [0, 250]
    assert scheduling.sample_runs(252, 31, keyframes) == [range(0, 252, 9)]


@settings(max_examples=300, deadline=None)
@given(
    frame_count=st.integers(1, 6000),
    count=st.integers(3, 255),
    interval=st.integers(1, 600),
    extra=st.lists(st.integers(1, 5999), max_size=8),
)
def test_sample_runs_never_cost_more_than_every_stride_th_frame(frame_count, count, interval, extra):
    """Whatever the keyframes: the samples are as many as every stride-th frame, in the video, sorted,
    each run inside one keyframe interval; they decode no more frames than the stride-th frames do,
    and where they differ, over a keyframe interval fewer, with no interval holding half of them,
    from frame 0 to past the middle; where the stride-th frames cost no more than the longest
    keyframe interval, or there are no keyframes, they are exactly those frames."""
    keyframes = sorted({*range(0, frame_count, interval), *(k for k in extra if k < frame_count)})
    stride = scheduling.sample_stride(frame_count, count)
    even = list(range(0, frame_count, stride))
    runs = scheduling.sample_runs(frame_count, count, keyframes)
    targets = [index for run in runs for index in run]
    assert len(targets) == len(even) <= count
    assert targets == sorted(set(targets)) and targets[0] >= 0 and targets[-1] < frame_count
    for run in runs:
        assert len({int(np.searchsorted(keyframes, index, side="right")) for index in run}) == 1
    cost, today = brute_cost(targets, keyframes), brute_cost(even, keyframes)
    longest = max(np.diff([*keyframes, frame_count]))
    assert cost <= today
    if targets != even:
        assert cost + longest < today
        held = np.bincount(np.searchsorted(keyframes, targets, side="right") - 1)
        assert held.max() < len(targets) / 2
        assert targets[0] == 0 and targets[-1] >= frame_count // 2
    if today <= longest:
        assert targets == even
    assert scheduling.sample_runs(frame_count, count, None) == [range(0, frame_count, stride)]


@pytest.mark.parametrize(
    "keyframes", [None, [0, 250, 500, 750, 1000, 1250, 1500, 1750, 2000, 2250, 2500, 2750]]
)
def test_ranges_cover_every_frame_once_and_start_at_keyframes(keyframes):
    ranges = scheduling.ranges(3000, 8, 32, keyframes)
    assert ranges[0][0] == 0 and ranges[-1][1] == 3000
    assert all(stop == start for (_, stop), (start, _) in pairwise(ranges))
    if keyframes:
        assert {start for start, _ in ranges} <= set(keyframes)
        assert len(ranges) >= 6


# cv2's BT.601 conversion (chroma repeated over its 2x2 block) against FFmpeg's swscale (chroma
# interpolated): on smooth colours they differ by rounding and interpolation only.
SWSCALE_MEAN_GREY = 1.5
SWSCALE_MAX_GREY = 6


@settings(max_examples=25, deadline=None)
@given(x0=st.integers(0, 300), y0=st.integers(0, 180), width=st.integers(1, 120), height=st.integers(1, 90))
def test_a_planar_window_is_that_window_of_the_whole_conversion(sparse, x0, y0, width, height):
    frame = next(read_range(sparse[0], 20, 21, pixel_format="planar"))
    window = (x0, y0, min(x0 + width, 320), min(y0 + height, 192))
    whole = frame.bgr()
    assert np.array_equal(frame.bgr(window), whole[window[1] : window[3], window[0] : window[2]])


def test_planar_conversion_agrees_with_ffmpegs(sparse):
    path, decoded = sparse
    difference = np.abs(decoded[20].astype(int) - list(FrameReader(path))[20])
    assert difference.mean() < SWSCALE_MEAN_GREY and difference.max() <= SWSCALE_MAX_GREY


def test_only_limited_range_420_frames_stay_planar():
    rgb = np.random.default_rng(0).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
    assert isinstance(_pixels(frame.reformat(format="yuv420p"), "planar"), PlanarFrame)
    for other in (frame, frame.reformat(format="yuv444p"), frame.reformat(format="yuvj420p")):
        pixels = _pixels(other, "planar")
        assert isinstance(pixels, np.ndarray) and pixels.shape == (64, 96, 3)
    odd = av.VideoFrame.from_ndarray(rgb[:63, :95].copy(), format="rgb24").reformat(format="yuv420p")
    assert isinstance(_pixels(odd, "planar"), np.ndarray)
