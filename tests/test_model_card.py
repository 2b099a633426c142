"""scripts/model_card.py on two tiny training runs: checkpoints exported, every table filled from the files."""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import replace
from pathlib import Path

import pandas as pd
import pytest
import torch

from detector.checkpoint import load_checkpoint
from detector.train.augment import AugmentConfig
from detector.train.loop import TrainConfig, train

sys.path.insert(0, str(Path(__file__).parent))
from conftest import REPO, tiny_config
from test_train import _write_frames


def _load_script():
    spec = importlib.util.spec_from_file_location("model_card", REPO / "scripts" / "model_card.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_model_card_from_two_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    work = tmp_path / "work"
    _write_frames(work / "sim_train", 2)
    _write_frames(work / "sim_val", 2)
    tc = TrainConfig(iters=2, batch_size=1, lr=0.01, checkpoint_every=1, keep_every=1, augment=AugmentConfig(False))
    for k, preset in enumerate(("pop_rcnn_v_lite", "voxel_rcnn_lite")):
        cfg = replace(tiny_config(), name=preset)
        train(cfg, work / "sim_train", work / f"run_{preset}", replace(tc, seed=k), progress=False)
    out = tmp_path / "models"
    card = _load_script()
    assert card.main(["--work", str(work), "--iteration", "2", "--out", str(out), "--threads", "1"]) == 0
    for preset in card.PRESETS:
        shipped = load_checkpoint(out / f"{preset}.safetensors")
        assert shipped.cfg.name == preset
    for png in ("training_curves.png", "range_breakdown.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    text = (out / "README.md").read_text()
    state = "interim snapshots at iteration 2 of 2** — training is not finished; weights averaged over the snapshots"
    assert f"{state} at iterations 1, 2" in text
    assert "precise BN" in text and "detector.train.swa" in text
    # SWA by default: the shipped weights are the mean of the snapshots from half the iteration on (here 1 and 2) ...
    for preset in card.PRESETS:
        snaps = [load_checkpoint(work / f"run_{preset}" / f"iter_00000{i}.safetensors").state_dict() for i in (1, 2)]
        shipped = dict(load_checkpoint(out / f"{preset}.safetensors").named_parameters())
        assert all(torch.allclose(v, (snaps[0][k] + snaps[1][k]) / 2, atol=1e-6) for k, v in shipped.items())
        assert not all(torch.equal(v, snaps[1][k]) for k, v in shipped.items())
    # ... and the snapshot alone is evaluated beside it, for reference
    assert "| POP-RCNN-V lite, iteration 2 alone (not shipped) |" in text
    assert (work / "eval_pop_rcnn_v_lite_iter_000002_pbn64" / "metrics.csv").is_file()
    # the range table: every class x level x range, with a signed POP − Voxel difference read from both metrics.csv
    rows = [ln for ln in text.splitlines() if ln.startswith(("| Car |", "| Pedestrian |", "| Cyclist |"))]
    assert len([r for r in rows if "LEVEL_" in r]) == 3 * 2 * 4
    pop = pd.read_csv(work / "eval_pop_rcnn_v_lite_iter_000002_swa1_pbn64" / "metrics.csv")
    vox = pd.read_csv(work / "eval_voxel_rcnn_lite_iter_000002_swa1_pbn64" / "metrics.csv")
    sel = {"metric": "waymo_ap", "category": "Car", "difficulty": "LEVEL_2", "range": "all"}
    a, b = (float(t.loc[(t[list(sel)] == pd.Series(sel)).all(axis=1), "value"].iloc[0]) for t in (pop, vox))
    car_l2 = next(r for r in rows if r.startswith("| Car | LEVEL_2 | all |"))
    assert f"{a - b:+.2f}" in car_l2
    assert "| Car | 85 |" in text and "not yet" in text  # the acceptance status is read, not assumed
    assert "CPU inference time per frame" in text and "| POP-RCNN-V lite |" in text
    # --swa-from 0: the snapshot alone, with recomputed BatchNorm statistics
    out0 = tmp_path / "models0"
    argv = ["--work", str(work), "--iteration", "2", "--out", str(out0), "--threads", "1", "--swa-from", "0"]
    assert card.main(argv) == 0
    text0 = (out0 / "README.md").read_text()
    assert "weights averaged" not in text0 and "alone (not shipped)" not in text0 and "--swa-from 0" in text0
    for preset in card.PRESETS:
        raw = load_checkpoint(work / f"run_{preset}" / "iter_000002.safetensors").state_dict()
        shipped = load_checkpoint(out0 / f"{preset}.safetensors").state_dict()
        assert all(torch.equal(raw[k], v) for k, v in shipped.items() if "running" not in k and "num_batches" not in k)

    # the final models: final weights or SWA, picked by the fixed rule on the selection set (not the validation set)
    outf = tmp_path / "models_final"
    with pytest.raises(SystemExit, match="no selection set"):
        card.main(["--work", str(work), "--out", str(outf), "--threads", "1"])
    _write_frames(work / "sim_select", 2)
    assert card.main(["--work", str(work), "--out", str(outf), "--threads", "1"]) == 0
    textf = (outf / "README.md").read_text()
    assert (
        "### Final weights or SWA" in textf
        and "final models at the end of the schedule" in textf
        and "| selection (final or SWA) |" in textf
    )
    assert "## Real KITTI scans" in textf and "| Car recall 3D 0.7 (%) |" in textf and "lite (new) |" in textf
    for preset, title in card.PRESETS.items():
        cands = {"final": f"{preset}_model_pbn64", "SWA": f"{preset}_model_swa1_pbn64"}
        scores = {k: pd.read_csv(work / f"select_{stem}" / "metrics.csv") for k, stem in cands.items()}
        pick, means = card.choose(scores)
        assert f"| {title} | {means['final']:.2f} | {means['SWA']:.2f} | {pick} |" in textf
        shipped = load_checkpoint(outf / f"{preset}.safetensors").state_dict()
        expect = load_checkpoint(work / "export" / f"{cands[pick]}.safetensors").state_dict()
        assert all(torch.equal(v, expect[k]) for k, v in shipped.items())
        other = "iteration 2 alone" if pick == "SWA" else "SWA"
        assert f"| {title}, {other} (not shipped) |" in textf
    assert "Sim-to-real" not in textf  # no WORK/sim_measured: no fine-tuning step

    # the sim-to-real step: the chosen weights fine-tuned on kitti_measured frames, shipped only by the fixed rule
    from detector.train.gt_database import main as gt_database

    _write_frames(work / "sim_measured", 2)
    assert gt_database(["--data", str(work / "sim_measured")]) == 0
    outm = tmp_path / "models_ft"
    argv = ["--work", str(work), "--out", str(outm), "--threads", "1", "--finetune-iters", "1", "--previous", str(outf)]
    with pytest.raises(SystemExit, match="sim_select_measured"):
        card.main(argv)
    _write_frames(work / "sim_select_measured", 2)
    assert card.main(argv) == 0
    textm = (outm / "README.md").read_text()
    assert "### Sim-to-real fine-tuning" in textm and "--iters 1 --batch-size 2 --lr 0.0005" in textm
    means = {}
    for preset, title in card.PRESETS.items():
        before = load_checkpoint(outf / f"{preset}.safetensors").state_dict()  # what the previous card shipped
        stem = next(p.stem for p in (work / "export").glob(f"{preset}_model_*pbn64.safetensors")
                    if all(torch.equal(v, before[k]) for k, v in load_checkpoint(p).state_dict().items()))  # fmt: skip
        ft = work / "export" / f"{stem}_ft_measured.safetensors"
        tuned = load_checkpoint(ft).state_dict()
        assert not all(torch.equal(v, before[k]) for k, v in tuned.items())  # one iteration changed the weights
        assert (work / f"run_{preset}_measured" / "init_from.json").is_file()
        means[preset] = {
            f"{when}{suffix}": card.mean_moderate(pd.read_csv(work / f"{prefix}_{s}" / "metrics.csv"))
            for when, s in (("before", stem), ("after", ft.stem))
            for suffix, prefix in (("", "select"), (" measured", "select_measured"))
        }
        m = means[preset]
        assert f"| {title} | {m['before']:.2f} | {m['after']:.2f} | {m['after'] - m['before']:+.2f} |" in textm
    ship = card.ship_finetuned(means)
    assert ("The fine-tuned models ship." in textm) == ship
    assert ("then fine-tuned on frames of the simulator's `kitti_measured` preset" in textm) == ship
    assert (
        "| sim-to-real fine-tuning | `python -m detector.data.sim --out WORK/sim_measured --preset kitti_measured"
        in textm
    )
    for preset, title in card.PRESETS.items():
        shipped = load_checkpoint(outm / f"{preset}.safetensors").state_dict()
        src = load_checkpoint(outf / f"{preset}.safetensors") if not ship else None
        expect = (
            src.state_dict()
            if src
            else load_checkpoint(next((work / "export").glob(f"{preset}_*_ft_measured.safetensors"))).state_dict()
        )
        assert all(torch.equal(v, expect[k]) for k, v in shipped.items())
        other = "before fine-tuning" if ship else "fine-tuned on kitti_measured"
        assert f"| {title}, {other} (not shipped) |" in textm
    # a fine-tuning run folder that started from other weights is refused, not reused
    record = work / "run_voxel_rcnn_lite_measured" / "init_from.json"
    kept = record.read_text()
    record.write_text(kept.replace('"sha256": "', '"sha256": "0'))
    with pytest.raises(SystemExit, match="fine-tuned from other weights"):
        card.main(argv)
    record.write_text(kept)
    # the real-scan report: before and after fine-tuning, beside the previous models (--previous)
    assert "lite (fine-tuned kitti_measured) |" in textm and "lite (before fine-tuning) |" in textm
    assert "lite (previous) |" in textm


def test_the_selection_rule() -> None:
    """The highest mean Moderate 3D AP over Car, Pedestrian and Cyclist wins; a missing class counts 0; a tie goes to
    the first candidate."""
    card = _load_script()

    def table(car: float, ped: float | None, cyc: float) -> pd.DataFrame:
        rows = [("Car", car), ("Pedestrian", ped), ("Cyclist", cyc), ("Car", 99.0)]
        return pd.DataFrame(
            [
                {"metric": "kitti_3d_r40", "category": c, "difficulty": "Moderate" if k < 3 else "Easy",
                 "iou": card.MATCH_IOU[c], "value": v}
                for k, (c, v) in enumerate(rows) if v is not None
            ]
        )  # fmt: skip

    pick, means = card.choose({"final": table(80, 50, 70), "SWA": table(79, 52, 70)})
    assert pick == "SWA" and means == pytest.approx({"final": 200 / 3, "SWA": 201 / 3})
    assert card.choose({"final": table(80, 50, 70), "SWA": table(80, 50, 70)})[0] == "final"
    assert card.choose({"final": table(80, 50, 70), "SWA": table(90, None, 90)})[0] == "final"  # 60 < 66.7


def test_the_fine_tuning_rule() -> None:
    """The fine-tuned pair ships when every preset loses at most FT_TOLERANCE on the nominal selection set and gains on
    the kitti_measured one; one preset failing keeps both."""
    card = _load_script()

    def m(before: float, after: float, before_m: float, after_m: float) -> dict[str, float]:
        return {"before": before, "after": after, "before measured": before_m, "after measured": after_m}

    tol = card.FT_TOLERANCE
    assert card.ship_finetuned({"a": m(80, 80 - tol, 60, 61), "b": m(70, 71, 50, 50.5)})
    assert not card.ship_finetuned({"a": m(80, 80 - tol - 0.01, 60, 70), "b": m(70, 71, 50, 55)})
    assert not card.ship_finetuned({"a": m(80, 81, 60, 60), "b": m(70, 71, 50, 55)})  # no gain on measured
    assert not card.ship_finetuned({"a": m(80, 81, 60, 65), "b": m(70, 68, 50, 55)})  # one preset fails: none ships
