"""``whip process``: one video end to end, every stage cached."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from pipeline.cli.common import EXIT_ERROR, EXIT_OK, NO_FIGURES_HELP, config_for, order_list, warn
from pipeline.cli.display import load_tracker_kernels, progress_bar, stage_line
from pipeline.cli.printing import print_fits, print_not_converged, print_verdict
from pipeline.config import STUDIES


def add(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "process",
        parents=[common],
        help="the whole job: calibrate, track, fit, report, recording (cached)",
        description="Process a video end to end: calibrate (if given a folder of views), track the 11 "
        "stations, fit K_theta for each order (grid + IPOPT), write the report and the rerun recording. "
        "Each stage is cached by the hashes of its inputs, so a re-run does only what changed. "
        "With no VIDEO, processes the bundled sample (videos/sample.mp4 with calibration/sample). "
        "Exits 1 when the result is unreliable (its gates failed); the report says why.",
    )
    parser.add_argument("video", type=Path, nargs="?", default=None, help="video file (default: the sample)")
    parser.add_argument("--calibration", type=Path, default=None, help="calibration folder or camera.json")
    parser.add_argument(
        "--orders", type=order_list, default=None, help="e.g. 4,9,19 or 'paper' (default 1,4,9,19)"
    )
    parser.add_argument("--config", type=Path, default=None, help="whip.toml (every option of every stage)")
    parser.add_argument(
        "--out", type=Path, default=None, help="results folder (default results/<video stem>)"
    )
    parser.add_argument("--no-recording", action="store_true", help="skip the rerun recording")
    parser.add_argument("--no-figures", action="store_true", help=NO_FIGURES_HELP)
    parser.add_argument(
        "--study",
        action="append",
        choices=STUDIES,
        default=[],
        help="add a study to the report: 'damping' fits --orders (default Tab. 2's twelve) under every "
        "damping law of [fit] study_laws and compares K_theta against N and the held-out errors",
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    load_tracker_kernels()
    from pipeline.jobs.process import ProcessJob, run_process

    outcome = run_process(
        ProcessJob(
            video=args.video,
            calibration=args.calibration,
            orders=args.orders,
            results_dir=args.out,
            recording=not args.no_recording,
            figures=not args.no_figures,
            config_file=args.config,
            studies=tuple(dict.fromkeys(args.study)),
        ),
        config_for(args),
        progress_for=progress_bar,
        stage_done=stage_line,
    )
    for warning in outcome.warnings:
        warn(warning)
    cached = [stage for stage, hit in outcome.cache_hits.items() if hit]
    print(f"results         {outcome.results_dir}" + (f" (cached: {', '.join(cached)})" if cached else ""))
    print_fits(outcome.fits)
    if outcome.recording is not None:
        print(
            f"recording       {outcome.recording}  "
            f"(open it with: whip view {shlex.quote(str(outcome.results_dir))})"
        )
    print(f"manifest        {outcome.manifest}")
    print(f"report          {outcome.report}")
    print_verdict(outcome.verdict)
    if outcome.failed_orders:
        print_not_converged(outcome.failed_orders)
    return EXIT_ERROR if outcome.failed_orders or not outcome.verdict.reliable else EXIT_OK
