"""Outputs and runs of the batch tools (issue #16): all-or-nothing outputs, interrupts, one-line errors.

Every check asserts what a user sees: the exit status, exactly one line on stderr without a traceback, and that no
file or folder is left behind (or that a folder the user already had is unchanged, byte for byte). Interrupts are
injected deterministically (a fake detector raising KeyboardInterrupt, or a SIGTERM sent once a marker file shows
the run is inside its second frame), and a full disk is an ``OSError(ENOSPC)`` raised by the atomic writer.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from detector.cli import run_guarded
from detector.stages import Detections

sys.path.insert(0, str(Path(__file__).parent))
from test_eval_cli import make_dataset, write_perfect_predictions

REPO = Path(__file__).resolve().parents[1]
ASSET = REPO / "assets" / "kitti_sim"
PY = sys.executable


# ------------------------------------------------------------------------------------------------ helpers


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every file (bytes) and folder (None) under ``root``, by relative path."""
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


def leftovers(root: Path) -> list[str]:
    """Hidden staging folders or temporary files anywhere under ``root``."""
    return [str(p) for p in root.rglob("*") if ".partial" in p.name or p.name.endswith(".tmp")]


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err[-3000:]
    return lines[0]


def run_cli(module: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([PY, "-m", module, *args], capture_output=True, text=True, cwd=REPO, env=env, timeout=timeout)


def exit_code(fn, argv: list[str]) -> int:
    try:
        return fn(argv)
    except SystemExit as e:  # argparse errors exit from inside parse_args
        return int(e.code)


@pytest.fixture
def data(tmp_path: Path) -> tuple[Path, Path]:
    """A 6-frame synthetic val split (frame 0 empty) and perfect predictions for it."""
    root, pred = tmp_path / "data", tmp_path / "pred"
    write_perfect_predictions(pred, make_dataset(root))
    return root, pred


@pytest.fixture
def sim_copy(tmp_path: Path) -> Path:
    """A copy of the 2-frame simulated asset dataset, its sim_config.json made as old as a record written before the
    frame count and val share were stored (such datasets are checked against their ImageSets files)."""
    dst = tmp_path / "kitti_sim"
    shutil.copytree(ASSET, dst)
    record = json.loads((dst / "sim_config.json").read_text())
    for key in ("frames", "split_val"):
        record.pop(key, None)
    (dst / "sim_config.json").write_text(json.dumps(record, indent=2) + "\n")
    return dst


class FakeDetector:
    """Stands in for ``resolve_model``'s model: one Car per frame; ``interrupt_at``: raise KeyboardInterrupt there."""

    def __init__(self, interrupt_at: int | None = None) -> None:
        from detector.config import DataConfig

        self.cfg = types.SimpleNamespace(class_names=("Car", "Pedestrian", "Cyclist"), data=DataConfig())
        self.calls = 0
        self.interrupt_at = interrupt_at

    def detect(self, points: np.ndarray, *, trace: bool = False) -> types.SimpleNamespace:
        self.calls += 1
        if self.calls == self.interrupt_at:
            raise KeyboardInterrupt
        det = Detections(
            boxes=torch.tensor([[10.0, 0.0, -1.0, 3.9, 1.6, 1.5, 0.0]]),
            scores=torch.tensor([0.9]),
            labels=torch.tensor([1]),
            batch_index=torch.tensor([0]),
            roi_index=torch.tensor([0]),
        )
        dens = types.SimpleNamespace(
            num_points=torch.tensor([5]), distance=torch.tensor([10.0]), density=torch.tensor([[0.1]])
        )
        return types.SimpleNamespace(detections=det, trace=types.SimpleNamespace(density=dens))


def use_fake_detector(monkeypatch: pytest.MonkeyPatch, model: FakeDetector) -> None:
    import workbench.session

    monkeypatch.setattr(workbench.session, "resolve_model", lambda *a, **k: (model, None))


def disk_full_on(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    """Every binding of ``atomic_write`` raises ENOSPC (no file name, as ``write(2)`` does) when writing ``name``."""
    from detector.data import io

    original = io.atomic_write

    @contextlib.contextmanager
    def full(path, mode="w"):
        with original(path, mode) as f:
            if Path(path).name == name:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            yield f

    for mod_name, mod in list(sys.modules.items()):
        if mod_name.split(".")[0] in ("detector", "workbench") and getattr(mod, "atomic_write", None) is original:
            monkeypatch.setattr(mod, "atomic_write", full)


# ------------------------------------------------------------------------------------------------ detector.cli


def test_staged_output_commits_all_or_nothing_and_keeps_the_users_files(tmp_path: Path) -> None:
    from detector.cli import staged_output

    out = tmp_path / "a" / "b" / "out"
    with pytest.raises(RuntimeError), staged_output(out) as stage:
        stage.path("x.txt").write_text("half")
        raise RuntimeError("boom")
    assert not (tmp_path / "a").exists()  # the folders made for the run are gone too
    with staged_output(out) as stage:
        stage.path("sub/x.txt").write_text("1")
    assert (out / "sub" / "x.txt").read_text() == "1" and not leftovers(tmp_path)
    # an existing folder: outputs replaced, the user's files kept, stale outputs of the tool removed
    (out / "notes.txt").write_text("mine")
    (out / "old.png").write_text("earlier run")
    with staged_output(out, stale=("*.png",)) as stage:
        stage.path("sub/x.txt").write_text("2")
    assert snapshot(out) == {"notes.txt": b"mine", "sub": None, "sub/x.txt": b"2"}
    before = snapshot(out)
    with pytest.raises(KeyboardInterrupt), staged_output(out) as stage:
        stage.path("sub/x.txt").write_text("3")
        raise KeyboardInterrupt
    assert snapshot(out) == before and not leftovers(tmp_path)


def test_staged_output_reports_a_full_disk_with_the_users_path(tmp_path: Path) -> None:
    from detector.cli import UsageError, staged_output

    out = tmp_path / "out"
    with pytest.raises(UsageError) as e, staged_output(out) as stage:
        stage.path("ok.txt").write_text("1")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(stage.path("big.bin")))
    assert str(e.value) == f"{out / 'big.bin'}: No space left on device"
    assert not out.exists() and not leftovers(tmp_path)
    elsewhere = tmp_path / "rec.rrd"  # a file outside the folder: a temporary beside it, renamed at the commit
    with staged_output(out) as stage:
        stage.target(elsewhere).write_text("r")
        assert not elsewhere.exists()
    assert elsewhere.read_text() == "r" and not leftovers(tmp_path)


def test_run_guarded_turns_sigterm_into_an_interrupt(capsys: pytest.CaptureFixture[str]) -> None:
    before = signal.getsignal(signal.SIGTERM)

    def body() -> int:
        assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, signal.SIG_IGN, None)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(30)  # interrupted by the signal
        return 0

    assert run_guarded("prog", body) == 128 + signal.SIGTERM
    assert one_line(capsys.readouterr().err) == "prog: interrupted"
    assert signal.getsignal(signal.SIGTERM) == before

    def disk_full() -> int:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    assert run_guarded("prog", disk_full) == 2
    assert one_line(capsys.readouterr().err) == "prog: error: No space left on device"


# ------------------------------------------------------------------------------------------------ 1. simulator


def test_sim_rerun_with_other_parameters_is_refused(sim_copy: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from detector.data.sim import main as sim

    same = ["--out", str(sim_copy), "--seed", "5", "--quiet"]
    before = snapshot(sim_copy)
    # the asset's record has no frames / val share: they are checked against its ImageSets files
    for extra, needle in (
        (["--frames", "1", "--split-val", "0.5"], "--frames 2 (ImageSets/train.txt + val.txt), --frames 1 given"),
        (["--frames", "2", "--split-val", "0"], "--split-val 0.5 (1 of 2 in ImageSets/val.txt), --split-val 0.0 given"),
    ):
        assert exit_code(sim, [*same, *extra]) == 2
        assert needle in one_line(capsys.readouterr().err)
        assert snapshot(sim_copy) == before
    # identical parameters resume (nothing to generate) and store frames and val share
    assert sim([*same, "--frames", "2", "--split-val", "0.5"]) == 0
    assert "0 frames generated, 2 already complete" in capsys.readouterr().out
    record = json.loads((sim_copy / "sim_config.json").read_text())
    assert (record["frames"], record["split_val"], record["seed"]) == (2, 0.5, 5)
    after = snapshot(sim_copy)
    assert {k: v for k, v in after.items() if k != "sim_config.json"} == {
        k: v for k, v in before.items() if k != "sim_config.json"
    }
    for extra, needle in (
        (
            ["--frames", "2", "--split-val", "0"],
            "another val share: --split-val 0.5 (sim_config.json), --split-val 0.0",
        ),
        (["--frames", "1", "--split-val", "0.5"], "another number of frames: --frames 2 (sim_config.json), --frames 1"),
        (["--frames", "3", "--split-val", "0.5"], "--frames 2 (sim_config.json), --frames 3 given"),
        (["--frames", "1", "--seed", "6"], "another seed: --seed 5 (sim_config.json), --seed 6 given"),
        (["--frames", "2", "--split-val", "0.5", "--preset", "waymo"], "another preset: --preset kitti"),
    ):
        assert exit_code(sim, [*same, *extra]) == 2
        assert needle in one_line(capsys.readouterr().err)
        assert snapshot(sim_copy) == after


def test_sim_absurd_frame_counts_are_refused_up_front(tmp_path: Path) -> None:
    out = tmp_path / "sim"
    for frames, needle in ((str(10**20), "--frames must be at most 1,000,000"), ("1e20", "invalid int value")):
        r = run_cli("detector.data.sim", "--out", str(out), "--frames", frames, "--quiet", timeout=120)
        assert r.returncode == 2 and needle in one_line(r.stderr)
        assert not out.exists()


# ------------------------------------------------------------------------------------------------ 2. stale figures


def test_no_figures_run_references_and_leaves_only_its_own_figures(data: tuple[Path, Path], tmp_path: Path) -> None:
    from workbench.evaluate import main

    root, pred = data
    out = tmp_path / "out"
    argv = ["--data", str(root), "--predictions", str(pred), "--out", str(out), "--quiet"]
    assert main(argv) == 0
    assert "![AP vs range](ap_vs_range.png)" in (out / "report.md").read_text()
    (out / "notes.txt").write_text("the user's")
    assert main([*argv, "--no-figures"]) == 0
    report = (out / "report.md").read_text()
    assert ".png" not in report and "No figures were drawn in this run" in report
    assert sorted(p.name for p in out.iterdir()) == ["metrics.csv", "notes.txt", "report.md"]


# ------------------------------------------------------------------------------------------------ 3. partial outputs


def test_evaluate_interrupted_in_the_detector_leaves_nothing(
    data: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from workbench.evaluate import main

    root, _ = data
    out = tmp_path / "out"
    argv = ["--data", str(root), "--preset", "x", "--out", str(out), "--quiet", "--no-figures"]
    use_fake_detector(monkeypatch, FakeDetector(interrupt_at=2))
    assert main(argv) == 130
    assert one_line(capsys.readouterr().err) == "python -m workbench.evaluate: interrupted"
    assert not out.exists() and not leftovers(tmp_path)
    # a complete run, then an interrupted one in the same folder: the folder is as the complete run left it
    use_fake_detector(monkeypatch, FakeDetector())
    assert main(argv) == 0
    assert sorted(p.name for p in (out / "predictions").iterdir()) == [f"{i:06d}.txt" for i in range(6)]
    (out / "notes.txt").write_text("the user's")
    before = snapshot(out)
    use_fake_detector(monkeypatch, FakeDetector(interrupt_at=2))
    assert main(argv) == 130
    assert snapshot(out) == before and not leftovers(tmp_path)
    # a run on fewer frames replaces the earlier run's prediction files
    use_fake_detector(monkeypatch, FakeDetector())
    assert main([*argv, "--ids", "000002"]) == 0
    assert [p.name for p in (out / "predictions").iterdir()] == ["000002.txt"]
    assert "1 frames evaluated" in (out / "report.md").read_text() and (out / "notes.txt").exists()


_SIGTERM_SCRIPT = textwrap.dedent(
    """
    import sys, time, types
    from pathlib import Path
    import torch
    import workbench.session
    from detector.config import DataConfig
    from detector.stages import Detections

    marker = Path(sys.argv[1])

    class Slow:
        cfg = types.SimpleNamespace(class_names=("Car", "Pedestrian", "Cyclist"), data=DataConfig())
        calls = 0

        def detect(self, points, trace=False):
            Slow.calls += 1
            if Slow.calls == 2:  # inside the second frame: the first prediction file is written
                marker.write_text("in frame 2")
                time.sleep(600)
            empty = torch.zeros(0, dtype=torch.long)
            det = Detections(torch.zeros(0, 7), torch.zeros(0), empty, empty, empty)
            return types.SimpleNamespace(detections=det, trace=None)

    workbench.session.resolve_model = lambda *a, **k: (Slow(), None)
    from workbench.evaluate import main
    sys.exit(main(sys.argv[2:]))
    """
)


def test_evaluate_sigterm_in_a_subprocess_leaves_nothing(data: tuple[Path, Path], tmp_path: Path) -> None:
    root, _ = data
    out, marker = tmp_path / "out", tmp_path / "marker"
    cmd = [PY, "-c", _SIGTERM_SCRIPT, str(marker), "--data", str(root), "--preset", "x", "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300  # generous: a loaded machine imports torch slowly
        while not marker.exists():
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.monotonic() < deadline, "the run never reached its second frame"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
    assert one_line(err) == "python -m workbench.evaluate: interrupted"
    assert not out.exists() and not leftovers(tmp_path)


def test_fp_checks_every_output_path_before_any_work(
    data: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, pred = data
    out = tmp_path / "out"
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    base = ["--data", str(root), "--predictions", str(pred), "--out", str(out), "--quiet", "--no-figures"]
    r = run_cli("workbench.fp", *base, "--rerun-save", str(blocker / "fp.rrd"))
    assert r.returncode == 2 and "the folder of --rerun-save is not a folder" in one_line(r.stderr)
    assert not out.exists()
    from workbench.fp import main

    for rrd, needle in ((out / "report.md", "would overwrite an output"), (tmp_path / "no" / "fp.rrd", "not exist")):
        assert exit_code(main, [*base, "--rerun-save", str(rrd)]) == 2
        assert needle in one_line(capsys.readouterr().err)
        assert not out.exists() and not (tmp_path / "no").exists()
    assert main([*base, "--rerun-save", str(out / "rec" / "fp.rrd")]) == 0  # inside --out: created with it
    assert (out / "rec" / "fp.rrd").stat().st_size > 0 and not leftovers(tmp_path)


@pytest.mark.parametrize(("tool", "fails_on"), [("evaluate", "report.md"), ("fp", "errors.md")])
def test_full_disk_leaves_nothing_and_names_the_users_folder(
    data: tuple[Path, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    tool: str,
    fails_on: str,
) -> None:
    import workbench.evaluate
    import workbench.fp

    main = {"evaluate": workbench.evaluate.main, "fp": workbench.fp.main}[tool]
    root, pred = data
    out = tmp_path / "out"
    argv = ["--data", str(root), "--predictions", str(pred), "--out", str(out), "--quiet", "--no-figures"]
    assert main(argv) == 0  # an earlier complete run, and a file of the user's
    (out / "notes.txt").write_text("the user's")
    before = snapshot(out)
    disk_full_on(monkeypatch, fails_on)
    assert main(argv) == 2
    line = one_line(capsys.readouterr().err)
    assert line.endswith(f"error: writing {out} failed: No space left on device"), line
    assert snapshot(out) == before and not leftovers(tmp_path)
    fresh = tmp_path / "fresh"
    assert main([*argv[:-3], str(fresh), "--quiet", "--no-figures"]) == 2
    assert str(fresh) in one_line(capsys.readouterr().err) and not fresh.exists() and not leftovers(tmp_path)


def test_train_and_gt_database_leave_no_run_folder_on_an_early_error(tmp_path: Path, sim_copy: Path) -> None:
    run = tmp_path / "runs" / "r1"
    r = run_cli("detector.train", "--data", str(tmp_path / "missing"), "--out", str(run))
    line = one_line(r.stderr)
    assert r.returncode == 2 and "the data folder does not exist" in line and "GT database" not in line
    assert not (tmp_path / "runs").exists()
    from detector.train.gt_database import main as gt_main
    from detector.train.loop import main as train_main

    assert train_main(["--data", str(sim_copy), "--out", str(run)]) == 2  # no GT database built yet
    assert not (tmp_path / "runs").exists()
    # a split naming a frame that is not there: no (empty) database folder
    with open(sim_copy / "ImageSets" / "train.txt", "a") as f:
        f.write("000009\n")
    r = run_cli("detector.train.gt_database", "--data", str(sim_copy), "--quiet")
    assert r.returncode == 2 and "000009" in one_line(r.stderr)
    assert not (sim_copy / "gt_database").exists() and not leftovers(sim_copy)
    (sim_copy / "ImageSets" / "train.txt").write_text("000001\n")
    assert gt_main(["--data", str(sim_copy), "--quiet"]) == 0
    assert sorted(p.name for p in (sim_copy / "gt_database").iterdir()) == [
        "Car.npy",
        "Cyclist.npy",
        "Pedestrian.npy",
        "index.json",
    ]


def test_train_interrupted_before_its_first_resume_point_leaves_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from conftest import tiny_config
    from test_train import _write_frames

    import detector.train.loop as loop
    from detector.train.augment import AugmentConfig

    data = tmp_path / "data"
    _write_frames(data, 2)
    tc = loop.TrainConfig(iters=2, batch_size=1, checkpoint_every=2, augment=AugmentConfig(gt_sampling=False))
    calls = []

    def interrupted(*args, **kwargs) -> None:
        calls.append(1)
        raise KeyboardInterrupt

    monkeypatch.setattr(loop, "_save_state", interrupted)
    with pytest.raises(KeyboardInterrupt):
        loop.train(tiny_config(), data, tmp_path / "run", tc, progress=False)
    assert calls and not (tmp_path / "run").exists()


# ------------------------------------------------------------------------------------------------ 4. tracebacks


@pytest.mark.parametrize("damage", ["truncate", "garbage"])
def test_resume_from_a_corrupt_state_is_one_line_naming_it(tmp_path: Path, sim_copy: Path, damage: str) -> None:
    from dataclasses import asdict

    from detector.train.augment import AugmentConfig
    from detector.train.loop import TrainConfig

    run = tmp_path / "run"
    run.mkdir()
    (run / "train_config.json").write_text(json.dumps(asdict(TrainConfig(iters=1, augment=AugmentConfig(False)))))
    state = run / "state.pt"
    if damage == "truncate":
        torch.save({"iteration": 1, "optimizer": {"w": torch.zeros(1000)}}, state)
        state.write_bytes(state.read_bytes()[: state.stat().st_size // 2])
    else:
        state.write_bytes(b"\x00garbage\xff" * 10)
    before = snapshot(run)
    r = run_cli("detector.train", "--data", str(sim_copy), "--out", str(run), "--resume", "--iters", "1",
                "--no-gt-sampling")  # fmt: skip
    assert r.returncode == 2 and f"{state}: not a readable training state" in one_line(r.stderr)
    assert snapshot(run) == before


@pytest.mark.parametrize("tool", ["evaluate", "fp"])
def test_frame_limits_and_repeated_ids_are_one_line(
    data: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], tool: str
) -> None:
    import workbench.evaluate
    import workbench.fp

    main = {"evaluate": workbench.evaluate.main, "fp": workbench.fp.main}[tool]
    root, pred = data
    out = tmp_path / "out"
    argv = ["--data", str(root), "--predictions", str(pred), "--out", str(out), "--quiet", "--no-figures"]
    for extra, needle in (
        (["--frames-limit", "0"], "--frames-limit must be >= 1"),
        (["--frames-limit", "-3"], "--frames-limit must be >= 1"),
        (["--ids", "000001,000001"], "--ids: 000001 given more than once"),
        (["--ids", ","], "no frame id given"),
    ):
        assert exit_code(main, [*argv, *extra]) == 2
        assert needle in one_line(capsys.readouterr().err)
        assert not out.exists()


def test_repeated_ids_in_a_subprocess(data: tuple[Path, Path], tmp_path: Path) -> None:
    root, pred = data
    out = tmp_path / "out"
    r = run_cli("workbench.evaluate", "--data", str(root), "--predictions", str(pred), "--out", str(out),
                "--ids", "000000,000000", "--quiet")  # fmt: skip
    assert r.returncode == 2 and "000000 given more than once" in one_line(r.stderr) and not out.exists()


# ------------------------------------------------------------------------------------------------ 6. devices


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_cuda_without_cuda_is_one_line(data: tuple[Path, Path], tmp_path: Path, capsys, sim_copy: Path) -> None:
    import workbench.evaluate
    import workbench.fp
    from detector.train.loop import main as train_main

    root, _ = data
    out = tmp_path / "out"
    for main in (workbench.evaluate.main, workbench.fp.main):
        for device, needle in (("cuda", "--device cuda: CUDA is not available"), ("gpu", "not a device")):
            argv = ["--data", str(root), "--preset", "pop_rcnn_v_lite", "--out", str(out), "--device", device]
            assert main([*argv, "--quiet"]) == 2
            assert needle in one_line(capsys.readouterr().err)
    assert train_main(["--data", str(sim_copy), "--out", str(out), "--device", "cuda", "--no-gt-sampling"]) == 2
    assert "--device cuda: CUDA is not available" in one_line(capsys.readouterr().err)
    assert not out.exists()
