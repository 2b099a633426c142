"""What every data file of this project shares: the error types, the text-file check and atomic writing.

Errors are :class:`DataError` subclasses (:class:`FrameFormatError` for point files, :class:`LabelError` for label
files, :class:`CalibrationError` for calibration files) with a one-line message naming the file (and line); CLIs print
the message and exit with status 2. :func:`read_text` is the one check that label, calibration and split files share, so
that a binary file is refused instead of parsed. Writers go through :func:`atomic_write` (a temporary file in the same
folder, then ``os.replace``), so a failed write never leaves a half-written file.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

__all__ = ["CalibrationError", "DataError", "FrameFormatError", "LabelError", "atomic_write", "read_text"]


class DataError(ValueError):
    """Bad input data; the message is one line that names the file (and line) and what is wrong."""


class FrameFormatError(DataError):
    """A point file that cannot be read as any supported layout."""


class LabelError(DataError):
    """A malformed KITTI label file."""


class CalibrationError(DataError):
    """A malformed or incomplete KITTI calibration file."""


def read_text(path: str | os.PathLike[str]) -> str | None:
    """A small text file's contents, or None when it is not text (not UTF-8, or holding NUL bytes): the one check that
    label, calibration and split files share, so a binary file is refused instead of parsed."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError:
        return None
    return None if "\0" in text else text


@contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "w") -> Iterator[IO]:
    """Open a temporary file beside ``path`` and move it onto ``path`` only if the block finishes without error."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
