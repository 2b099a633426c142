"""TIDE-style false-positive attribution, the ΔAP oracle and ``python -m workbench.fp`` (issue 7; EVALUATION.md §3)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from detector.data import io
from detector.data.predictions import detections_to_kitti
from detector.stages import Detections
from workbench.analysis.error_oracle import FIX_TYPES, average_precision, delta_ap
from workbench.analysis.false_positives import (
    ERROR_TYPES,
    STATUSES,
    ErrorConfig,
    FrameDetections,
    attribute_frame,
    attribute_frames,
    false_positive_table,
    miss_table,
)
from workbench.analysis.matching import DEFAULT_MATCH_IOU, MATCH_IOU, match_frame, match_threshold
from workbench.fp import main

CALIB = io.Calibration.kitti_like()
CAR = (3.9, 1.6, 1.5)
PED = (0.8, 0.6, 1.75)


def box(x: float, y: float, dims: tuple[float, float, float] = CAR, z: float | None = None, yaw: float = 0.0) -> list:
    return [x, y, -1.7 + dims[2] / 2 if z is None else z, *dims, yaw]


def fill(b: list, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points strictly inside box b (yaw 0)."""
    local = rng.uniform(-0.4, 0.4, (n, 3)) * np.array(b[3:6])
    return np.column_stack([local + np.array(b[:3]), rng.uniform(0, 1, n)]).astype(np.float32)


def statuses(fe) -> list[str]:
    return [STATUSES[s] for s in fe.status]


# The scene with one error of each type and one miss.
GT = [box(10, 0), box(10, 8), box(20, -5, PED), box(40, 0)]
GT_NAMES = ["Car", "Car", "Pedestrian", "Car"]
DETS = [
    (box(10, 0), "Car", 0.9),  # TP on GT0
    (box(10.2, 0), "Car", 0.8),  # Dupe of GT0
    (box(11.5, 8), "Car", 0.7),  # Loc on GT1: BEV/3D IoU 2.4 / 5.4 = 0.44
    (box(20, -5, PED), "Cyclist", 0.6),  # Cls: exactly the pedestrian
    (box(20.4, -5, PED), "Cyclist", 0.5),  # Both: IoU 1/3 with the pedestrian, no cyclist GT
    (box(25, 15), "Car", 0.95),  # Bkg, with points: possibly unlabelled
]


def each_type_frame(points: bool = True) -> FrameDetections:
    rng = np.random.default_rng(0)
    pts = np.concatenate([fill(GT[0], 50, rng), fill(DETS[5][0], 40, rng)]) if points else None
    return FrameDetections(
        "000000",
        np.array(GT),
        GT_NAMES,
        np.array([d[0] for d in DETS]),
        [d[1] for d in DETS],
        np.array([d[2] for d in DETS]),
        pts,
    )


@pytest.mark.parametrize("iou", ["bev", "3d"])
def test_one_error_of_each_type(iou: str) -> None:
    fe = attribute_frame(each_type_frame(), ErrorConfig(iou=iou))
    assert statuses(fe) == ["TP", "Dupe", "Loc", "Cls", "Both", "Bkg"]
    assert fe.error_gt.tolist()[:5] == [0, 0, 1, 2, 2]
    assert fe.error_iou[2] == pytest.approx(2.4 / 5.4, abs=1e-6)
    assert fe.error_iou[4] == pytest.approx(1 / 3, abs=1e-6)
    # GT1 is claimed by the Loc error (not a Miss), GT3 is missed
    assert fe.gt_status.tolist() == [0, -2, -2, -1]
    assert fe.pred_points.tolist() == [50, 50, 0, 0, 0, 40]


def test_bev_and_3d_differ_on_a_height_offset() -> None:
    f = FrameDetections("f", np.array([box(10, 0)]), ["Car"], np.array([box(10, 0, z=-0.2)]), ["Car"], np.array([0.9]))
    assert statuses(attribute_frame(f, ErrorConfig(iou="bev"))) == ["TP"]
    assert statuses(attribute_frame(f, ErrorConfig(iou="3d"))) == ["Loc"]  # z overlap 0.75 / 1.5: IoU 1/3


def test_duplicates_misses_and_frames_without_gt() -> None:
    g = np.array([box(10, 0), box(10, 6)])
    d = np.array([box(10, 0), box(10.1, 0), box(10, 0.1), box(10, 6)])
    f = FrameDetections("f", g, ["Car", "Car"], d, ["Car"] * 4, np.array([0.5, 0.9, 0.7, 0.3]))
    fe = attribute_frame(f)
    # best score first takes GT0; the exact box (0.5) and the 0.7 one are duplicates
    assert statuses(fe) == ["Dupe", "TP", "Dupe", "TP"]
    empty = FrameDetections("e", np.zeros((0, 7)), [], d[:2], ["Car", "Pedestrian"], np.array([0.5, 0.4]))
    assert statuses(attribute_frame(empty)) == ["Bkg", "Bkg"]
    only_gt = FrameDetections("g", g, ["Car", "Van"], np.zeros((0, 7)), [], np.zeros(0))
    fe = attribute_frame(only_gt)
    assert fe.gt_status.tolist() == [-1, -3]  # a Van is not an evaluated class: never a Miss
    assert miss_table([fe])["category"].tolist() == ["Car"]


def test_non_evaluated_predictions_are_dropped_and_other_class_gt_gives_cls() -> None:
    f = FrameDetections("f", np.array([box(10, 0)]), ["Van"], np.array([box(10, 0)] * 2), ["Car", "Tram"], np.ones(2))
    fe = attribute_frame(f)
    assert statuses(fe) == ["Cls"]  # the Car prediction on a Van (Van threshold: default 0.5)
    assert fe.pred_names.tolist() == ["Car"]


def test_possibly_unlabelled_flag_rule() -> None:
    fe = attribute_frame(each_type_frame())
    table = false_positive_table([fe])
    assert table["error_type"].tolist() == ["Bkg", "Dupe", "Loc", "Cls", "Both"]  # by score
    assert table["possibly_unlabelled"].tolist() == [True, False, False, False, False]
    assert table.loc[0, "num_points"] == 40 and table.loc[0, "gt_index"] == -1
    assert table.loc[3, "gt_category"] == "Pedestrian" and table.loc[3, "best_iou"] == pytest.approx(1.0)
    strict = ErrorConfig(unlabelled_min_points=41)
    assert not false_positive_table([attribute_frame(each_type_frame(), strict)], strict)["possibly_unlabelled"].any()
    low_score = ErrorConfig(unlabelled_min_score=0.96)
    assert not false_positive_table([attribute_frame(each_type_frame(), low_score)], low_score)[
        "possibly_unlabelled"
    ].any()
    no_points = false_positive_table([attribute_frame(each_type_frame(points=False))])
    assert (no_points["num_points"] == -1).all() and not no_points["possibly_unlabelled"].any()


# ------------------------------------------------------------------------------------------------ AP and ΔAP


def dap_of(frames: list[FrameDetections], cls: str = "Car", rng_name: str = "all") -> dict[str, tuple[float, float]]:
    t = delta_ap(attribute_frames(frames))
    sel = t[(t["category"] == cls) & (t["range"] == rng_name)].set_index("error_type")
    return {k: (float(sel.loc[k, "ap"]), float(sel.loc[k, "delta_ap"])) for k in FIX_TYPES}


def car_frame(dets: list[tuple[list, float]], gts: list[list]) -> FrameDetections:
    return FrameDetections(
        "f",
        np.array(gts).reshape(-1, 7),
        ["Car"] * len(gts),
        np.array([d[0] for d in dets]).reshape(-1, 7),
        ["Car"] * len(dets),
        np.array([d[1] for d in dets]),
    )


def test_average_precision_by_hand() -> None:
    assert average_precision(np.array([0.9, 0.8]), np.array([True, True]), 2) == pytest.approx(100.0)
    assert average_precision(np.array([0.9, 0.8]), np.array([False, True]), 1) == pytest.approx(50.0)
    assert average_precision(np.array([0.9]), np.array([True]), 2) == pytest.approx(50.0)
    # TP, FP, TP over 2 GT: envelope 1 up to recall 0.5, 2/3 above; Waymo steps of 0.05 -> one trapezoid between
    by_hand = 0.5 * 1.0 + 0.05 * (1.0 + 2 / 3) / 2 + 0.45 * 2 / 3
    got = average_precision(np.array([0.9, 0.8, 0.7]), np.array([True, False, True]), 2)
    assert got == pytest.approx(100 * by_hand)
    assert average_precision(np.zeros(0), np.zeros(0, bool), 0) == 100.0
    assert average_precision(np.array([0.5]), np.array([False]), 0) == 0.0


def test_delta_ap_of_each_fixed_type_by_hand() -> None:
    a, b = box(10, 0), box(10, 6)
    tp_fp_tp = 100 * (0.5 + 0.05 * (1 + 2 / 3) / 2 + 0.45 * 2 / 3)
    # Bkg between two TPs: fixing it removes the FP
    d = dap_of([car_frame([(a, 0.9), (box(30, 20), 0.8), (b, 0.7)], [a, b])])
    assert d["Bkg"] == pytest.approx((tp_fp_tp, 100 - tp_fp_tp))
    assert all(d[t][1] == 0 for t in ("Loc", "Cls", "Dupe", "Both", "Miss"))
    assert d["All"][1] == pytest.approx(100 - tp_fp_tp)
    # Dupe in the same place
    d = dap_of([car_frame([(a, 0.9), (box(10.2, 0), 0.8), (b, 0.7)], [a, b])])
    assert d["Dupe"] == pytest.approx((tp_fp_tp, 100 - tp_fp_tp)) and d["Bkg"][1] == 0
    # Loc on the only GT: AP 0 -> 100; not a Miss
    d = dap_of([car_frame([(box(11.5, 0), 0.9)], [a])])
    assert d["Loc"] == (0.0, 100.0) and d["Miss"][1] == 0.0
    # Miss: one of two GT found, AP 50 -> 100
    d = dap_of([car_frame([(a, 0.9)], [a, b])])
    assert d["Miss"] == pytest.approx((50.0, 50.0))
    # Cls: a Pedestrian box on a car; fixing it turns it into the car's TP
    f = FrameDetections("f", np.array([a]), ["Car"], np.array([a]), ["Pedestrian"], np.array([0.9]))
    d = dap_of([f])
    assert d["Cls"] == (0.0, 100.0) and d["Loc"][1] == 0.0
    t = delta_ap(attribute_frames([f]))
    cls_rows = t[(t["error_type"] == "Cls") & (t["range"] == "all")].set_index("category")
    assert cls_rows.loc["Car", "num_errors"] == 1 and cls_rows.loc["Pedestrian", "num_errors"] == 1
    assert cls_rows.loc["Cyclist", "num_errors"] == 0 and cls_rows.loc["Cyclist", "delta_ap"] == 0


def test_loc_fix_takes_only_the_best_error_per_gt() -> None:
    a = box(10, 0)
    # two Loc errors on one GT: the better scoring one becomes the TP, the other is removed -> AP 100
    d = dap_of([car_frame([(box(11.5, 0), 0.9), (box(8.5, 0), 0.8)], [a])])
    assert d["Loc"] == (0.0, 100.0)


def random_frames(seed: int, n: int = 6) -> list[FrameDetections]:
    rng = np.random.default_rng(seed)
    names = ["Car", "Pedestrian", "Cyclist", "Van"]
    dims = {"Car": CAR, "Pedestrian": PED, "Cyclist": (1.8, 0.6, 1.7), "Van": (5.0, 2.0, 2.2)}
    out = []
    for i in range(n):
        m = int(rng.integers(0, 8))
        gn = list(rng.choice(names, m, p=[0.5, 0.2, 0.2, 0.1]))
        gb = [box(rng.uniform(3, 70), rng.uniform(-30, 30), dims[c], yaw=rng.uniform(-math.pi, math.pi)) for c in gn]
        db, dn = [], []
        for b, c in zip(gb, gn, strict=True):
            for _ in range(int(rng.integers(0, 3))):
                jb = np.array(b) + np.r_[rng.normal(0, 0.4, 3), 0, 0, 0, rng.normal(0, 0.2)]
                db.append(jb)
                dn.append(str(rng.choice(names[:3])) if rng.random() < 0.2 else (c if c != "Van" else "Car"))
        for _ in range(int(rng.integers(0, 3))):
            c = str(rng.choice(names[:3]))
            db.append(box(rng.uniform(3, 70), rng.uniform(-30, 30), dims[c]))
            dn.append(c)
        out.append(
            FrameDetections(
                f"{i:06d}", np.array(gb).reshape(-1, 7), gn, np.array(db).reshape(-1, 7), dn, rng.uniform(0, 1, len(db))
            )
        )
    return out


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_delta_ap_invariants(seed: int) -> None:
    frames = attribute_frames(random_frames(seed))
    t = delta_ap(frames)
    assert (t["delta_ap"] >= 0).all()
    assert np.allclose(t["delta_ap"], np.maximum(t["ap_fixed"] - t["ap"], 0))
    assert (t.loc[t["num_errors"] == 0, "delta_ap"] == 0).all()  # no error of a type: nothing to gain
    fix_all = t[(t["error_type"] == "All") & (t["num_gt"] > 0)]
    assert np.allclose(fix_all["ap_fixed"], 100.0)
    # every detection has exactly one status; counts per class add up
    table = false_positive_table(frames)
    assert set(table["error_type"]) <= set(ERROR_TYPES)
    assert len(table) == sum(int((f.status != 0).sum()) for f in frames)


def test_range_buckets_follow_the_gt() -> None:
    near, far = box(10, 0), box(45, 0)
    f = car_frame([(near, 0.9), (box(46.5, 0), 0.8), (box(60, 20), 0.7)], [near, far])
    t = delta_ap(attribute_frames([f]))
    cell = t[(t["category"] == "Car") & (t["error_type"] == "Loc")].set_index("range")
    assert cell.loc["0-30", "num_gt"] == 1 and cell.loc["0-30", "ap"] == 100.0
    assert cell.loc["30-50", "num_errors"] == 1 and cell.loc["30-50", "delta_ap"] == 100.0
    bkg = t[(t["category"] == "Car") & (t["error_type"] == "Bkg")].set_index("range")
    assert bkg.loc["50+", "num_errors"] == 1 and bkg.loc["50+", "num_gt"] == 0


# ------------------------------------------------------------------------------------------------ CLI


def lines(boxes: list, names: list[str], scores: np.ndarray | None = None) -> list[io.KittiObject]:
    objs = detections_to_kitti(np.array(boxes).reshape(-1, 7), np.ones(len(boxes)), names, CALIB)
    if scores is None:
        return [io.KittiObject(**{**o.__dict__, "score": None}) for o in objs]
    return [io.KittiObject(**{**o.__dict__, "score": float(s)}) for o, s in zip(objs, scores, strict=True)]


def make_split(root: Path) -> Path:
    """Frame 0: the each-type scene; frame 1: a car whose label was removed, still detected; frame 2: empty."""
    rng = np.random.default_rng(0)
    unlabelled = box(15, -6)
    frames = {
        "000000": (GT, GT_NAMES, DETS, np.concatenate([fill(GT[0], 50, rng), fill(DETS[5][0], 40, rng)])),
        "000001": (
            [box(12, 5)],
            ["Car"],
            [(box(12, 5), "Car", 0.85), (unlabelled, "Car", 0.9)],
            np.concatenate([fill(box(12, 5), 60, rng), fill(unlabelled, 80, rng)]),
        ),
        "000002": (
            [],
            [],
            [],
            np.column_stack([rng.uniform(-20, 20, (50, 3)), rng.uniform(0, 1, 50)]).astype(np.float32),
        ),
    }
    pred_dir = root / "preds"
    for fid, (gb, gn, dets, pts) in frames.items():
        io.write_points(root / "data" / "training" / "velodyne" / f"{fid}.bin", pts)
        io.write_label(root / "data" / "training" / "label_2" / f"{fid}.txt", lines(gb, gn) if gb else [])
        io.write_calib(root / "data" / "training" / "calib" / f"{fid}.txt", CALIB)
        dl = lines([d[0] for d in dets], [d[1] for d in dets], np.array([d[2] for d in dets])) if dets else []
        io.write_label(pred_dir / f"{fid}.txt", dl)
    (root / "data" / "ImageSets").mkdir(parents=True)
    (root / "data" / "ImageSets" / "val.txt").write_text("000000\n000001\n000002\n")
    return pred_dir


def test_cli_writes_tables_gallery_and_recording(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from workbench.rrd import entity_instance_counts

    pred_dir = make_split(tmp_path)
    out = tmp_path / "out"
    rrd = out / "fp.rrd"  # inside --out, which does not exist yet: created for it
    rc = main(["--data", str(tmp_path / "data"), "--predictions", str(pred_dir), "--out", str(out),
               "--rerun-save", str(rrd), "--quiet"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    fps = pd.read_csv(out / "false_positives.csv")
    for col in ("frame", "category", "score", "error_type", "best_iou", "distance", "num_points",
                "possibly_unlabelled"):  # fmt: skip
        assert col in fps.columns
    assert len(fps) == 6
    assert sorted(fps["error_type"]) == sorted(["Dupe", "Loc", "Cls", "Both", "Bkg", "Bkg"])
    flagged = fps[fps["possibly_unlabelled"]]
    assert sorted(flagged["frame"].astype(int).tolist()) == [0, 1]  # the removed car's label is found
    assert flagged["num_points"].min() >= 20
    misses = pd.read_csv(out / "misses.csv")
    assert misses.columns.tolist() == ["frame", "gt_index", "category", "distance", "num_points"] and len(misses) == 1
    dap = pd.read_csv(out / "delta_ap.csv")
    assert set(dap["error_type"]) == set(FIX_TYPES) and (dap["delta_ap"] >= 0).all()
    text = (out / "errors.md").read_text()
    assert "ΔAP per error type, all ranges" in text and "| Car |" in text
    assert "Top 6 false positives" in (out / "report.md").read_text()
    pngs = sorted((out / "gallery").glob("*.png"))
    assert len(pngs) == 6 and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 2000 for p in pngs)
    assert (out / "delta_ap.png").stat().st_size > 2000
    counts = entity_instance_counts(rrd)
    assert counts["world/fp"] == len(fps) and counts["fp/info"] == len(fps)
    assert counts["world/points"] > 0 and counts["world/gt"] > 0
    assert not list(tmp_path.glob(".fp.*partial"))


def test_cli_top_limits_the_listing(tmp_path: Path) -> None:
    from workbench.rrd import entity_instance_counts

    pred_dir = make_split(tmp_path)
    out, rrd = tmp_path / "out", tmp_path / "fp.rrd"
    assert main(["--data", str(tmp_path / "data"), "--predictions", str(pred_dir), "--out", str(out), "--top", "2",
                 "--rerun-save", str(rrd), "--quiet", "--iou", "bev"]) == 0  # fmt: skip
    assert len(pd.read_csv(out / "false_positives.csv")) == 6
    assert len(list((out / "gallery").glob("*.png"))) == 2
    assert entity_instance_counts(rrd)["world/fp"] == 2


@pytest.mark.parametrize(
    "extra",
    [
        ["--predictions", "{tmp}/nowhere"],
        ["--predictions", "{tmp}/preds", "--top", "-1"],
        ["--predictions", "{tmp}/preds", "--split", "test"],
        ["--predictions", "{tmp}/preds", "--ids", "999999"],
        ["--predictions", "{tmp}/preds", "--rerun-save", "{tmp}/no/such/dir/fp.rrd"],
        ["--predictions", "{tmp}/preds", "--background-iou", "2"],
        ["--predictions", "{tmp}/preds", "--iou", "2d"],
    ],
)
def test_cli_bad_input_one_line_exit_2_nothing_written(
    tmp_path: Path, capsys: pytest.CaptureFixture, extra: list[str]
) -> None:
    make_split(tmp_path)
    out = tmp_path / "out"
    argv = ["--data", str(tmp_path / "data"), "--out", str(out), "--quiet"] + [a.format(tmp=tmp_path) for a in extra]
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse errors
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error" in err
    assert not out.exists()


def test_cli_bad_prediction_file(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    pred_dir = make_split(tmp_path)
    (pred_dir / "000001.txt").write_text("Car 0 0 0 1 2 3\n")
    out = tmp_path / "out"
    assert main(["--data", str(tmp_path / "data"), "--predictions", str(pred_dir), "--out", str(out)]) == 2
    assert "000001.txt:1" in capsys.readouterr().err and not out.exists()


def test_cli_detector_path_adds_dadcs_columns(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--preset runs a model in memory with its trace; the DADCS numbers follow detections.roi_index."""
    import types

    import torch

    import workbench.fp
    import workbench.session
    from detector.config import DataConfig

    make_split(tmp_path)
    boxes = torch.tensor([box(25, 15), box(10.2, 0)], dtype=torch.float32)

    class FakeModel:
        cfg = types.SimpleNamespace(class_names=("Car", "Pedestrian", "Cyclist"), data=DataConfig())

        def detect(self, points: np.ndarray, *, trace: bool = False) -> types.SimpleNamespace:
            assert trace
            zeros = torch.zeros(2, dtype=torch.int64)
            det = Detections(boxes, torch.tensor([0.9, 0.8]), torch.tensor([1, 1]), zeros, torch.tensor([2, 0]))
            density = types.SimpleNamespace(
                num_points=torch.tensor([5, 6, 7]),
                distance=torch.tensor([10.0, 11.0, 12.0]),
                density=torch.tensor([[0.1], [0.2], [0.3]]),
            )
            return types.SimpleNamespace(detections=det, trace=types.SimpleNamespace(density=density))

    monkeypatch.setattr(workbench.session, "resolve_model", lambda *a, **k: (FakeModel(), None))
    out = tmp_path / "out"
    argv = ["--data", str(tmp_path / "data"), "--preset", "x", "--out", str(out), "--quiet", "--no-figures"]
    assert main([*argv, "--ids", "000000"]) == 0
    fps = pd.read_csv(out / "false_positives.csv").set_index("error_type")
    assert fps.loc["Bkg", "dadcs_num_points"] == 7 and fps.loc["Bkg", "dadcs_density_0"] == pytest.approx(0.3)
    assert fps.loc["Bkg", "dadcs_distance"] == pytest.approx(12.0)
    assert len(fps) == 1  # box(10.2, 0) is the TP of the car at (10, 0)
    assert fps.loc["Bkg", "possibly_unlabelled"]  # the points of frame 0 lie inside box(25, 15)
    # the model's own LiDAR boxes reach the table (no KITTI round trip)
    assert fps.loc["Bkg", ["x", "y", "z", "dx", "dy", "dz", "heading"]].to_numpy(float) == pytest.approx(
        boxes[0].numpy(), abs=1e-6
    )
    assert "predictions" not in {p.name for p in out.iterdir()}  # nothing but the outputs is written


def test_cli_detector_path_with_no_detections_counts_every_label_as_missed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A model that finds nothing: no false positives, every labelled object a miss, exit 0 (not a crash)."""
    import types

    import torch

    import workbench.session
    from detector.config import DataConfig

    make_split(tmp_path)

    class BlindModel:
        cfg = types.SimpleNamespace(class_names=("Car", "Pedestrian", "Cyclist"), data=DataConfig())

        def detect(self, points: np.ndarray, *, trace: bool = False) -> types.SimpleNamespace:
            none = torch.zeros(0, dtype=torch.int64)
            det = Detections(torch.zeros(0, 7), torch.zeros(0), none, none, none)
            density = types.SimpleNamespace(
                num_points=torch.zeros(0), distance=torch.zeros(0), density=torch.zeros(0, 1)
            )
            return types.SimpleNamespace(detections=det, trace=types.SimpleNamespace(density=density))

    monkeypatch.setattr(workbench.session, "resolve_model", lambda *a, **k: (BlindModel(), None))
    out = tmp_path / "out"
    assert main(["--data", str(tmp_path / "data"), "--preset", "x", "--out", str(out), "--quiet", "--no-figures"]) == 0
    assert len(pd.read_csv(out / "false_positives.csv")) == 0
    assert len(pd.read_csv(out / "misses.csv")) == len(GT) + 1  # frame 0's labels and frame 1's car


def test_from_detections_and_from_kitti_give_the_same_attribution() -> None:
    """The model path (Detections, names from class_names) and the disk path (KITTI lines) agree on one frame."""
    import torch

    names = ("Car", "Pedestrian", "Cyclist")
    label = {n: i + 1 for i, n in enumerate(names)}
    det = Detections(
        torch.tensor([d[0] for d in DETS], dtype=torch.float64),
        torch.tensor([d[2] for d in DETS]),
        torch.tensor([label[d[1]] for d in DETS]),
        torch.zeros(len(DETS), dtype=torch.int64),
        torch.arange(len(DETS)),
    )
    gt = lines(GT, GT_NAMES)
    pts = each_type_frame().points
    from_model = FrameDetections.from_kitti("f", gt, [], CALIB, pts)  # GT from label lines, as fp reads them
    from_model = FrameDetections.from_detections("f", from_model.gt_boxes, from_model.gt_names, det, names, points=pts)
    assert list(from_model.pred_names) == [d[1] for d in DETS] and from_model.dadcs_num_points is None
    pred = lines([d[0] for d in DETS], [d[1] for d in DETS], np.array([d[2] for d in DETS]))
    from_disk = FrameDetections.from_kitti("f", gt, pred, CALIB, pts)
    a, b = attribute_frame(from_model), attribute_frame(from_disk)
    assert statuses(a) == statuses(b) == ["TP", "Dupe", "Loc", "Cls", "Both", "Bkg"]
    assert a.error_gt.tolist() == b.error_gt.tolist() and a.pred_points.tolist() == b.pred_points.tolist()
    np.testing.assert_allclose(a.error_iou, b.error_iou, atol=1e-5)


@pytest.mark.parametrize("iou", ["bev", "3d"])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_tp_set_is_match_frames_per_class(seed: int, iou: str) -> None:
    """The FP analysis's TPs are exactly the viewer matcher's (match_frame per class at MATCH_IOU): no drift."""
    config = ErrorConfig(iou=iou)
    for frame in random_frames(seed, n=4):
        fe = attribute_frame(frame, config)
        for c in config.classes:
            pi = np.flatnonzero(fe.pred_names == c)
            gi = np.flatnonzero(fe.gt_names == c)
            m = match_frame(fe.gt_boxes[gi], fe.pred_boxes[pi], fe.pred_scores[pi], MATCH_IOU[c], kind=iou)
            want = {(int(pi[p]), int(gi[g])) for p, g in enumerate(m.pred_gt) if g >= 0}
            got = {(int(p), int(fe.error_gt[p])) for p in pi if fe.status[p] == 0}
            assert got == want, (frame.frame_id, c)


def test_error_config_thresholds_are_the_match_table() -> None:
    config = ErrorConfig()
    assert dict(config.match_iou) == MATCH_IOU and config.threshold("Van") == DEFAULT_MATCH_IOU
    assert all(config.threshold(c) == match_threshold(c) for c in (*MATCH_IOU, "Tram"))


def test_unlabelled_flag_on_a_simulated_frame(tmp_path: Path) -> None:
    """A simulated split with one labelled car's label removed: the (oracle) detection of it is a flagged Bkg FP."""
    pytest.importorskip("open3d")
    from detector.data.sim import main as simulate
    from workbench.rrd import entity_instance_counts

    data = tmp_path / "sim"
    assert simulate(["--out", str(data), "--frames", "3", "--seed", "3", "--split-val", "0.4", "--quiet"]) == 0
    val = (data / "ImageSets" / "val.txt").read_text().split()
    pred_dir = tmp_path / "preds"
    removed = None
    for fid in val:
        label = data / "training" / "label_2" / f"{fid}.txt"
        objs = [o for o in io.read_label(label) if not o.is_dontcare]
        io.write_label(pred_dir / f"{fid}.txt", [io.KittiObject(**{**o.__dict__, "score": 0.9}) for o in objs])
        cars = [i for i, o in enumerate(objs) if o.type == "Car"]
        if removed is None and cars:
            removed = (fid, objs[cars[0]])
            io.write_label(label, [o for o in io.read_label(label) if o != objs[cars[0]]])
    assert removed is not None, "the simulated val split has no car"
    out, rrd = tmp_path / "out", tmp_path / "fp.rrd"
    argv = ["--data", str(data), "--predictions", str(pred_dir), "--out", str(out), "--rerun-save", str(rrd)]
    assert main([*argv, "--quiet", "--no-figures"]) == 0
    fps = pd.read_csv(out / "false_positives.csv", dtype={"frame": str})
    assert len(fps) == 1
    row = fps.iloc[0]
    assert (row["frame"], row["category"], row["error_type"]) == (removed[0], "Car", "Bkg")
    assert bool(row["possibly_unlabelled"]) and row["num_points"] >= 20
    assert entity_instance_counts(rrd)["world/fp"] == len(fps)
