"""What the command lines of the companion and the simulator share: logging and error reports.

``python -m companion`` and ``python -m sim`` log with the same levels and format and
report a bad configuration (a missing file, invalid YAML, a wrong key or value) or a link that
cannot be made or used (a port taken, a wrong URL, the wrong PX4 release) as one line ``error: ...`` on stderr with exit status 2 instead of a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable

from firmware_bridge.link import LinkError

from .config import ConfigError

__all__ = ["LOG_FORMAT", "USAGE_ERRORS", "add_logging_options", "configure_logging", "run_reporting_errors"]

LOG_FORMAT = "%(levelname)s %(name)s: %(message)s"
USAGE_ERRORS = (ConfigError, ValueError, FileNotFoundError, LinkError)
"""Errors that are the user's input, not a bug: reported in one line, exit status 2."""


def add_logging_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging (default: info)")


def configure_logging(args: argparse.Namespace) -> None:
    """INFO, or DEBUG with --verbose, in :data:`LOG_FORMAT` on stderr."""
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format=LOG_FORMAT)


def run_reporting_errors(handler: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """``handler(args)``'s exit status; a :data:`USAGE_ERRORS` error is printed in one line and gives 2."""
    try:
        return handler(args)
    except USAGE_ERRORS as exc:
        print("error: " + " ".join(str(exc).split()), file=sys.stderr)
        return 2
