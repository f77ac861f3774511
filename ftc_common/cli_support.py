"""What both console programs (``gcs-service``, ``sim-vehicle``) do the same way on the
command line: ``--version``, one verbosity style, help that shows every default, and the
logging format.

* ``-v/--verbose`` and ``-q/--quiet`` are counts around WARNING: ``-v`` INFO, ``-vv`` DEBUG,
  ``-q`` ERROR, ``-qq`` CRITICAL.
* Log lines and error lines start with the program's name, so a warning and an error read
  alike: ``gcs-service: error: ...``, ``gcs-service: WARNING ftc_common.paths: ...``.
* The version is the installed distribution's (``importlib.metadata``).
"""

from __future__ import annotations

import argparse
import logging
import sys
from importlib import metadata

DISTRIBUTION = "ftc-gcs"

_FLAG_ACTIONS = (argparse._StoreTrueAction, argparse._StoreFalseAction,
                 argparse._StoreConstAction, argparse._CountAction,
                 argparse._HelpAction, argparse._VersionAction)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's help with ``(default: X)`` after every option that takes a value.

    An option whose help already says its default (``default: ...`` in words, for a default
    of None, an empty list or one computed at run time) keeps its own wording; on/off flags
    have none.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (isinstance(action, _FLAG_ACTIONS) or "(default" in text or "default:" in text
                or action.default in (None, argparse.SUPPRESS, [], ())):
            return text
        if not action.option_strings and action.nargs not in ("?", "*"):
            return text
        if isinstance(action.default, (list, tuple)):
            return text + " (default: " + " ".join(map(str, action.default)) + ")"
        return text + " (default: %(default)s)"


def version() -> str:
    """The installed version of the distribution, or ``unknown`` when it is not installed."""
    try:
        return metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        return "unknown"


def add_common_options(parser: argparse.ArgumentParser, prog: str) -> None:
    """``--version``, ``-v/--verbose`` and ``-q/--quiet`` on ``parser``."""
    parser.add_argument("--version", action="version",
                        version=f"{prog} {version()} ({DISTRIBUTION}, Python "
                                f"{sys.version_info.major}.{sys.version_info.minor})")
    add_verbosity(parser)


def add_verbosity(parser: argparse.ArgumentParser, *, suppress: bool = False) -> None:
    """``-v/--verbose`` and ``-q/--quiet``. ``suppress``: for a subcommand, whose counts are
    added to the main parser's (``gcs-service -v run -v`` is ``-vv``)."""
    default = argparse.SUPPRESS if suppress else 0
    suffix = "_sub" if suppress else ""
    parser.add_argument("-v", "--verbose", action="count", default=default,
                        dest="verbose" + suffix,
                        help="more log output: -v info, -vv debug (log lines go to stderr)")
    parser.add_argument("-q", "--quiet", action="count", default=default, dest="quiet" + suffix,
                        help="less log output: -q errors only, -qq nothing but failures")


def log_level(args: argparse.Namespace) -> int:
    """The logging level of the parsed ``-v``/``-q`` counts (WARNING without either)."""
    verbose = getattr(args, "verbose", 0) + getattr(args, "verbose_sub", 0)
    quiet = getattr(args, "quiet", 0) + getattr(args, "quiet_sub", 0)
    return min(logging.CRITICAL, max(logging.DEBUG, logging.WARNING + 10 * (quiet - verbose)))


def configure_logging(prog: str, level: int) -> None:
    """Log to stderr at ``level``, each line prefixed with the program's name."""
    logging.basicConfig(level=level, stream=sys.stderr,
                        format=f"{prog}: %(levelname)s %(name)s: %(message)s")
