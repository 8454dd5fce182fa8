"""``whip track``: the whip's 11 stations in every frame of a video."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.cli.common import EXIT_ERROR, EXIT_OK, config_for, warn
from pipeline.cli.display import load_tracker_kernels, progress_bar
from pipeline.cli.printing import print_failed


def add(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "track",
        parents=[common],
        help="track the whip's 11 stations in every frame of a video",
        description="Segment and skeletonise the whip in every frame, place the 11 arc-length stations "
        "(base, 9 interior, tip) in pixels and metres, find the release instant, and write "
        "tracks.parquet and .csv into the results folder. Exits 1 when a tracking gate fails.",
    )
    parser.add_argument("video", type=Path, help="video file (mp4, avi, mov, mkv, ...)")
    parser.add_argument(
        "--calibration",
        type=Path,
        required=True,
        help="calibration folder (with camera.json or board.toml + views/) or a camera.json",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="results folder (default results/<video stem>)"
    )
    parser.add_argument("--config", type=Path, default=None, help="whip.toml ([whip], [track.*], [video])")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    load_tracker_kernels()
    from pipeline.jobs.track import TrackJob, run_track

    outcome = run_track(
        TrackJob(args.video, args.calibration, results_dir=args.out),
        config_for(args),
        progress=progress_bar("track"),
    )
    for warning in outcome.warnings:
        warn(warning)
    numbers = outcome.summary
    print(f"frames          {numbers['frames']} at {numbers['fps']:g} fps")
    print(
        f"release         frame {numbers['release_frame']} "
        f"(t = {numbers['release_time_s']:.4f} s on the video's clock)"
    )
    print(f"frames ok       {100 * numbers['share_ok']:.1f} %")
    print(f"median length   {100 * numbers['median_length_ratio']:.2f} % of L")
    print(f"tracks          {outcome.tracks_path}")
    print_failed(outcome.failed)
    return EXIT_ERROR if outcome.failed else EXIT_OK
