"""``whip batch``: a study of many videos through ``whip process``, here or on a Dask cluster."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from pipeline.cli.common import EXIT_BUG, EXIT_ERROR, EXIT_OK, config_for, integer, order_list, warn
from pipeline.cli.display import BatchDisplay, load_tracker_kernels
from pipeline.cli.printing import print_study


def add(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "batch",
        parents=[common],
        help="a study of many videos through whip process, on this machine or a Dask cluster",
        description="Run every video of a study through whip process (the same stages and per-stage cache) "
        "on a Dask cluster, into results/<study>/<video>/, then write study.csv, study.parquet and "
        "study.html across the videos. STUDY is a folder of videos, a folder with videos.csv or videos.toml, "
        "or such a table (one row per video: video, calibration, optional config and name, free label "
        "columns). A bad video gets an error row and the rest go on. Exits 0 when every video is reliable, "
        "1 when one is not (or failed on its input), 3 when one hit a bug. With --synth, renders a small "
        "synthetic study with known truth into STUDY instead (default studies/synthetic).",
    )
    parser.add_argument("study", type=Path, nargs="?", default=None, help="study folder or table")
    parser.add_argument("--synth", action="store_true", help="render a synthetic study into STUDY and stop")
    parser.add_argument("--calibration", type=Path, default=None, help="calibration of rows that give none")
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="the study's whip.toml (default: whip.toml beside the table)",
    )
    parser.add_argument(
        "--orders", type=order_list, default=None, help="e.g. 4,9,19 or 'paper', for every video"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="the study's results folder (default results/<study>)"
    )
    parser.add_argument("--no-recording", action="store_true", help="skip each video's rerun recording")
    parser.add_argument(
        "--no-figures",
        action="store_true",
        help="write each video's report without its figures (the same text, tables and verdict, in a "
        "fraction of the time; whip report draws them later)",
    )
    parser.add_argument(
        "--scheduler", default=None, metavar="ADDRESS", help="a running Dask scheduler, e.g. tcp://head:8786"
    )
    parser.add_argument(
        "--workers", type=integer, default=None, help="local cluster's worker processes (default: the cores)"
    )
    parser.add_argument(
        "--dashboard",
        default=None,
        metavar="ADDRESS",
        help="serve the local cluster's Dask dashboard, e.g. :8787 (needs bokeh)",
    )
    parser.set_defaults(handler=run, batch_parser=parser)


def run(args: argparse.Namespace) -> int:
    load_tracker_kernels()
    from pipeline.jobs.batch import BatchJob, run_batch, run_batch_synth
    from pipeline.jobs.layout import SYNTH_STUDY
    from pipeline.jobs.study import load_study_config
    from pipeline.jobs.synth import SynthStudyJob

    if args.synth:
        job = SynthStudyJob(folder=args.study or SYNTH_STUDY)
        synthetic, cluster = run_batch_synth(
            job, config_for(args), scheduler=args.scheduler, workers=args.workers
        )
        print(f"study           {synthetic.table}: {len(synthetic.videos)} videos")
        print(f"rendered on     {cluster.description}")
        print(f"config          {synthetic.config}")
        print(f"wall time       {synthetic.wall_s:.1f} s")
        print(f"next            whip batch {shlex.quote(str(args.study or SYNTH_STUDY))}")
        return EXIT_OK
    if args.study is None:
        args.batch_parser.error("give the study (a folder of videos or a table), or --synth to render one")
    config, config_file = load_study_config(args.study, args.config)
    display = BatchDisplay()
    try:
        outcome = run_batch(
            BatchJob(
                study=args.study,
                calibration=args.calibration,
                config_file=config_file,
                orders=args.orders,
                out=args.out,
                recording=not args.no_recording,
                figures=not args.no_figures,
                scheduler=args.scheduler,
                workers=args.workers,
                dashboard=args.dashboard,
            ),
            config,
            on_start=display.start,
            on_stage=display.stage,
            on_video=display.video,
        )
    finally:
        display.close()
    print_study(outcome)
    for result in outcome.videos.values():
        for warning in result.warnings:
            warn(f"{result.name}: {warning}")
        if result.status != "reliable":
            print(f"whip: {result.name}: {result.status}: {result.message}", file=sys.stderr)
        if result.traceback and args.debug:
            print(result.traceback, file=sys.stderr, end="")
    counts = outcome.counts
    if counts["reliable"] < len(outcome.videos):
        said = ", ".join(f"{n} {status}" for status, n in counts.items() if n and status != "reliable")
        print(f"whip: {counts['reliable']} of {len(outcome.videos)} videos reliable; {said}", file=sys.stderr)
    if counts["bug"]:
        return EXIT_BUG
    return EXIT_OK if counts["reliable"] == len(outcome.videos) else EXIT_ERROR
