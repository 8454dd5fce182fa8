"""Tracking speed and memory beside decode-only, on 1280x720 footage.

Run from the repository root: ``python benchmarks/bench_track.py``. Builds
300- and 3000-frame videos by looping the bundled sample (so the whip keeps
swinging), then for each, in a fresh process: decode only, and the whole
``run_track`` (with a camera.json made beforehand, so calibration is not
timed; process start-up and the worker pool are). Prints frames per second,
the ratio to decoding, and peak resident memory (which should not grow with
the video's length; the worker processes' memory is not included).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "videos" / "sample.mp4"
CALIBRATION = REPO / "calibration" / "sample"

CHILD = r"""
import json, sys, time
from pathlib import Path
from pipeline.video import FrameReader
from pipeline.runner import run_track
mode, video, calibration, out = sys.argv[1:5]
start = time.perf_counter()
if mode == "decode":
    frames = sum(1 for _ in FrameReader(Path(video)))
else:
    frames = run_track(Path(video), Path(calibration), out_dir=Path(out)).summary["frames"]
wall = time.perf_counter() - start
# VmHWM, not ru_maxrss: the latter keeps the forking parent's high-water mark across exec.
status = Path("/proc/self/status").read_text()
peak_mb = int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmHWM"))) / 1024
print(json.dumps({"frames": frames, "wall_s": wall, "peak_mb": peak_mb}))
"""


def looped_video(path: Path, frames: int) -> None:
    from pipeline.video import FrameReader, write_video

    source = list(FrameReader(SAMPLE))

    def stream():
        for index in range(frames):
            cycle, offset = divmod(index, len(source))
            yield source[offset if cycle % 2 == 0 else len(source) - 1 - offset]  # swing back and forth

    write_video(path, stream(), 240.0)


def measure(mode: str, video: Path, out: Path, camera: Path) -> dict:
    completed = subprocess.run(
        [sys.executable, "-c", CHILD, mode, str(video), str(camera), str(out)],
        capture_output=True,
        text=True,
        check=True,
        cwd=REPO,
    )
    return json.loads(completed.stdout.strip().splitlines()[-1])


def main() -> None:
    from pipeline.runner import run_calibrate

    with tempfile.TemporaryDirectory() as folder:
        camera = Path(folder) / "camera.json"
        run_calibrate(CALIBRATION, out=camera)  # once, outside the timings
        rows = []
        for frames in (300, 3000):
            video = Path(folder) / f"loop{frames}.mp4"
            looped_video(video, frames)
            decode = measure("decode", video, Path(folder) / "out", camera)
            track = measure("track", video, Path(folder) / f"out{frames}", camera)
            rows.append((frames, decode, track))
    print("| frames | decode fps | track fps | track / decode time | decode peak MB | track peak MB |")
    print("|---|---|---|---|---|---|")
    for frames, decode, track in rows:
        print(
            f"| {frames} | {decode['frames'] / decode['wall_s']:.0f} "
            f"| {track['frames'] / track['wall_s']:.0f} "
            f"| {track['wall_s'] / decode['wall_s']:.1f} | {decode['peak_mb']:.0f} | {track['peak_mb']:.0f} |"
        )


if __name__ == "__main__":
    main()
