"""Keyframes, strided range reads and the background's frame sampling, on videos made in the test."""

from __future__ import annotations

from itertools import pairwise

import cv2
import numpy as np
import pytest

from pipeline import runner
from pipeline.video import FrameReader, keyframe_indices, read_range, write_video

FRAMES = 60


def clip(path, keyframe_interval: int):
    """A 60-frame clip whose frames all differ (smooth blobs that move), and its decoded frames."""
    rng = np.random.default_rng(3)
    base = cv2.resize(
        rng.integers(0, 255, (12, 20, 3), dtype=np.uint8), (320, 192), interpolation=cv2.INTER_CUBIC
    )
    frames = [np.roll(base, 4 * index, axis=1) for index in range(FRAMES)]
    write_video(path, frames, 120.0, keyframe_interval=keyframe_interval)
    return list(FrameReader(path))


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
    strided = list(read_range(path, 13, 50, stride=7, threads=1))
    expected = decoded[13:50:7]
    assert len(strided) == len(expected)
    assert all(np.array_equal(a, b) for a, b in zip(strided, expected, strict=True))


def test_samples_seek_to_keyframes_when_every_target_has_one_near(dense):
    path, decoded = dense
    samples = runner.sample_frames(path, 6, FRAMES)
    # Targets 0, 11.8, 23.6, 35.4, 47.2, 59: the keyframes within half a stride (5 frames).
    expected = [decoded[index] for index in (0, 10, 25, 35, 45, 55)]
    assert len(samples) == len(expected)
    assert all(np.array_equal(a, b) for a, b in zip(samples, expected, strict=True))


def test_samples_come_from_one_pass_when_keyframes_are_sparse(sparse):
    path, decoded = sparse
    samples = runner.sample_frames(path, 6, FRAMES)
    expected = decoded[::10][:6]
    assert all(np.array_equal(a, b) for a, b in zip(samples, expected, strict=True))


def test_worker_sampling_gives_the_sequential_samples(sparse):
    path, decoded = sparse
    stride = 10
    parts = [runner._sample_range(path, start, stop, stride) for start, stop in [(0, 40), (40, FRAMES)]]
    samples = [frame for _, frames in parts for frame in frames]
    assert all(np.array_equal(a, b) for a, b in zip(samples, decoded[::stride], strict=True))
    assert len(samples) == len(decoded[::stride])


@pytest.mark.parametrize(
    "keyframes", [None, [0, 250, 500, 750, 1000, 1250, 1500, 1750, 2000, 2250, 2500, 2750]]
)
def test_ranges_cover_every_frame_once_and_start_at_keyframes(keyframes):
    ranges = runner._ranges(3000, 8, 32, keyframes)
    assert ranges[0][0] == 0 and ranges[-1][1] == 3000
    assert all(stop == start for (_, stop), (start, _) in pairwise(ranges))
    if keyframes:
        assert {start for start, _ in ranges} <= set(keyframes)
        assert len(ranges) >= 6
