"""Tracking speed and memory beside decode-only, on 1280x720 footage.

Run from the repository root: ``python benchmarks/bench_track.py``. Builds
300- and 3000-frame videos by looping the bundled sample (so the whip keeps
swinging), then for each, in a fresh process: decode only, and the whole
``run_track`` (with a camera.json made beforehand, so calibration is not
timed; process start-up and the worker pool are). Prints frames per second,
the ratio to decoding, and peak resident memory (which should not grow with
the video's length; the worker processes' memory is not included). Each is
run ``--repeat`` times (default 3), interleaved, and the shortest wall time
and least CPU time of each are reported: this machine's speed drifts by over
1.5x within an hour, mostly when the hypervisor takes CPU time for other
machines (the table's last column: the share of both cores' time stolen
during the fastest runs). On a machine others load, the wall-time ratio
measures the load as much as the tracker: the CPU-time ratio (all of
tracking's processes, workers and a fork server's included, against
decoding's, in the same session) is the steadier measure of the work; the
wall-time target assumes both cores are free.

``--against DIR`` runs every measurement in a second checkout too (its root,
e.g. main's worktree), interleaved with this one's, each child importing its
own checkout's pipeline: a before/after in one session.

``--stages N`` instead tracks the first N frames of the 3000-frame video in
this process (no workers) and prints the CPU time per frame of each stage
(inclusive: a stage's time holds that of the stages it calls), and of
decoding those frames, to see where tracking's time goes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "videos" / "sample.mp4"
CALIBRATION = REPO / "calibration" / "sample"
# This checkout's pipeline, as in the child processes (run from REPO), not an installed copy.
sys.path.insert(0, str(REPO))

CHILD = r"""
import json, os, resource, sys, time
from pathlib import Path
from pipeline.video import FrameReader
from pipeline.config import Config
from pipeline.jobs.track import TrackJob, run_track
mode, video, calibration, out = sys.argv[1:5]
start = time.perf_counter()
if mode == "decode":
    frames = sum(1 for _ in FrameReader(Path(video)))
else:
    job = TrackJob(Path(video), Path(calibration), results_dir=Path(out))
    frames = run_track(job, Config()).summary["frames"]
wall = time.perf_counter() - start
# VmHWM, not ru_maxrss: the latter keeps the forking parent's high-water mark across exec.
status = Path("/proc/self/status").read_text()
peak_mb = int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmHWM"))) / 1024
# CPU time of this process and of its reaped children (spawned workers), user + system, and of the
# processes still alive below it with their own reaped children: a fork server outlives its pool, and
# the workers it forked are its children, not this process's.
usage = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
cpu_s = sum(u.ru_utime + u.ru_stime for u in usage)
parents = {}
for stat in Path("/proc").glob("[0-9]*/stat"):
    try:
        fields = stat.read_text().rsplit(")", 1)[1].split()
    except OSError:
        continue  # gone meanwhile
    parents[int(stat.parent.name)] = (int(fields[1]), sum(int(f) for f in fields[11:15]))
below, found = {os.getpid()}, True
while found:
    found = {pid for pid, (ppid, _) in parents.items() if ppid in below and pid not in below}
    below |= found
ticks = os.sysconf("SC_CLK_TCK")
cpu_s += sum(parents[pid][1] for pid in below - {os.getpid()}) / ticks
print(json.dumps({"frames": frames, "wall_s": wall, "peak_mb": peak_mb, "cpu_s": cpu_s}))
"""


def looped_video(path: Path, frames: int) -> None:
    from pipeline.video import FrameReader, write_video

    source = list(FrameReader(SAMPLE))

    def stream():
        for index in range(frames):
            cycle, offset = divmod(index, len(source))
            yield source[offset if cycle % 2 == 0 else len(source) - 1 - offset]  # swing back and forth

    write_video(path, stream(), 240.0)


def stolen_s() -> float:
    """CPU seconds the hypervisor gave to other machines so far (the steal column of /proc/stat)."""
    fields = Path("/proc/stat").read_text().splitlines()[0].split()
    return int(fields[8]) / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0


def measure(mode: str, video: Path, out: Path, camera: Path, checkout: Path = REPO) -> dict:
    """One run of ``mode`` in a fresh process importing the pipeline of ``checkout`` (its root)."""
    stolen_before = stolen_s()
    completed = subprocess.run(
        [sys.executable, "-c", CHILD, mode, str(video), str(camera), str(out)],
        capture_output=True,
        text=True,
        check=True,
        cwd=checkout,
    )
    run = json.loads(completed.stdout.strip().splitlines()[-1])
    # Share of the machine's CPU time taken by the hypervisor during the run (0 on a quiet host).
    run["steal"] = (stolen_s() - stolen_before) / (run["wall_s"] * os.cpu_count())
    return run


def fastest(runs: list[dict]) -> dict:
    """The shortest wall time and the least CPU time over the runs (each the least disturbed by the
    rest of the machine, which slows both and, sharing the cores' caches, inflates CPU time too), and
    the frames, peak memory and steal of the fastest run."""
    quickest = min(runs, key=lambda run: run["wall_s"])
    return {**quickest, "cpu_s": min(run["cpu_s"] for run in runs)}


def label(checkout: Path) -> str:
    """A checkout's folder name and commit."""
    completed = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=checkout, check=False
    )
    return f"{checkout.name} {completed.stdout.strip()}".strip()


MODES = ("decode", "track")

# The stages timed by --stages: (module, function) in the order of a frame's tracking, each patched in the
# module that calls it (the tracker calls segment_frame and centreline by the names it imported).
STAGES = [
    ("track", "search_window"),
    ("track", "segment_frame"),
    ("segment", "bgr_pixels"),
    ("segment", "_gain"),
    ("segment", "_contrast"),
    ("segment", "_thresholds"),
    ("segment", "_above"),
    ("segment", "_wide_regions"),
    ("segment", "_bridged"),
    ("segment", "_pivot_component"),
    ("segment", "_without_halo"),
    ("segment", "_coverage_contrast"),
    ("segment", "_across_gaps"),
    ("segment", "_rejoined"),
    ("segment", "_nothing_ahead"),
    ("segment", "_end_and_axis"),
    ("track", "centreline"),
    ("skeleton", "pivot_path"),
    ("skeleton", "skeletonize"),
    ("skeleton", "_skeleton_graph"),
    ("skeleton", "_farthest"),
    ("skeleton", "_sharp_turn"),
    ("skeleton", "_spline"),
    ("skeleton", "_onto_ridge"),
    ("skeleton", "_extend_to_tip"),
    ("skeleton", "_extension_on_ridge"),
    ("skeleton", "_second_pass"),
    ("track", "_to_world"),  # pixel_to_world of the centreline
    ("track", "place_stations"),
]


def stage_table(video: Path, camera_path: Path, count: int) -> None:
    """Track the first ``count`` frames in this process; print each stage's CPU ms per frame."""
    import importlib
    import time

    import cv2

    from pipeline.camera import board_anchor
    from pipeline.config import Config
    from pipeline.jobs.calibrate import load_camera
    from pipeline.jobs.frames import TRACKING_PIXELS, sample_frames
    from pipeline.video import read_range

    cv2.setNumThreads(1)  # as in the workers
    config, camera = Config(), load_camera(camera_path)
    track = importlib.import_module("pipeline.track")
    samples = sample_frames(video, config.track.segment.background_frames, None)
    context = track.prepare(camera, config.whip, samples, config.track, anchor=board_anchor(camera))
    del samples
    start = time.process_time()
    frames = list(read_range(video, 0, count, threads=1, pixel_format=TRACKING_PIXELS))
    decode_s = time.process_time() - start
    spent: dict[str, float] = {}
    for module_name, name in STAGES:
        module = importlib.import_module(f"pipeline.{module_name}")
        setattr(module, name, _timed(getattr(module, name), name, spent))
    start = time.process_time()
    # As run_track tracks with the default config (no exposure given: the tip's end run is not measured).
    track.track_chunk(frames, context, config.track, tip_run=config.video.exposure_s > 0)
    total_s = time.process_time() - start
    print(f"{len(frames)} frames of {video.name}, one process; CPU ms per frame, inclusive")
    print("| stage | ms / frame |\n|---|---|")
    print(f"| decode (planar, one thread) | {decode_s / len(frames) * 1e3:.3f} |")
    print(f"| track_frame (all stages) | {total_s / len(frames) * 1e3:.3f} |")
    for _, name in STAGES:
        print(f"| {name} | {spent.get(name, 0.0) / len(frames) * 1e3:.3f} |")


def _timed(function, name: str, spent: dict[str, float]):
    """``function`` adding its CPU time to ``spent[name]`` (its outermost calls only, when it recurses)."""
    import functools
    import time

    depth = [0]

    @functools.wraps(function)
    def timed(*args, **kwargs):
        depth[0] += 1
        start = time.process_time()
        try:
            return function(*args, **kwargs)
        finally:
            depth[0] -= 1
            if depth[0] == 0:
                spent[name] = spent.get(name, 0.0) + time.process_time() - start

    return timed


def main() -> None:
    from pipeline.config import Config
    from pipeline.jobs.calibrate import CalibrateJob, run_calibrate

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="runs of each, interleaved; the fastest counts")
    parser.add_argument("--stages", type=int, default=0, help="per-stage CPU times over this many frames")
    parser.add_argument(
        "--against",
        type=Path,
        help="another checkout's root (e.g. main's worktree): every run is repeated there, interleaved",
    )
    arguments = parser.parse_args()
    repeat = arguments.repeat
    print("load average (1, 5, 15 min) before: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    with tempfile.TemporaryDirectory() as folder:
        camera = Path(folder) / "camera.json"
        run_calibrate(CalibrateJob(CALIBRATION, out=camera), Config())  # once, outside the timings
        if arguments.stages:
            video = Path(folder) / "loop3000.mp4"
            looped_video(video, 3000)
            stage_table(video, camera, arguments.stages)
            return
        checkouts = [REPO, *([arguments.against.resolve()] if arguments.against else [])]
        rows = []
        for frames in (300, 3000):
            video = Path(folder) / f"loop{frames}.mp4"
            looped_video(video, frames)
            runs: dict[tuple[Path, str], list[dict]] = {(c, m): [] for c in checkouts for m in MODES}
            for _ in range(repeat):  # interleaved, so a slow spell of the machine hits all alike
                for checkout in checkouts:
                    for mode in MODES:
                        out = Path(folder) / f"out{frames}{mode}"
                        runs[checkout, mode].append(measure(mode, video, out, camera, checkout))
            rows.extend(
                (frames, label(c), fastest(runs[c, "decode"]), fastest(runs[c, "track"])) for c in checkouts
            )
    print(
        "| frames | checkout | decode fps | track fps | track / decode time | track / decode CPU time "
        "| decode peak MB | track peak MB | CPU stolen (decode, track) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for frames, name, decode, track in rows:
        print(
            f"| {frames} | {name} | {decode['frames'] / decode['wall_s']:.0f} "
            f"| {track['frames'] / track['wall_s']:.0f} "
            f"| {track['wall_s'] / decode['wall_s']:.1f} | {track['cpu_s'] / decode['cpu_s']:.1f} "
            f"| {decode['peak_mb']:.0f} | {track['peak_mb']:.0f} "
            f"| {decode['steal']:.0%}, {track['steal']:.0%} |"
        )
    print("load average (1, 5, 15 min) after: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))


if __name__ == "__main__":
    main()
