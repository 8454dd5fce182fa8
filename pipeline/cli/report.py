"""``whip report`` (the report rebuilt from saved results) and ``whip view`` (its recording opened)."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.cli.common import EXIT_ERROR, EXIT_OK, NO_FIGURES_HELP, config_for
from pipeline.cli.display import progress_bar
from pipeline.cli.printing import print_verdict


def add(subparsers, common: argparse.ArgumentParser) -> None:
    """The ``report`` and ``view`` subcommands, in that order."""
    _add_report(subparsers, common)
    _add_view(subparsers, common)


def _add_report(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "report",
        parents=[common],
        help="rebuild the error tables, figures and report from saved results",
        description="Rebuild errors.csv, sweep.csv, figures/*.png, report.md, report.html and the verdict "
        "from the saved tracks and fits alone: no video decoding, no IPOPT unless --refit. Exits 1 when "
        "the result is unreliable.",
    )
    parser.add_argument("results", type=Path, help="results folder (results/<video-stem>)")
    parser.add_argument("--refit", action="store_true", help="re-run the fits first")
    parser.add_argument(
        "--recording", action="store_true", help="also rebuild recording.rrd (needs the video)"
    )
    parser.add_argument("--no-figures", action="store_true", help=NO_FIGURES_HELP)
    parser.add_argument("--config", type=Path, default=None, help="whip.toml")
    parser.set_defaults(handler=run)


def _add_view(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "view",
        parents=[common],
        help="open a results folder's recording in the rerun viewer",
        description="Open results/<stem>/recording.rrd in the rerun viewer; without a display, say how to "
        "view it in a browser or elsewhere.",
    )
    parser.add_argument("results", type=Path, help="results folder or a .rrd file")
    parser.set_defaults(handler=run_view)


def run(args: argparse.Namespace) -> int:
    from pipeline.jobs.report import ReportJob, run_report

    outcome = run_report(
        ReportJob(args.results, refit=args.refit, recording=args.recording, figures=not args.no_figures),
        config_for(args),
        progress=progress_bar("report"),
    )
    print(f"errors          {outcome.errors}")
    print(f"figures         {len(outcome.figures)} in {outcome.markdown.parent / 'figures'}")
    if outcome.recording is not None:
        print(f"recording       {outcome.recording}")
    print(f"report          {outcome.html}")
    print_verdict(outcome.verdict)
    return EXIT_OK if outcome.verdict.reliable else EXIT_ERROR


def run_view(args: argparse.Namespace) -> int:
    import subprocess

    from pipeline.jobs.report import view_command

    command, message = view_command(args.results)
    print(message)
    if command is not None:
        subprocess.Popen(command)  # the viewer runs on after we exit
    return EXIT_OK
