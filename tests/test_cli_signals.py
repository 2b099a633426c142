"""Interrupt exit status: a handled Ctrl-C ends a ``python -m`` tool with 130 wherever the interrupt was raised."""

from __future__ import annotations

import signal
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


# A signal in a run's last moments: after its outputs are in place (mark_complete) or in the interpreter's teardown
# (exit_process), which takes about a second after torch and the Rerun SDK and no longer runs Python signal handlers.
# ``python -m workbench.inspect`` ended as killed (-15) there, or printed a traceback from a RecordingStream's __del__.
LATE = """
import atexit, sys, time
from detector.cli import exit_process, mark_complete, run_guarded

def teardown():
    print("teardown", flush=True)
    if not {in_body}:  # the signal comes here
        time.sleep(120)

def body():
    if {complete}:
        mark_complete()
    print("ready", flush=True)
    if {in_body}:
        time.sleep(120)
    return 0

atexit.register(teardown)
{exit}(run_guarded("prog", body))
"""


def _signal_at(tmp_path: Path, line: str, sig: int, **fmt: object) -> subprocess.CompletedProcess[str]:
    """Run LATE (formatted with ``fmt``), send ``sig`` when it prints ``line``; its status and output."""
    (tmp_path / "late_prog.py").write_text(textwrap.dedent(LATE.format(**fmt)))
    env = {"PYTHONPATH": f"{tmp_path}:{REPO}", "PATH": "/usr/bin:/bin"}
    p = subprocess.Popen(
        [sys.executable, "-m", "late_prog"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert p.stdout is not None
    seen = []
    for got in p.stdout:
        seen.append(got.strip())
        if got.strip() == line:
            p.send_signal(sig)
            break
    try:
        out, err = p.communicate(timeout=100)  # the sleeps are 120 s: the signal must end it
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return subprocess.CompletedProcess(p.args, p.returncode, "\n".join(seen) + out, err)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_in_the_teardown_keeps_the_runs_status(tmp_path: Path, sig: int) -> None:
    p = _signal_at(tmp_path, "teardown", sig, complete=False, in_body=False, exit="exit_process")
    assert p.returncode == 0, (p.returncode, p.stderr)
    assert p.stderr.strip() == ""


def test_the_teardown_of_a_plain_exit_is_what_exit_process_fixes(tmp_path: Path) -> None:
    """The same program ended by ``raise SystemExit``: killed by the signal (the case that failed in CI)."""
    p = _signal_at(tmp_path, "teardown", signal.SIGTERM, complete=False, in_body=False, exit="raise SystemExit")
    assert p.returncode == -signal.SIGTERM


def test_a_signal_after_mark_complete_ends_the_run_as_a_success(tmp_path: Path) -> None:
    p = _signal_at(tmp_path, "ready", signal.SIGTERM, complete=True, in_body=True, exit="exit_process")
    assert p.returncode == 0, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr and "interrupted" not in p.stderr


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)], ids=["SIGTERM", "SIGINT"])
def test_a_signal_before_mark_complete_interrupts(tmp_path: Path, sig: int, status: int) -> None:
    p = _signal_at(tmp_path, "ready", sig, complete=False, in_body=True, exit="exit_process")
    assert p.returncode == status, (p.returncode, p.stderr)
    assert p.stderr.strip() == "prog: interrupted"


def test_mark_complete_outside_run_guarded_changes_nothing(tmp_path: Path) -> None:
    """A library call's commit (a notebook writing an evaluation) must not turn a later Ctrl-C into an exit."""
    code = textwrap.dedent(
        """
        import os, signal
        from detector.cli import mark_complete, signal_exits
        mark_complete()
        try:
            with signal_exits():
                os.kill(os.getpid(), signal.SIGTERM)
                signal.pause()
        except KeyboardInterrupt:
            print("raised")
        """
    )
    env = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert (p.returncode, p.stdout.strip()) == (0, "raised"), (p.returncode, p.stderr)


# A signal during a tool's 2-4 s of imports (before run_guarded's handlers): Ctrl-C printed a KeyboardInterrupt
# traceback from inside an import, SIGTERM ended the tool as killed (-15). detector.startup's guard makes both one line.
def _caught(pid: int, sig: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = next(line.split()[1] for line in status.splitlines() if line.startswith("SigCgt:"))
    return bool(int(mask, 16) >> (sig - 1) & 1)


def _torch_loaded(pid: int) -> bool:
    return "libtorch" in Path(f"/proc/{pid}/maps").read_text()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("console", [False, True], ids=["python -m", "console command"])
def test_a_signal_during_the_imports_is_one_line(tmp_path: Path, sig: signal.Signals, console: bool) -> None:
    if console:
        cmd, prog = [sys.executable, str(Path(sys.executable).with_name("workbench-inspect"))], "workbench-inspect"
        if not Path(cmd[1]).is_file():
            pytest.skip("the console commands are not installed (bash scripts/setup.sh dev installs them)")
    else:
        cmd, prog = [sys.executable, "-m", "workbench.inspect"], "python -m workbench.inspect"
    frame = REPO / "assets" / "kitti_sim" / "training" / "velodyne" / "000000.bin"
    out = tmp_path / "out.rrd"
    argv = [*cmd, str(frame), "--rerun-save", str(out)]
    proc = subprocess.Popen(argv, cwd=tmp_path, stderr=subprocess.PIPE, text=True)
    try:
        # the guard is in place once SIGTERM is caught; torch (1.5 s of imports) is not loaded yet then
        while proc.poll() is None and not _caught(proc.pid, signal.SIGTERM):
            pass
        assert proc.poll() is None and not _torch_loaded(proc.pid), "the signal must land during the imports"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == (130 if sig == signal.SIGINT else 143), (proc.returncode, err)
    assert err == f"{prog}: interrupted\n"
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("argv", "name"),
    [
        (["/usr/bin/python3", "-m", "workbench.inspect", "f.bin"], "python -m workbench.inspect"),
        (["python", "-X", "importtime", "-m", "detector.train", "--help"], "python -m detector.train"),
        (["/v/bin/python", "/v/bin/workbench-serve", "data"], "workbench-serve"),
        (["/v/bin/python", "/v/bin/detector-sim"], "detector-sim"),
        (["python", "-m", "pytest", "tests"], None),
        (["python", "-m", "detectorx.tool"], None),
        (["python", "script.py", "-m", "workbench.inspect"], None),
        (["python", "-c", "import workbench"], None),
        (["/usr/bin/python3", "-m", "ipykernel_launcher", "-f", "k.json"], None),
        (["python"], None),
    ],
)
def test_the_guard_knows_only_our_tools(argv: list[str], name: str | None) -> None:
    from detector.startup import tool_name

    assert tool_name(argv) == name
