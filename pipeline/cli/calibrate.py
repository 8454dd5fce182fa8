"""``whip calibrate``: the camera and the swing plane from a folder of board photos."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.cli.common import EXIT_OK, config_for
from pipeline.cli.display import progress_bar
from pipeline.cli.printing import print_calibration


def add(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "calibrate",
        parents=[common],
        help="calibrate the camera and the swing plane from board photos",
        description="Calibrate from a folder with board.toml, views/ (photos of the board in varied "
        "poses) and optionally plane.png (the board flat in the swing plane, rows horizontal). "
        "Writes camera.json into the folder.",
    )
    parser.add_argument("folder", type=Path, help="calibration folder, e.g. calibration/sample")
    parser.add_argument(
        "--camera",
        type=Path,
        default=None,
        help="where to write the camera model (default: camera.json in the folder)",
    )
    parser.add_argument("--config", type=Path, default=None, help="whip.toml ([calibrate])")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from pipeline.jobs.calibrate import CalibrateJob, run_calibrate

    outcome = run_calibrate(
        CalibrateJob(args.folder, out=args.camera), config_for(args), progress=progress_bar("calibrate")
    )
    print_calibration(outcome)
    return EXIT_OK
