"""Progress when the output is not a terminal: plain lines at every tenth of the work, never silence, never ``\\r``."""

from __future__ import annotations

import io
import re
import subprocess
import sys
import time
from pathlib import Path

from tqdm.auto import tqdm

from detector.progress import LogLines, progress

REPO = Path(__file__).resolve().parents[1]


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_log_lines_at_each_tenth_and_the_end() -> None:
    buf = io.StringIO()
    for _ in progress(range(25), desc="predict", unit="frame", file=buf):
        pass
    lines = buf.getvalue().splitlines()
    assert "\r" not in buf.getvalue() and "" not in lines
    assert [ln.split("(")[1].split(" ")[0] for ln in lines] == [f"{n}/25" for n in (3, 6, 9, 12, 15, 18, 21, 24, 25)]
    assert lines[-1].startswith("predict: 100% (25/25 frame)")


def test_the_rate_is_the_average_of_bursty_work() -> None:
    """Items that arrive in bursts (a worker pool) report the run's mean rate, not the last burst's."""
    buf = io.StringIO()
    for i in progress(range(10), desc="sim", unit="frame", file=buf):
        if i % 5 == 0:
            time.sleep(0.1)  # then four items at once
    rate = float(re.search(r"([0-9.]+) ?frame/s", buf.getvalue().splitlines()[-1]).group(1))
    assert 0 < rate <= 10 / 0.2  # at least 0.2 s for 10 items; the last interval alone would give thousands


def test_without_a_total_every_hundred_and_the_last_count() -> None:
    buf = io.StringIO()
    for _ in progress(iter(range(250)), desc="x", file=buf):
        pass
    assert [ln.split(" ")[1] for ln in buf.getvalue().splitlines()] == ["100", "200", "250"]


def test_disabled_prints_nothing_and_a_terminal_gets_tqdm() -> None:
    buf = io.StringIO()
    for _ in progress(range(5), desc="x", enabled=False, file=buf):
        pass
    assert buf.getvalue() == ""
    bar = progress(range(5), desc="x", file=_Tty())
    assert isinstance(bar, tqdm) and not isinstance(bar, LogLines)
    bar.close()


def test_evaluate_reports_progress_into_a_pipe(tmp_path: Path) -> None:
    """``workbench.evaluate`` with stderr a pipe: a line per stage instead of a minute of silence."""
    cmd = [sys.executable, "-m", "workbench.evaluate", "--data", "assets/kitti_sim", "--split", "all"]
    r = subprocess.run([*cmd, "--out", str(tmp_path / "o"), "--no-figures"], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-500:]
    lines = r.stderr.splitlines()
    for stage in ("predict: 100% (2/2 frame)", "boxes and point counts: 100%", "KITTI AP: 100%", "Waymo AP: 100%"):
        assert any(ln.startswith(stage) for ln in lines), f"no {stage!r} line in {lines}"
    assert "\r" not in r.stderr


def test_a_resumed_training_logs_every_percent_with_its_losses() -> None:
    """``lines=100`` from ``initial`` (a resumed run): a line where it starts, one at every 1 % after, the postfix
    in them."""
    buf = io.StringIO()
    bar = progress(desc="train", total=1000, initial=900, unit="it", file=buf, lines=100)
    for i in range(100):
        bar.set_postfix(loss=f"{i:.3f}")
        bar.update(1)
    bar.close()
    lines = buf.getvalue().splitlines()
    assert [ln.split("(")[1].split(" ")[0] for ln in lines] == [f"{n}/1000" for n in range(900, 1001, 10)]
    assert lines[-1].startswith("train: 100% (1000/1000 it)") and "loss=99.000" in lines[-1]
