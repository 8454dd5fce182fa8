"""``whip fit``: K_theta per PRBM order fitted to the tracked stations."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.cli.common import EXIT_ERROR, EXIT_OK, config_for, order_list, warn
from pipeline.cli.display import progress_bar
from pipeline.cli.printing import print_fits, print_not_converged


def add(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "fit",
        parents=[common],
        help="fit K_theta per PRBM order to tracked stations (grid + IPOPT)",
        description="Fit K_theta by least squares over every valid tracked station from release to the end "
        "of the window: the decade grid first, then IPOPT from its best point. Writes fits/N{N}.json "
        "and sweep.csv (Tab. 2's equivalent) into the results folder.",
    )
    parser.add_argument("results", type=Path, help="results folder with tracks.parquet")
    parser.add_argument(
        "--orders", type=order_list, default=None, help="e.g. 4,9,19 or 'paper' (default 1,4,9,19)"
    )
    parser.add_argument("--config", type=Path, default=None, help="whip.toml ([whip], [simulation], [fit])")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from pipeline.jobs.fit import FitJob, fit_notes, run_fit

    outcome = run_fit(
        FitJob(args.results, orders=args.orders), config_for(args), progress=progress_bar("fit")
    )
    for note in fit_notes(outcome.results):
        warn(note)
    for check in outcome.checks:  # what is said without deciding (the drive's accuracy)
        if check.advisory and not check.passed:
            warn(check.message)
    print_fits(outcome.results)
    print(f"sweep           {outcome.sweep_path}")
    if outcome.failed:
        print_not_converged(outcome.failed)
        return EXIT_ERROR
    return EXIT_OK
