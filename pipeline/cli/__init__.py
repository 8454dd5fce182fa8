"""The ``whip`` command line: argument parsing, progress, exit codes; each subcommand calls one job.

Exit codes: 0 done and reliable; 1 bad input, a failed solve, or a result
marked unreliable by its gates (the results are still written, so the user
can see why); 2 bad arguments; 3 a bug; 130 interrupted.

One module per subcommand (as in :mod:`pipeline.jobs`), each with its parser
(``add``) and one small function that calls its job; :mod:`.common` holds the
exit codes and the option types they share, :mod:`.display` the progress,
:mod:`.printing` the printing of outcomes.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
import traceback
from collections.abc import Sequence

from pipeline import __version__
from pipeline.cli import batch, calibrate, fit, process, report, simulate, synth, track
from pipeline.cli.common import EXIT_BUG, EXIT_ERROR, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, log
from pipeline.errors import PipelineError

__all__ = ["EXIT_BUG", "EXIT_ERROR", "EXIT_INTERRUPTED", "EXIT_OK", "EXIT_USAGE", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The ``whip`` argument parser with every subcommand."""
    # --debug is accepted before or after the subcommand; SUPPRESS keeps a subcommand's default from
    # overwriting a --debug given before it.
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--debug", action="store_true", default=argparse.SUPPRESS, help="tracebacks, debug log"
    )
    parser = argparse.ArgumentParser(
        prog="whip",
        description="Turn a video of a falling flexible whip into a validated N-R PRBM.",
    )
    parser.add_argument("--version", action="version", version=f"whip-pipeline {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and the debug log")
    subparsers = parser.add_subparsers(title="commands", dest="command", required=True)
    for command in (simulate, calibrate, synth, track, fit, report, process, batch):
        command.add(subparsers, common)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``whip`` command; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="whip: %(levelname)s: %(message)s")
    if args.debug:  # our own debug output only, not every library's
        log.setLevel(logging.DEBUG)
    started = time.perf_counter()
    try:
        code = args.handler(args)
        log.debug("%s finished in %.1f s", args.command, time.perf_counter() - started)
        return code
    except PipelineError as error:
        if args.debug:
            traceback.print_exc()
        print(f"whip: error: {error}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("whip: interrupted; finished results are kept, nothing half-written was left", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as error:  # a bug: say so, briefly, unless debugging
        if args.debug:
            traceback.print_exc()
        print(
            f"whip: internal error: {type(error).__name__}: {error} (rerun with --debug for the traceback)",
            file=sys.stderr,
        )
        return EXIT_BUG
