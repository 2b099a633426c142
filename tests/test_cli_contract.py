"""The command-line contract of every tool (README "Conventions", issue #16), as a matrix of tool × bad input.

Bad input → exit status 2, exactly one line on stderr, no traceback, nothing written (the output folder and the data
folder are byte-for-byte as before), no process left. Inputs the tools must accept (a scan cut to whole KITTI points,
an empty scan) → exit 0. An interrupt (SIGINT, SIGTERM) → either the run had already finished (exit 0, complete
outputs) or it stops with one line (130 / 143) and leaves no output and no process.

Every case is built from ``assets/kitti_sim`` (two simulated KITTI-layout frames) and a small untrained checkpoint; the
library-level checks behind each case live in ``test_reliability_inputs.py``, ``test_reliability_outputs.py`` and
``test_reliability_servers.py``.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import psutil
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SIM = REPO / "assets" / "kitti_sim"
FRAME_ID = "000000"
TRAIN_ID = "000001"  # the train split of assets/kitti_sim (000000 is val)
DEADLINE_S = 600  # generous: the suite must hold on a loaded 2-core machine


# ----------------------------------------------------------------------------------------------------------------------
# inputs
# ----------------------------------------------------------------------------------------------------------------------


def _cut(data: bytes, fits: tuple[int, ...]) -> bytes:
    """``data`` minus the fewest trailing bytes such that exactly the record sizes ``fits`` (of 16/20/24) divide it."""
    for cut in range(4, 4096, 4):
        size = len(data) - cut
        if tuple(c for c in (16, 20, 24) if size % c == 0) == fits:
            return data[:size]
    raise AssertionError(fits)


SCAN = (SIM / "training" / "velodyne" / f"{FRAME_ID}.bin").read_bytes()
BAD_FRAMES: dict[str, bytes] = {
    "cut to 20-byte records": _cut(SCAN, (20,)),
    "cut to 24-byte records": _cut(SCAN, (24,)),
    "cut to no record size": _cut(SCAN, ()),
    "text file": (b"x y z intensity: this is a text file, not a scan\n" * 400)[:16_000],
}
GOOD_FRAMES: dict[str, bytes] = {"cut to whole KITTI points": _cut(SCAN, (16,)), "empty scan": b""}

CALIB = (SIM / "training" / "calib" / f"{FRAME_ID}.txt").read_text()
BAD_CALIBS: dict[str, bytes] = {
    "singular calib": "\n".join(
        "R0_rect: " + " ".join(["0"] * 9) if line.startswith("R0_rect") else line for line in CALIB.splitlines()
    ).encode(),
    "binary calib": bytes(range(256)) * 8,
}


def dataset(root: Path, *, frame: bytes | None = None, calib: bytes | None = None) -> Path:
    """A copy of the simulated dataset, with the scan or calibration of both frames replaced (each split has one)."""
    data = root / "data"
    shutil.copytree(SIM, data)
    for fid in (FRAME_ID, TRAIN_ID):
        if frame is not None:
            (data / "training" / "velodyne" / f"{fid}.bin").write_bytes(frame)
        if calib is not None:
            (data / "training" / "calib" / f"{fid}.txt").write_bytes(calib)
    return data


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small untrained Voxel-RCNN lite checkpoint with few RoIs (fast on CPU)."""
    from detector.checkpoint import save_checkpoint
    from detector.config import NmsConfig, preset
    from detector.model import PopRcnn

    cfg = preset("voxel_rcnn_lite")
    cfg = replace(cfg, rpn=replace(cfg.rpn, nms_test=NmsConfig(256, 8, 0.7)))
    torch.manual_seed(0)
    return save_checkpoint(PopRcnn(cfg).eval(), tmp_path_factory.mktemp("ckpt") / "lite.safetensors")


def bad_checkpoints(good: Path, tmp: Path) -> dict[str, Path]:
    """A checkpoint with a NaN weight, and one whose .json differs from the config in its weights."""
    import json

    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    with safe_open(str(good), framework="pt") as f:
        meta = f.metadata()
    state = load_file(str(good))
    out = {}
    nan_state = dict(state)
    key = next(k for k, v in state.items() if v.is_floating_point() and v.dim() == 2)
    nan_state[key] = state[key].clone()
    nan_state[key][0, 0] = float("nan")
    out["NaN checkpoint"] = tmp / "nan" / "m.safetensors"
    out["mismatched json"] = tmp / "json" / "m.safetensors"
    for path in out.values():
        path.parent.mkdir()
    save_file(nan_state, str(out["NaN checkpoint"]), metadata=meta)
    shutil.copy(good.with_suffix(".json"), out["NaN checkpoint"].with_suffix(".json"))
    save_file(state, str(out["mismatched json"]), metadata=meta)
    cfg = json.loads(good.with_suffix(".json").read_text())
    cfg["voxel"]["voxel_size"] = [0.1, 0.1, 0.1]
    out["mismatched json"].with_suffix(".json").write_text(json.dumps(cfg))
    return out


# ----------------------------------------------------------------------------------------------------------------------
# running a tool and checking what it left
# ----------------------------------------------------------------------------------------------------------------------


def snapshot(*roots: Path) -> dict[str, tuple[int, int]]:
    """Every file and folder below ``roots``: (size, mtime_ns) by path."""
    seen: dict[str, tuple[int, int]] = {}
    for root in roots:
        if not root.exists():
            continue
        for p in [root, *root.rglob("*")]:
            st = p.lstat()
            seen[str(p)] = (st.st_size if p.is_file() else -1, st.st_mtime_ns if p.is_file() else 0)
    return seen


def run(args: list[str | Path], cwd: Path) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", *map(str, args)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, timeout=DEADLINE_S, env=env)


def assert_refused(res: subprocess.CompletedProcess[str], what: str) -> None:
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2, f"{what}: exit {res.returncode}\n{res.stderr[-3000:]}"
    assert "Traceback" not in res.stderr, f"{what}: traceback\n{res.stderr[-3000:]}"
    assert len(lines) == 1, f"{what}: {len(lines)} lines on stderr\n{res.stderr[-3000:]}"


def refused_and_nothing_written(args: list[str | Path], tmp: Path, watch: list[Path], what: str) -> None:
    before = snapshot(*watch)
    res = run(args, cwd=tmp)
    assert_refused(res, what)
    after = snapshot(*watch)
    assert after == before, f"{what}: files changed: {sorted(set(after) ^ set(before))[:5]}"


def train_args(data: Path, out: Path, iters: int) -> list[str | Path]:
    """A short training of the lite baseline into ``out/run`` (no GT sampling, no validation)."""
    cmd: list[str | Path] = ["detector.train", "--preset", "voxel_rcnn_lite", "--data", data, "--out", out / "run"]
    return [*cmd, "--iters", str(iters), "--no-gt-sampling", "--val-every", "0"]


# tool name -> arguments, given (dataset root, checkpoint, output folder)
Tool = Callable[[Path, Path, Path], list[str | Path]]
FRAME_TOOLS: dict[str, Tool] = {
    "info": lambda d, c, o: ["detector.data.info", d / "training" / "velodyne" / f"{FRAME_ID}.bin"],
    "inspect": lambda d, c, o: [
        "workbench.inspect",
        d / "training" / "velodyne" / f"{FRAME_ID}.bin",
        "--checkpoint",
        c,
        "--rerun-save",
        o / "x.rrd",
    ],
}
DATASET_TOOLS: dict[str, Tool] = {
    "evaluate": lambda d, c, o: [
        "workbench.evaluate",
        "--data",
        d,
        "--split",
        "all",
        "--checkpoint",
        c,
        "--out",
        o / "e",
    ],
    "fp": lambda d, c, o: ["workbench.fp", "--data", d, "--split", "all", "--checkpoint", c, "--out", o / "f"],
    "gt_database": lambda d, c, o: ["detector.train.gt_database", "--data", d, "--split", "all", "--quiet"],
    "train": lambda d, c, o: train_args(d, o, iters=1),
}


# ----------------------------------------------------------------------------------------------------------------------
# the matrix
# ----------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", sorted(BAD_FRAMES))
@pytest.mark.parametrize("tool", sorted(FRAME_TOOLS | DATASET_TOOLS))
def test_bad_frame(tmp_path: Path, checkpoint: Path, tool: str, case: str) -> None:
    data = dataset(tmp_path, frame=BAD_FRAMES[case])
    out = tmp_path / "out"
    out.mkdir()
    args = (FRAME_TOOLS | DATASET_TOOLS)[tool](data, checkpoint, out)
    refused_and_nothing_written(args, tmp_path, [data, out], f"{tool} × {case}")


@pytest.mark.parametrize("case", ["cut to 20-byte records", "text file"])
def test_training_with_validation_checks_the_val_frames_first(tmp_path: Path, case: str) -> None:
    """A bad *val* frame (the train frame is fine) stops `workbench.train --val-every 1` before training starts."""
    data = dataset(tmp_path)
    (data / "training" / "velodyne" / f"{FRAME_ID}.bin").write_bytes(BAD_FRAMES[case])  # 000000: the val split
    out = tmp_path / "out"
    out.mkdir()
    args = ["workbench.train", *train_args(data, out, iters=2)[1:-2], "--val-every", "1"]
    refused_and_nothing_written(args, tmp_path, [data, out], f"workbench.train × val frame {case}")


@pytest.mark.parametrize("case", sorted(GOOD_FRAMES))
@pytest.mark.parametrize("tool", sorted(FRAME_TOOLS))
def test_acceptable_frame(tmp_path: Path, checkpoint: Path, tool: str, case: str) -> None:
    data = dataset(tmp_path, frame=GOOD_FRAMES[case])
    out = tmp_path / "out"
    out.mkdir()
    res = run(FRAME_TOOLS[tool](data, checkpoint, out), cwd=tmp_path)
    assert res.returncode == 0, f"{tool} × {case}: exit {res.returncode}\n{res.stderr[-3000:]}"
    assert "Traceback" not in res.stderr
    if tool == "inspect":
        assert (out / "x.rrd").is_file() and not list(out.glob("*.partial"))


@pytest.mark.parametrize("case", sorted(BAD_CALIBS))
@pytest.mark.parametrize("tool", sorted(FRAME_TOOLS | DATASET_TOOLS))
def test_bad_calibration(tmp_path: Path, checkpoint: Path, tool: str, case: str) -> None:
    data = dataset(tmp_path, calib=BAD_CALIBS[case])
    out = tmp_path / "out"
    out.mkdir()
    args = (FRAME_TOOLS | DATASET_TOOLS)[tool](data, checkpoint, out)
    if tool == "info":
        args = [*args, "--calib", data / "training" / "calib" / f"{FRAME_ID}.txt"]
    refused_and_nothing_written(args, tmp_path, [data, out], f"{tool} × {case}")


CHECKPOINT_TOOLS: dict[str, Tool] = {
    "swa": lambda d, c, o: [
        "detector.train.swa",
        "--checkpoints",
        c,
        c,
        "--data",
        d,
        "--split",
        "all",
        "--out",
        o / "swa.safetensors",
    ],
    "inspect": FRAME_TOOLS["inspect"],
    "evaluate": DATASET_TOOLS["evaluate"],
    "fp": DATASET_TOOLS["fp"],
    "summary": lambda d, c, o: ["detector.summary", "--checkpoint", c],
    "serve": lambda d, c, o: ["workbench.serve", d / "training" / "velodyne" / f"{FRAME_ID}.bin", "--checkpoint", c],
    "precise_bn": lambda d, c, o: [
        "detector.train.precise_bn",
        "--checkpoint",
        c,
        "--data",
        d,
        "--split",
        "all",
        "--out",
        o / "bn.safetensors",
    ],
}


@pytest.mark.parametrize("case", ["NaN checkpoint", "mismatched json"])
@pytest.mark.parametrize("tool", sorted(CHECKPOINT_TOOLS))
def test_bad_checkpoint(tmp_path: Path, checkpoint: Path, tool: str, case: str) -> None:
    data = dataset(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    bad = bad_checkpoints(checkpoint, tmp_path)[case]
    refused_and_nothing_written(CHECKPOINT_TOOLS[tool](data, bad, out), tmp_path, [data, out], f"{tool} × {case}")


# --set FIELD=VALUE on every tool that builds a detector: a wrong name or value, or a change the weights cannot fit
SET_TOOLS: dict[str, Tool] = {
    **{k: CHECKPOINT_TOOLS[k] for k in ("inspect", "evaluate", "fp", "summary", "serve")},
    "train": lambda d, c, o: train_args(d, o, iters=2),
    "workbench.train": lambda d, c, o: ["workbench.train", *train_args(d, o, iters=2)[1:]],
}
BAD_SETS = {
    "unknown field": "head.score_thres=0.1",
    "bad value": "head.score_thresh=abc",
    "shape change": "head.shared_fc=[8, 8]",  # the checkpoint's weights cannot fit (a preset to train may change)
}


@pytest.mark.parametrize(
    ("tool", "case"),
    # a preset about to be trained has no weights to fit: a shape change is a fine input there
    [(t, c) for t in sorted(SET_TOOLS) for c in sorted(BAD_SETS) if not (c == "shape change" and t.endswith("train"))],
)
def test_bad_set(tmp_path: Path, checkpoint: Path, tool: str, case: str) -> None:
    data = dataset(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    args = [*SET_TOOLS[tool](data, checkpoint, out), "--set", BAD_SETS[case]]
    refused_and_nothing_written(args, tmp_path, [data, out], f"{tool} × --set {case}")


def _busy_port() -> tuple[socket.socket, int]:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    return s, s.getsockname()[1]


PORT_TOOLS: dict[str, Callable[[Path, Path, int], list[str | Path]]] = {
    "inspect --port": lambda f, c, p: ["workbench.inspect", f, "--checkpoint", c, "--rerun-serve", "--port", str(p)],
    "inspect --web-port": lambda f, c, p: [
        "workbench.inspect",
        f,
        "--checkpoint",
        c,
        "--rerun-serve",
        "--web-port",
        str(p),
    ],
    "serve --port": lambda f, c, p: ["workbench.serve", f, "--checkpoint", c, "--port", str(p)],
}


@pytest.mark.parametrize("tool", sorted(PORT_TOOLS))
def test_busy_port(tmp_path: Path, checkpoint: Path, tool: str) -> None:
    sock, port = _busy_port()
    try:
        frame = SIM / "training" / "velodyne" / f"{FRAME_ID}.bin"
        res = run(PORT_TOOLS[tool](frame, checkpoint, port), cwd=tmp_path)
        assert_refused(res, f"{tool} busy")
        assert str(port) in res.stderr
        assert list(tmp_path.iterdir()) == []
    finally:
        sock.close()


OUTPUT_TOOLS: dict[str, Tool] = {
    "inspect": FRAME_TOOLS["inspect"],
    "evaluate": DATASET_TOOLS["evaluate"],
    "fp": DATASET_TOOLS["fp"],
    "train": DATASET_TOOLS["train"],
    "gt_database": lambda d, c, o: ["detector.train.gt_database", "--data", d, "--out", o / "db", "--quiet"],
    "sim": lambda d, c, o: ["detector.data.sim", "--out", o / "sim", "--frames", "2", "--quiet"],
    "precise_bn": CHECKPOINT_TOOLS["precise_bn"],
    "convert": lambda d, c, o: ["detector.convert", "openpcdet", c, "--cfg", c, "--out", o / "m.safetensors"],
}


@pytest.mark.parametrize("tool", sorted(OUTPUT_TOOLS))
def test_unwritable_output(tmp_path: Path, checkpoint: Path, tool: str) -> None:
    """The output lies under a regular file (unwritable for root too): refused before any work."""
    data = dataset(tmp_path)
    blocker = tmp_path / "blocker"
    blocker.write_text("a file where a folder should be\n")
    refused_and_nothing_written(
        OUTPUT_TOOLS[tool](data, checkpoint, blocker), tmp_path, [data, blocker], f"{tool} × unwritable output"
    )


# ----------------------------------------------------------------------------------------------------------------------
# interrupts
# ----------------------------------------------------------------------------------------------------------------------

LONG_TOOLS: dict[str, Tool] = {
    "sim": lambda d, c, o: ["detector.data.sim", "--out", o / "sim", "--frames", "400", "--quiet"],
    "train": lambda d, c, o: train_args(d, o, iters=400),
    "evaluate": lambda d, c, o: [*DATASET_TOOLS["evaluate"](d, c, o), "--quiet"],
    "inspect": lambda d, c, o: [
        "workbench.inspect",
        d,
        "--split",
        "all",
        "--checkpoint",
        c,
        "--rerun-save",
        o / "x.rrd",
    ],
    "inspect --rerun-serve": lambda d, c, o: [
        "workbench.inspect",
        d / "training" / "velodyne" / f"{FRAME_ID}.bin",
        "--checkpoint",
        c,
        "--rerun-serve",
    ],
    "serve": lambda d, c, o: ["workbench.serve", d, "--split", "all", "--checkpoint", c],
}
SERVERS = {"inspect --rerun-serve", "serve"}
RESUMABLE = {"sim"}  # an interrupted simulation keeps its complete frames; the same command resumes


def _listening(proc: psutil.Process) -> bool:
    """Whether the process or one of its children listens on a TCP port."""
    conns = [c for q in [proc, *proc.children(recursive=True)] for c in q.net_connections("tcp")]
    return any(c.status == psutil.CONN_LISTEN for c in conns)


def _in_body(pid: int) -> bool | None:
    """Whether the tool's body runs: it catches SIGHUP (``SigCgt`` of ``/proc/PID/status``), which only
    :func:`detector.cli.run_guarded` does (the start-up guard of :mod:`detector.startup` catches SIGINT and SIGTERM
    alone). A tool started with SIGHUP ignored (``nohup``) keeps ignoring it; for one, catching SIGTERM is all there is
    to see. None where it cannot be read."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    masks = {k: int(v, 16) for k, _, v in (line.partition(":\t") for line in status.splitlines()) if k in MASKS}
    if len(masks) < 2:
        return None
    sig = signal.SIGTERM if masks["SigIgn"] >> (signal.SIGHUP - 1) & 1 else signal.SIGHUP
    return bool(masks["SigCgt"] >> (sig - 1) & 1)


MASKS = ("SigCgt", "SigIgn")


def _hangup_default() -> list[str]:
    """A command prefix that starts the tool with SIGHUP at its default (``env --default-signal``, GNU coreutils 8.31+),
    so that :func:`_in_body` sees the body even when the tests run under ``nohup``; empty where ``env`` cannot."""
    env = shutil.which("env")
    if env and subprocess.run([env, "--default-signal=HUP", "true"], capture_output=True).returncode == 0:
        return [env, "--default-signal=HUP"]
    return []


def _wait_busy(proc: psutil.Process, cpu_s: float, server: bool = False) -> None:
    """Until the tool's body runs (:func:`_in_body`: a signal during its 4-6 s CPU of imports meets the start-up
    guard, not the run's clean-up) and it has used ``cpu_s`` seconds of CPU (work begun), has exited, or (a
    ``server``) serves: a server whose work takes less CPU than that (a frame cropped to the camera FOV) then waits
    idle."""
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline and _in_body(proc.pid) is False:
        try:
            if proc.status() == psutil.STATUS_ZOMBIE:  # exited (not yet reaped)
                return
        except psutil.NoSuchProcess:
            return
        time.sleep(0.1)
    while time.monotonic() < deadline:
        try:
            t = proc.cpu_times()
            if t.user + t.system >= cpu_s or (server and _listening(proc)):
                return
        except psutil.NoSuchProcess:
            return
        time.sleep(0.2)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("tool", sorted(LONG_TOOLS))
def test_interrupt_leaves_nothing(tmp_path: Path, checkpoint: Path, tool: str, sig: signal.Signals) -> None:
    data = dataset(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    before = snapshot(data, out)
    cmd = [*_hangup_default(), sys.executable, "-m", *map(str, LONG_TOOLS[tool](data, checkpoint, out))]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    proc = psutil.Process(p.pid)
    tree: list[psutil.Process] = []
    try:
        _wait_busy(proc, 6.0 if tool in SERVERS else 4.0, server=tool in SERVERS)
        if tool in SERVERS:  # until it serves: its children (the viewer) exist by then
            deadline = time.monotonic() + DEADLINE_S
            while time.monotonic() < deadline and p.poll() is None and not _listening(proc):
                time.sleep(0.3)
        if p.poll() is None:
            tree = proc.children(recursive=True)
            p.send_signal(sig)
        _, err = p.communicate(timeout=DEADLINE_S)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    expected = 130 if sig == signal.SIGINT else 143
    servers_end_clean = tool in SERVERS and p.returncode == 0  # a server's normal end is Ctrl-C
    assert "Traceback" not in err, f"{tool}: traceback\n{err[-3000:]}"
    _gone, alive = psutil.wait_procs(tree, timeout=120)
    assert not alive, f"{tool}: processes left behind: {alive}"
    if p.returncode == 0 and not servers_end_clean:
        return  # finished before the signal arrived: a complete run, nothing to check here
    assert p.returncode in (expected, 0), f"{tool}: exit {p.returncode} after {sig.name}\n{err[-3000:]}"
    # progress bars aside, and what tqdm writes to clear one when interrupted ("\r   \r": blank once split at \r)
    lines = [ln for ln in err.strip().splitlines() if "%|" not in ln and ln.strip()]
    assert len(lines) <= 1, f"{tool}: stderr\n{err[-3000:]}"
    left = {k for k in snapshot(data, out) if k not in before}
    if tool in RESUMABLE:  # a resumable state, said so in the one line
        assert "resumes" in lines[-1], f"{tool}: {lines}"
        return
    assert not left, f"{tool}: interrupted run left {sorted(left)[:5]}"
    assert not [q for q in Path(tmp_path).rglob("*") if ".partial" in q.name], f"{tool}: a .partial is left"
