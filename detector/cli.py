"""Shared command-line plumbing: one-line errors and exit status 2 for bad input, never a traceback."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from detector.data.io import DataError

__all__ = ["ArgumentParser", "UsageError", "add_openpcdet_arguments", "run_guarded"]

EXIT_BAD_INPUT = 2


class UsageError(ValueError):
    """Bad command-line arguments discovered after parsing (e.g. an unwritable output folder)."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error (``prog: error: ...``) and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see --help)\n")


def add_openpcdet_arguments(p: argparse.ArgumentParser) -> None:
    """``--openpcdet-cfg`` and ``--cfg-root``: what a ``--checkpoint`` of OpenPCDet (``.pth``) needs."""
    p.add_argument(
        "--openpcdet-cfg",
        metavar="MODEL.yaml",
        help="the OpenPCDet model yaml of a .pth --checkpoint (default: the .yaml of the same name beside it)",
    )
    p.add_argument(
        "--cfg-root",
        metavar="TOOLS_DIR",
        help="OpenPCDet's tools/ folder, against which the yaml's _BASE_CONFIG_ is resolved "
        "(default: the yaml's folder and its parents, then beside the yaml)",
    )


def run_guarded(prog: str, body: Callable[[], int | None]) -> int:
    """Run a CLI body; bad input (:class:`DataError`, :class:`UsageError`, missing files): one line, exit 2."""
    try:
        rc = body()
    except (DataError, UsageError, FileNotFoundError, NotADirectoryError, PermissionError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    return 0 if rc is None else int(rc)


def parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """Parse ``argv`` (``sys.argv[1:]`` when None)."""
    return parser.parse_args(None if argv is None else list(argv))
