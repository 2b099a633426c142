"""Repository contracts: the README quick start and what CI runs."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def quick_start_lines() -> list[str]:
    text = (REPO / "README.md").read_text()
    section = text.split("## Quick start", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S)
    assert block, "README quick start must hold a fenced bash block"
    return [ln for ln in block.group(1).splitlines()]


def test_quick_start_is_exactly_two_commands() -> None:
    lines = quick_start_lines()
    assert len(lines) == 2 and all(ln.strip() for ln in lines)
    assert "demo" in lines[0] and "test" in lines[1]


def test_ci_runs_exactly_the_readme_test_command() -> None:
    ci = [ln.strip() for ln in (REPO / ".ci" / "run").read_text().splitlines()]
    commands = [ln for ln in ci if ln and not ln.startswith("#") and not ln.startswith(("set ", "cd "))]
    assert commands == [quick_start_lines()[1]]


def test_test_script_treats_no_tests_as_failure() -> None:
    text = (REPO / "scripts" / "test.sh").read_text()
    assert '"$rc" -eq 5' in text and "exit 1" in text


def test_detector_imports_only_torch_and_numpy() -> None:
    code = (
        "import sys, detector, detector.boxes, detector.data.io, detector.data.kitti, detector.data.info;"
        "bad = sorted(m for m in ('open3d', 'rerun', 'viser', 'pandas', 'matplotlib', 'shapely') if m in sys.modules);"
        "print(','.join(bad))"
    )
    out = subprocess.run([str(REPO / ".venv" / "bin" / "python"), "-c", code], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
