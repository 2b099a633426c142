"""Progress of the long loops of every tool: a tqdm bar on a terminal, plain log lines elsewhere.

tqdm hides its bar when stderr is not a terminal (``disable=None``), so a tool whose output goes to a file or a pipe
(CI, ``nohup``, a notebook cell's subprocess) printed nothing for minutes. :func:`progress` keeps the bar on a
terminal and writes one plain line (no carriage returns) at every tenth of the work and at its end otherwise.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any, TypeVar

from tqdm.auto import tqdm

__all__ = ["LogLines", "progress"]

T = TypeVar("T")


class _Lines:
    """A stream that passes on whole status lines only (tqdm's closing ``\\n`` or ``\\r`` would add blank lines)."""

    def __init__(self, out: Any) -> None:
        self.out = out

    def write(self, text: str) -> None:
        if text.strip():
            self.out.write(text)

    def flush(self) -> None:
        self.out.flush()


class LogLines(tqdm):  # type: ignore[misc]
    """A tqdm that writes its status as one plain line at every ``lines``-th part of ``total`` (default: every tenth;
    every 100 items without a total) and at the end, for logs: ``predict:  40% (10/25 frame) [00:12<00:18, 0.8
    frame/s]``, with the postfix (``set_postfix``) after the rate."""

    def __init__(self, *args: Any, lines: int = 10, **kwargs: Any) -> None:
        self._lines = max(1, int(lines))
        kwargs["file"] = _Lines(kwargs.get("file") or sys.stderr)
        # Every update is looked at (the line decides when to print); the rate is the run's average, as work that
        # arrives in bursts (a worker pool handing back several frames at once) made tqdm's moving average of the
        # last interval read 164141 frame/s and 00:00 left.
        kwargs.update(mininterval=0, miniters=1, smoothing=0)
        if kwargs.get("total") is not None or (args and hasattr(args[0], "__len__")):
            kwargs.setdefault(
                "bar_format",
                "{desc}: {percentage:3.0f}% ({n_fmt}/{total_fmt} {unit}) [{elapsed}<{remaining}, {rate_fmt}{postfix}]",
            )
        else:
            kwargs.setdefault("bar_format", "{desc}: {n_fmt} {unit} [{elapsed}, {rate_fmt}{postfix}]")
        self._shown = 0
        super().__init__(*args, **kwargs)

    def display(self, msg: str | None = None, pos: int | None = None) -> bool:
        """Write the status line when the count passes the next step (or reaches the end), else nothing."""
        total = self.total or 0
        step = -(-total // self._lines) if total else 100
        if self.n == self._shown or not (self.n >= total > 0 or self.n // step > self._shown // step):
            return True
        self._line()
        return True

    def _line(self) -> None:
        self._shown = self.n
        self.fp.write(self.__str__().strip() + "\n")
        self.fp.flush()

    def close(self) -> None:
        """A last line with the final count when the end was not shown yet (a loop without a total, a break)."""
        if not self.disable and self.n != self._shown and hasattr(self, "fp"):
            self._line()
        super().close()


def progress(
    iterable: Iterable[T] | None = None,
    *,
    desc: str,
    total: int | None = None,
    unit: str = "it",
    enabled: bool = True,
    file: Any = None,
    initial: int = 0,
    lines: int = 10,
) -> tqdm:
    """A progress bar over ``iterable`` (or a manual one, from ``initial``): tqdm on a terminal, :class:`LogLines`
    (``lines`` status lines over the whole ``total``) on any other stream, nothing when not ``enabled``."""
    out = sys.stderr if file is None else file
    is_tty = bool(getattr(out, "isatty", lambda: False)())
    kwargs: dict[str, Any] = dict(desc=desc, total=total, unit=unit, disable=not enabled, file=out, initial=initial)
    if is_tty or not enabled:
        return tqdm(iterable, **kwargs)
    return LogLines(iterable, lines=lines, **kwargs)
