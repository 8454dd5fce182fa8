"""What every subcommand shares: exit codes, one-line warnings, option types, the config."""

from __future__ import annotations

import argparse
import logging
import sys

from pipeline.config import MAX_ORDER, PAPER_ORDERS

EXIT_OK = 0
EXIT_ERROR = 1  # an input or setting the user can fix, or a result its gates mark unreliable
EXIT_USAGE = 2  # argparse's own code for bad arguments
EXIT_BUG = 3  # anything unexpected
EXIT_INTERRUPTED = 130

NO_FIGURES_HELP = (
    "write the report without its figures: the same text, tables and verdict in a fraction of the time "
    "(drawing is most of a report's); whip report draws them later"
)

log = logging.getLogger("whip")


def warn(message: str) -> None:
    """A warning the user should read: one line on stderr (not through logging, which may be captured)."""
    print(f"whip: warning: {message}", file=sys.stderr)


def integer(text: str) -> int:
    try:
        value = int(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from error
    return value


def order_list(text: str) -> tuple[int, ...]:
    """``4,9,19`` or ``paper`` (Tab. 2's twelve orders); each order once, in the order given."""
    if text.strip().lower() == "paper":
        return PAPER_ORDERS
    try:
        orders = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected orders such as 4,9,19 or 'paper', got {text!r}") from None
    if not orders or any(not 1 <= order <= MAX_ORDER for order in orders):
        raise argparse.ArgumentTypeError(f"orders must be between 1 and {MAX_ORDER}, got {text!r}")
    return tuple(dict.fromkeys(orders))


def image_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1280x720, got {text!r}") from None
    return width, height


def config_for(args: argparse.Namespace):
    from pipeline.jobs.common import load_config

    return load_config(args.config)
