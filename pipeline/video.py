"""Reading and writing video files with PyAV, one frame at a time.

Frames are decoded lazily so memory stays flat whatever the video's length.
A video that stops decoding part-way (truncated, corrupt) yields the frames
that decode and records why it stopped, so the caller can say how many were
used instead of failing outright.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from pipeline.errors import PipelineError
from pipeline.records import PlanarFrame, bgr_pixels

# rerun's browser decoder plays H.264 only without B-frames.
H264_OPTIONS = {"bf": "0", "preset": "medium"}


def _pixels(frame: av.VideoFrame, pixel_format: str) -> np.ndarray | PlanarFrame:
    """The decoded frame as an array in ``pixel_format``, or for "planar" a :class:`PlanarFrame`.

    "planar" keeps an even-sized limited-range yuv420p frame in its planes
    (views, no copy) and converts any other frame to a BGR array.
    """
    if pixel_format != "planar":
        return frame.to_ndarray(format=pixel_format)
    full_range = frame.color_range == FULL_RANGE  # cv2's conversion assumes limited range
    if frame.format.name != "yuv420p" or full_range or frame.width % 2 or frame.height % 2:
        return frame.to_ndarray(format="bgr24")
    luma, blue, red = (
        np.frombuffer(memoryview(plane), np.uint8).reshape(plane.height, plane.line_size)[:, : plane.width]
        for plane in frame.planes
    )
    return PlanarFrame(luma, blue, red)


class VideoError(PipelineError):
    """A video file is missing, unreadable or empty."""


@dataclass(frozen=True)
class VideoInfo:
    """What a video file declares about itself.

    Attributes
    ----------
    width, height : int, pixels
    fps : float
        Average frame rate, frames per second.
    frame_count : int or None
        Frames the container declares (0 or None when it does not say).
    codec : str
    pixel_format : str
        FFmpeg's name of the decoded pixel format ("yuv420p", "gray", "yuv444p10le", ...).
    full_range : bool
        Full-range ("JPEG") levels rather than the limited range of broadcast video.
    timestamp_fps : float or None
        The frame rate the packets' timestamps give (over the first packets),
        None when they carry none.
    """

    width: int
    height: int
    fps: float
    frame_count: int | None
    codec: str
    pixel_format: str = ""
    full_range: bool = False
    timestamp_fps: float | None = None

    @property
    def greyscale(self) -> bool:
        """Luminance only: the pixel format has no colour planes."""
        return self.pixel_format.startswith(("gray", "y8", "ya")) or self.pixel_format in ("monob", "monow")

    @property
    def bits_per_sample(self) -> int:
        """Bits of each colour sample (8 for ordinary footage)."""
        try:
            return int(av.VideoFormat(self.pixel_format).components[0].bits)
        except (ValueError, IndexError, TypeError):
            return 8


def _frame_rate(stream: av.video.stream.VideoStream, path: Path) -> Fraction:
    """The stream's average frame rate (or FFmpeg's guess), frames per second."""
    rate = stream.average_rate or stream.guessed_rate or stream.base_rate
    if not rate:
        raise VideoError(f"{path}: the video does not declare a frame rate; re-encode it with one")
    return Fraction(rate)


def _open(path: Path) -> av.container.InputContainer:
    if not path.is_file():
        raise VideoError(f"{path}: no such video file; check the path")
    if path.stat().st_size == 0:
        raise VideoError(f"{path}: the file is empty (0 bytes); copy the video again")
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, UnicodeDecodeError) as error:
        raise VideoError(
            f"{path}: not a video file FFmpeg can read ({error}); give an .mp4/.avi/.mov"
        ) from None
    if not container.streams.video:
        container.close()
        raise VideoError(f"{path}: the file has no video frames (no video stream); give a video with frames")
    return container


def probe_video(path: Path, *, timestamp_packets: int = 0) -> VideoInfo:
    """Read a video's header (size, frame rate, codec, pixel format) without decoding it.

    With ``timestamp_packets`` > 0, also the frame rate of that many packets'
    timestamps (demuxed, not decoded: a few milliseconds).
    """
    container = _open(path)
    try:
        stream = container.streams.video[0]
        context = stream.codec_context
        return VideoInfo(
            width=context.width,
            height=context.height,
            fps=float(_frame_rate(stream, path)),
            frame_count=int(stream.frames) or None,
            codec=context.name,
            pixel_format=str(context.pix_fmt or ""),
            full_range=int(getattr(context, "color_range", 0) or 0) == FULL_RANGE,
            timestamp_fps=_timestamp_rate(container, stream, timestamp_packets)
            if timestamp_packets
            else None,
        )
    finally:
        container.close()


FULL_RANGE = 2  # FFmpeg's AVCOL_RANGE_JPEG


def _timestamp_rate(container, stream, count: int) -> float | None:
    """Frames per second from the median interval of the first ``count`` packets' timestamps."""
    time_base = Fraction(stream.time_base or 1)
    pts = []
    try:
        for packet in container.demux(stream):
            if packet.pts is not None:
                pts.append(packet.pts)
            if len(pts) >= count:
                break
    except av.error.FFmpegError:
        pass  # a damaged tail: the packets read so far still say the rate
    # Over the whole span rather than the median step: containers such as Matroska round each
    # timestamp to a millisecond, which makes single steps at 240 fps 4 or 5 ms.
    unique = np.unique(pts)
    if unique.size < 2:
        return None
    return float((unique.size - 1) / (float(unique[-1] - unique[0]) * time_base))


class FrameReader:
    """Iterate over a video's frames lazily.

    After iteration, ``decoded`` is the number of frames read and ``stopped_by``
    the decoding error that ended it early (None if the file ended normally).

    Parameters
    ----------
    path : Path
    pixel_format : {"bgr24", "gray", "planar"}
        Format of the frames yielded: (H, W, 3) or (H, W) uint8 arrays, or
        for "planar" :class:`PlanarFrame` where the video is 4:2:0 (BGR
        arrays otherwise).
    """

    def __init__(self, path: Path, *, pixel_format: str = "bgr24") -> None:
        self.path = Path(path)
        self.pixel_format = pixel_format
        self.info = probe_video(self.path)
        self.decoded = 0
        self.stopped_by: str | None = None

    def __iter__(self) -> Iterator[np.ndarray | PlanarFrame]:
        container = _open(self.path)
        try:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            decoder = container.decode(stream)
            while True:
                try:
                    frame = next(decoder)
                except StopIteration:
                    return
                except (av.error.FFmpegError, EOFError) as error:
                    self.stopped_by = str(error)
                    return
                self.decoded += 1
                yield _pixels(frame, self.pixel_format)
        finally:
            container.close()


def keyframe_indices(path: Path) -> list[int]:
    """Indices of the keyframes of a constant-frame-rate video, sorted, read from its packets (no decoding).

    Raises
    ------
    VideoError
        If the packets carry no timestamps.
    """
    container = _open(Path(path))
    try:
        stream = container.streams.video[0]
        fps = float(_frame_rate(stream, path))
        time_base = Fraction(stream.time_base or 1)
        first_pts = stream.start_time or 0
        indices = []
        for packet in container.demux(stream):
            if packet.is_keyframe:
                if packet.pts is None:
                    raise VideoError(f"{path}: packets without timestamps; cannot seek")
                indices.append(round(float((packet.pts - first_pts) * time_base) * fps))
        return sorted(indices)
    except av.error.FFmpegError as error:
        raise VideoError(f"{path}: reading packets failed ({error})") from None
    finally:
        container.close()


def read_range(
    path: Path, start: int, stop: int, *, pixel_format: str = "bgr24", stride: int = 1, threads: int = 0
) -> Iterator[np.ndarray | PlanarFrame]:
    """Frames ``start``, ``start + stride``, ... below ``stop`` of a constant-frame-rate video.

    Seeks to the keyframe before ``start`` first, decodes every frame from
    there, and converts only the ones yielded. Frame indices come from
    presentation timestamps (index = (pts - first pts) x time base x fps).
    ``pixel_format`` as for :class:`FrameReader`.
    ``threads`` = 1 decodes in this thread only (for worker processes that
    already share the cores); 0 lets FFmpeg choose.

    Raises
    ------
    VideoError
        If the stream has no timestamps to seek by, or frames are missing inside the range.
    """
    container = _open(Path(path))
    try:
        stream = container.streams.video[0]
        if threads:
            stream.codec_context.thread_count = threads
        fps = float(_frame_rate(stream, path))
        time_base = Fraction(stream.time_base or 1)
        first_pts = stream.start_time or 0
        if start > 0:
            container.seek(first_pts + int(start / fps / time_base), stream=stream, backward=True)
        expected = start
        for frame in container.decode(stream):
            if frame.pts is None:
                raise VideoError(f"{path}: frames without timestamps; cannot split the video for workers")
            index = round(float((frame.pts - first_pts) * time_base) * fps)
            if index < start:
                continue
            if index >= stop:
                return
            if index != expected:
                raise VideoError(
                    f"{path}: frame {expected} is missing (found {index}); the frame rate varies"
                )
            expected += 1
            if (index - start) % stride == 0:
                yield _pixels(frame, pixel_format)
    except av.error.FFmpegError as error:
        raise VideoError(f"{path}: decoding failed at frame {expected} ({error})") from None
    finally:
        container.close()


def write_video(
    path: Path,
    frames: Iterable[np.ndarray | PlanarFrame],
    fps: float,
    *,
    crf: int = 20,
    keyframe_interval: int = 250,
) -> int:
    """Encode frames (BGR (H, W, 3) uint8, or PlanarFrames) as H.264 yuv420p without B-frames.

    A keyframe comes at least every ``keyframe_interval`` frames (libx264's
    default 250). Writes to ``path`` directly; callers wanting atomicity pass
    a temporary name and rename. Returns the number of frames written.
    """
    # faststart puts the index first, so a copy cut short still decodes up to the cut.
    container = av.open(str(path), mode="w", format="mp4", options={"movflags": "faststart"})
    try:
        stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        stream.pix_fmt = "yuv420p"
        stream.options = {**H264_OPTIONS, "crf": str(crf), "g": str(keyframe_interval)}
        count = 0
        for frame_or_planes in frames:
            image = bgr_pixels(frame_or_planes)
            if count == 0:
                stream.height, stream.width = image.shape[:2]
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="bgr24")
            container.mux(stream.encode(frame))
            count += 1
        if count == 0:
            raise VideoError(f"{path}: no frames to write")
        container.mux(stream.encode(None))
    finally:
        container.close()
    return count
