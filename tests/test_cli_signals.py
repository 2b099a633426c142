"""Interrupt exit status: a handled Ctrl-C ends a ``python -m`` tool with 130 wherever the interrupt was raised."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# A KeyboardInterrupt raised inside code run from source text (an import that Ctrl-C cut short while it created
# dataclasses: what happens at a training run's first step, when torch imports some 800 modules) made CPython end
# `python -m detector.train` by SIGINT (exit -2) after `run_guarded` had printed its line and returned 130.
PROGRAM = """
from detector.cli import Terminated, run_guarded

def body():
    exec({raise_!r}, {{"Terminated": Terminated}})

raise SystemExit(run_guarded("prog", body))
"""


@pytest.mark.parametrize(
    ("raise_", "status"),
    [("raise KeyboardInterrupt", 130), ("raise Terminated(15)", 143)],
    ids=["SIGINT", "SIGTERM"],
)
def test_interrupt_inside_string_code_still_exits_with_its_status(tmp_path: Path, raise_: str, status: int) -> None:
    (tmp_path / "guarded_prog.py").write_text(textwrap.dedent(PROGRAM.format(raise_=raise_)))
    env = {"PYTHONPATH": f"{tmp_path}:{REPO}", "PATH": "/usr/bin:/bin"}
    p = subprocess.run(
        [sys.executable, "-m", "guarded_prog"], cwd=tmp_path, capture_output=True, text=True, env=env, timeout=300
    )
    assert p.returncode == status, (p.returncode, p.stderr)
    assert p.stderr.strip() == "prog: interrupted"
