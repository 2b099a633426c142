"""A tool's first seconds: Ctrl-C or SIGTERM while it imports ends it with one line, not a traceback.

``python -m workbench.inspect`` spends 2-4 s importing torch, Rerun and the rest before
:func:`detector.cli.run_guarded` installs the signal handlers of the run. A Ctrl-C in that time printed a
``KeyboardInterrupt`` traceback from inside whichever import it landed in, and SIGTERM ended the tool silently (-15).

Both package ``__init__`` modules call :func:`guard_tool_start`. In a process started as one of the tools (read from
``sys.orig_argv``: ``python -m detector.…`` / ``python -m workbench.…``, or a ``detector-…`` / ``workbench-…`` console
command) and never otherwise (a notebook, pytest, a script that imports the packages), it makes SIGINT and SIGTERM print
``<tool>: interrupted`` and end the process at once with 130 / 143: nothing has been written yet. ``run_guarded``'s
handlers replace these for the run. SIGHUP keeps its default until then: a hang-up leaves no terminal to talk to.

Standard library only: it runs before the heavy imports.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Sequence

__all__ = ["guard_tool_start", "tool_name"]

_PACKAGES = ("detector", "workbench")
_WITH_VALUE = frozenset({"-X", "-W", "--check-hash-based-pycs"})  # interpreter options that take the next argument
_guarded = False


def tool_name(argv: Sequence[str]) -> str | None:
    """The tool a process command line ``argv`` (``sys.orig_argv``) starts, as its messages name it
    (``python -m workbench.inspect``, ``workbench-inspect``), or None when it starts none of ours."""
    args = iter(list(argv)[1:])
    for arg in args:  # the interpreter's own options come first, then -m MODULE, -c CODE or the script
        if arg in _WITH_VALUE:
            next(args, None)
        elif arg == "-m":
            module = next(args, "")
            return f"python -m {module}" if module.split(".")[0] in _PACKAGES else None
        elif arg == "-c" or arg == "-":
            return None
        elif not arg.startswith("-"):  # a console command is the script the interpreter runs
            name = os.path.basename(arg)
            return name if name.startswith(tuple(f"{p}-" for p in _PACKAGES)) else None
    return None


def guard_tool_start() -> None:
    """In a tool's process, SIGINT/SIGTERM end it with one ``interrupted`` line until its run installs its own
    handlers (module docstring); elsewhere, and on a second call, nothing."""
    global _guarded
    if _guarded or threading.current_thread() is not threading.main_thread():
        return
    _guarded = True
    prog = tool_name(getattr(sys, "orig_argv", ()))
    if prog is None:
        return
    line = f"{prog}: interrupted\n".encode()

    def stop(signum: int, frame: object) -> None:
        try:
            os.write(2, line)
        finally:
            os._exit(130 if signum == signal.SIGINT else 128 + signum)

    for s in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(s) is not signal.SIG_IGN or s == signal.SIGINT:
            signal.signal(s, stop)
