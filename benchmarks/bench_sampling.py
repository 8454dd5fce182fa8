"""The background-sampling pass and tracking accuracy on a long video with truth, beside another checkout.

Run from the repository root:
``python benchmarks/bench_sampling.py --against /work/main [--frames 3000] [--repeat 3]``.

Builds the bundled sample looped back and forth to ``--frames`` frames (as
``bench_track.looped_video`` does; the sample's truth is looped the same way),
then, for this checkout and ``--against``'s, each in a fresh process importing
its own pipeline:

- the sampling pass alone, as tracking with workers runs it (``_pool_samples``
  with two threads beside the calling one, which reads what no worker has
  taken): its wall and CPU time (the shortest and least of ``--repeat`` runs,
  interleaved between the checkouts) and the frames it decoded, counted as
  the decoder yields them (not from either checkout's cost model);
- the whole ``run_track`` (its default worker pool), once (``--no-pivot-mm``: as if
  board.toml gave no pivot_mm, the pivot from the motion): station error
  against the truth over every valid station of the frames flagged ok (mean,
  95th percentile, tip 95th percentile, px), frames ok, the pivot the motion
  gives (px from the true pivot), and the largest station difference between
  the two checkouts' tracks (px, over stations valid in both).

Sampling CPU time is this process's own (the threads run in it).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

SAMPLE_TRUTH = REPO / "videos" / "sample.truth.parquet"
CALIBRATION = REPO / "calibration" / "sample"

CHILD = r"""
import json, sys, time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
import pipeline.video as video_module
from pipeline.config import Config
from pipeline.jobs import frames
from pipeline.jobs.track import TrackJob, run_track
from pipeline.tables import station_table
mode, video, camera, out = sys.argv[1:5]
video, out = Path(video), Path(out)
config = Config()
if mode == "sample":
    decoded = [0]
    opened = video_module._open

    class Counting:
        # The container, counting the frames its decoder yields (every frame decoded, kept or not).
        def __init__(self, container):
            self.container = container

        def __getattr__(self, name):
            return getattr(self.container, name)

        def decode(self, *args, **kwargs):
            for frame in self.container.decode(*args, **kwargs):
                decoded[0] += 1
                yield frame

    video_module._open = lambda path: Counting(opened(path))
    total = video_module.probe_video(video).frame_count
    keyframes = frames.keyframes_or_none(video)
    count = config.track.segment.background_frames
    wall, cpu = time.perf_counter(), time.process_time()
    with ThreadPoolExecutor(config.execution.workers) as pool:
        samples = frames._pool_samples(pool, video, total, count, config.execution.workers, keyframes)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    print(json.dumps({"wall_s": wall, "cpu_s": cpu, "decoded": decoded[0], "samples": len(samples)}))
else:
    outcome = run_track(TrackJob(video, Path(camera), results_dir=out / "results"), config)
    station_table(outcome.tracks.stations).to_parquet(out / "stations.parquet")
    pivot = outcome.tracks.pivot
    motion = None if pivot.motion is None else [float(v) for v in pivot.motion.pivot_px]
    print(json.dumps({"pivot_motion_px": motion, "pivot_source": pivot.source}))
"""


def looped_truth(frames: int) -> pd.DataFrame:
    """The sample's truth for its video looped back and forth as ``bench_track.looped_video`` loops it."""
    truth = pd.read_parquet(SAMPLE_TRUTH)
    length = int(truth.frame.max()) + 1
    index = np.arange(frames)
    cycle, offset = np.divmod(index, length)
    source = np.where(cycle % 2 == 0, offset, length - 1 - offset)
    mapping = pd.DataFrame({"frame": index, "source": source})
    looped = mapping.merge(truth.rename(columns={"frame": "source"}), on="source").drop(columns="source")
    return looped.sort_values(["frame", "station"]).reset_index(drop=True)


def run(checkout: Path, mode: str, video: Path, camera: Path, out: Path) -> dict:
    completed = subprocess.run(
        [sys.executable, "-c", CHILD, mode, str(video), str(camera), str(out)],
        capture_output=True,
        text=True,
        check=True,
        cwd=checkout,
        env={**os.environ, "PYTHONPATH": str(checkout)},
    )
    return json.loads(completed.stdout.strip().splitlines()[-1])


def accuracy(stations: pd.DataFrame, truth: pd.DataFrame) -> dict[str, float]:
    """Error of the valid stations of frames flagged ok against the truth (px), and the share ok."""
    from pipeline.stations import QUALITY_OK

    both = stations.merge(truth, on=["frame", "station"], suffixes=("", "_true"))
    error_px = np.hypot(both.x_px - both.x_px_true, both.y_px - both.y_px_true)
    ok = (both.quality == QUALITY_OK) & both.valid
    tips = ok & (both.station == 10)
    return {
        "mean": float(error_px[ok].mean()),
        "p95": float(np.percentile(error_px[ok], 95)),
        "tip_p95": float(np.percentile(error_px[tips], 95)),
        "ok": float((both.drop_duplicates("frame").quality == QUALITY_OK).mean()),
    }


def main() -> None:
    from bench_track import label, looped_video

    from pipeline.config import Config
    from pipeline.jobs.calibrate import CalibrateJob, run_calibrate

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", type=Path, required=True, help="another checkout's root (e.g. main)")
    parser.add_argument("--frames", type=int, default=3000, help="length of the looped video")
    parser.add_argument("--repeat", type=int, default=3, help="runs of the sampling pass, interleaved")
    parser.add_argument("--video", type=Path, help="a looped video already made (saves encoding it)")
    parser.add_argument(
        "--no-pivot-mm",
        action="store_true",
        help="track as if board.toml gave no pivot_mm (pivot from motion)",
    )
    arguments = parser.parse_args()
    checkouts = [REPO, arguments.against.resolve()]
    print("load average (1, 5, 15 min) before: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    with tempfile.TemporaryDirectory() as folder:
        camera = Path(folder) / "camera.json"
        run_calibrate(CalibrateJob(CALIBRATION, out=camera), Config())
        if arguments.no_pivot_mm:
            document = json.loads(camera.read_text())
            document["board"]["pivot_board_m"] = None
            camera.write_text(json.dumps(document))
        video = arguments.video or Path(folder) / f"loop{arguments.frames}.mp4"
        if arguments.video is None:
            looped_video(video, arguments.frames)
        truth = looped_truth(arguments.frames)
        sampling: dict[Path, list[dict]] = {checkout: [] for checkout in checkouts}
        for _ in range(arguments.repeat):
            for checkout in checkouts:
                sampling[checkout].append(run(checkout, "sample", video, camera, Path(folder)))
        tracks, pivots = {}, {}
        for number, checkout in enumerate(checkouts):
            out = Path(folder) / f"track{number}"
            out.mkdir()
            pivots[checkout] = run(checkout, "track", video, camera, out)
            tracks[checkout] = pd.read_parquet(out / "stations.parquet")
    true_pivot_px = truth[truth.station == 0][["x_px", "y_px"]].to_numpy()[0]
    print(f"{arguments.frames} frames of the bundled sample looped back and forth")
    print(
        "| checkout | sampling wall s | sampling CPU s | frames decoded | samples | mean px | p95 px "
        "| tip p95 px | frames ok | pivot from motion px |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for checkout in checkouts:
        runs = sampling[checkout]
        numbers = accuracy(tracks[checkout], truth)
        motion = pivots[checkout]["pivot_motion_px"]
        pivot = "n/a" if motion is None else f"{float(np.hypot(*(np.asarray(motion) - true_pivot_px))):.2f}"
        wall_s, cpu_s = min(r["wall_s"] for r in runs), min(r["cpu_s"] for r in runs)
        print(
            f"| {label(checkout)} | {wall_s:.2f} | {cpu_s:.2f} | {runs[0]['decoded']} | {runs[0]['samples']} "
            f"| {numbers['mean']:.3f} | {numbers['p95']:.3f} | {numbers['tip_p95']:.3f} "
            f"| {numbers['ok']:.1%} "
            f"| {pivot} ({pivots[checkout]['pivot_source']}) |"
        )
    mine, theirs = (tracks[checkout] for checkout in checkouts)
    both = mine.merge(theirs, on=["frame", "station"], suffixes=("", "_other"))
    valid = both.valid & both.valid_other
    difference_px = np.hypot(both.x_px - both.x_px_other, both.y_px - both.y_px_other)[valid]
    one_only = int((both.valid != both.valid_other).sum())
    quality_differs = both.drop_duplicates("frame")
    quality_differs = int((quality_differs.quality != quality_differs.quality_other).sum())
    for checkout in checkouts:
        frames = tracks[checkout].drop_duplicates("frame")
        counts = ", ".join(f"{flag} {n}" for flag, n in frames.quality.value_counts().items())
        print(f"{label(checkout)}: frames by quality: {counts}")
    print(
        f"max station difference between the checkouts: {difference_px.max():.4f} px "
        f"(mean {difference_px.mean():.4f}; stations valid in one only: {one_only}; "
        f"frames whose quality differs: {quality_differs})"
    )
    print("load average (1, 5, 15 min) after: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))


if __name__ == "__main__":
    main()
