"""Tidy tables, metrics.csv, the paper layouts and the published numbers (checked against the paper's LaTeX)."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from workbench.analysis import paper
from workbench.analysis.breakdown import (
    CSV_COLUMNS,
    METRIC_NAMES,
    compare_runs,
    metrics_table,
    recall_by_points,
    table_i,
    table_kitti_val,
    table_range,
    to_markdown,
    write_metrics_csv,
)
from workbench.analysis.kitti_ap import evaluate_kitti
from workbench.analysis.matching import EvalInputs, ObjectTable
from workbench.analysis.plots import (
    plot_ap_vs_range,
    plot_pr_curves,
    plot_range_comparison,
    plot_recall_vs_points,
    save_figure,
)
from workbench.analysis.waymo_ap import evaluate_waymo

TEX = Path(__file__).resolve().parents[2] / "shared" / "paper" / "pop-rcnn.tex"


def small_inputs(n_car: int = 45, n_ped: int = 5) -> EvalInputs:
    """Cars and pedestrians in a row along x, detected perfectly; LiDAR and camera columns both filled."""
    from detector.data.io import Calibration, KittiObject
    from detector.data.predictions import detections_to_kitti

    calib = Calibration.kitti_like()
    boxes = [[6.0 + 1.5 * k, (-1) ** k * 4.0, -0.9, 3.9, 1.6, 1.5, 0.1] for k in range(n_car)]
    boxes += [[8.0 + 2.0 * k, 8.0, -0.8, 0.8, 0.6, 1.75, 0.0] for k in range(n_ped)]
    names = ["Car"] * n_car + ["Pedestrian"] * n_ped
    b = np.array(boxes)
    objs = detections_to_kitti(b, np.full(len(b), 0.8), names, calib)
    gts = [KittiObject(**{**o.__dict__, "score": None}) for o in objs]
    gt = ObjectTable.from_objects([gts])
    pred = ObjectTable.from_objects([objs])
    gt = replace(gt, boxes_lidar=b, num_points=np.full(len(b), 40))
    pred = replace(pred, boxes_lidar=b)
    return EvalInputs(("000000",), gt, pred)


@pytest.fixture(scope="module")
def results():
    inp = small_inputs()
    return evaluate_kitti(inp, metrics=("bbox", "bev", "3d")), evaluate_waymo(inp)


def test_metrics_table_rows_columns_and_flags(results, tmp_path: Path) -> None:
    kitti, waymo = results
    df = metrics_table(kitti, waymo)
    assert tuple(df.columns[:7]) == CSV_COLUMNS and {"overlap_set", "low_gt"} <= set(df.columns)
    assert set(df["metric"]) == set(METRIC_NAMES)
    # 4 KITTI metrics x 3 classes x 3 difficulties x 2 IoU sets + 2 Waymo metrics x 3 x 2 levels x 4 ranges
    assert len(df) == 4 * 3 * 3 * 2 + 2 * 3 * 2 * 4
    assert df["low_gt"].tolist() == (df["num_gt"] < 41).tolist()
    car = df[(df["metric"] == "kitti_3d_r40") & (df["category"] == "Car") & (df["iou"] == 0.7)]
    # several cars are far or small in the image (not Easy), so num_gt differs per difficulty; all are found
    want = np.where(car["num_gt"] >= 41, 100.0, (car["num_gt"] - 1) / 40 * 100)
    assert np.allclose(car["value"], want) and car["num_gt"].nunique() > 1
    ped = df[(df["metric"] == "waymo_ap") & (df["category"] == "Pedestrian") & (df["range"] == "all")]
    assert ped["num_gt"].tolist() == [5, 5] and ped["value"].tolist() == [100.0, 100.0]  # 40 points: LEVEL_1
    write_metrics_csv(df, tmp_path / "metrics.csv")
    back = pd.read_csv(tmp_path / "metrics.csv")
    assert tuple(back.columns) == CSV_COLUMNS and len(back) == len(df)
    with_2d = metrics_table(kitti, waymo, include_2d=True)
    assert {"kitti_bbox_r40", "kitti_aos_r40"} <= set(with_2d["metric"])
    write_metrics_csv(with_2d, tmp_path / "m2.csv")
    assert set(pd.read_csv(tmp_path / "m2.csv")["metric"]) == set(METRIC_NAMES)


def test_recall_by_points_bins(results) -> None:
    _, waymo = results
    rec = recall_by_points(waymo)
    row = rec[(rec["category"] == "Car") & (rec["points"] == "21-50")]
    assert row["num_gt"].item() == 45 and row["recall"].item() == 100.0
    assert rec["num_gt"].sum() == 50 and rec["points"].iloc[0] == "1-5"


def test_paper_layouts(results) -> None:
    kitti, waymo = results
    ours = metrics_table(kitti, waymo)
    pub = paper.published_table()
    t1 = table_i(ours, pub)
    assert t1.iloc[0]["source"] == "this run" and t1.iloc[0]["Veh. L1 mAP"] == "100.00"
    pop = t1[t1["method"] == "POP-RCNN-V"].iloc[0]
    assert (pop["Veh. L1 mAP"], pop["Cyc. L2 mAPH"]) == ("77.89", "69.98")
    t2 = table_range(ours, pub, "Car")
    assert t2[t2["method"] == "POP-RCNN-V"].iloc[0]["L2 50m-inf"] == "44.96/44.39"
    assert t2.iloc[0]["L1 30-50m"].startswith("100.00")
    kv = table_kitti_val(ours, pub)
    assert kv[kv["method"] == "POP-RCNN-V"].iloc[0]["Car Mod."] == "85.92"
    assert kv.iloc[0]["Cyclist Easy"] == "n/a"  # no cyclist in this run
    md = to_markdown(kv)
    assert md.splitlines()[1].startswith("|---") and md.count("\n") == len(kv) + 1


def test_figures_render_headless(results, tmp_path: Path) -> None:
    kitti, waymo = results
    ours = metrics_table(kitti, waymo)
    for name, fig in (
        ("a.png", plot_ap_vs_range(ours, paper.published_table())),
        ("b.png", plot_pr_curves(kitti, waymo)),
        ("c.png", plot_recall_vs_points(recall_by_points(waymo))),
    ):
        save_figure(fig, tmp_path / name)
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"


def test_compare_runs_side_by_side_with_signed_difference(results, tmp_path: Path) -> None:
    kitti, waymo = results
    a = metrics_table(kitti, waymo)
    b = a.copy()
    waymo_rows = b["metric"].isin(("waymo_ap", "waymo_aph"))
    b.loc[waymo_rows, "value"] = b.loc[waymo_rows, "value"] - 12.5  # run b is 12.5 points worse everywhere
    cmp = compare_runs({"POP": a, "Voxel": b})
    # 3 classes x 2 levels x 4 ranges, every cell present once
    assert len(cmp) == 3 * 2 * 4 and not cmp.duplicated(["category", "level", "range"]).any()
    assert {"AP POP", "AP Voxel", "AP POP − Voxel", "APH POP − Voxel", "num_gt", "low_gt"} <= set(cmp.columns)
    has_gt = cmp["num_gt"] > 0
    assert np.allclose(cmp.loc[has_gt, "AP POP − Voxel"], 12.5)
    assert np.allclose(cmp.loc[has_gt, "APH POP − Voxel"], 12.5)
    assert cmp.loc[~has_gt, "AP POP"].isna().all()  # Cyclist: no ground truth, no number
    back = compare_runs({"Voxel": b, "POP": a})  # the sign follows the order given
    assert np.allclose(back.loc[has_gt, "AP Voxel − POP"], -12.5)
    car = cmp[(cmp["category"] == "Car") & (cmp["level"] == "LEVEL_1") & (cmp["range"] == "all")].iloc[0]
    assert car["num_gt"] == 45 and not car["low_gt"] and car["AP POP"] == 100.0
    with pytest.raises(ValueError, match="exactly two"):
        compare_runs({"POP": a})
    fewer = b[~((b["category"] == "Car") & (b["metric"] == "waymo_ap"))].copy()
    fewer = pd.concat([fewer, a[(a["category"] == "Car") & (a["metric"] == "waymo_ap")].assign(num_gt=3)])
    with pytest.raises(ValueError, match="different ground truth"):
        compare_runs({"POP": a, "Voxel": fewer})
    save_figure(plot_range_comparison({"POP": a, "Voxel": b}), tmp_path / "cmp.png")
    assert (tmp_path / "cmp.png").read_bytes()[:4] == b"\x89PNG"


# ------------------------------------------------------------------------------------------------ published numbers


def tex_rows(label: str) -> list[list[str]]:
    tex = TEX.read_text()
    end = tex.index(f"\\label{{{label}}}")
    body = tex[
        tex.rindex("\\begin{tabular}", 0, end) : tex.index("\\end{tabular}", tex.rindex("\\begin{tabular}", 0, end))
    ]
    rows = []
    for line in body.split("\\\\"):
        if "&" not in line:
            continue
        cells = [re.sub(r"\\textbf\{([^}]*)\}", r"\1", c) for c in line.split("&")]
        cells = [re.sub(r"\\cite\{[^}]*\}|\\multicolumn\{\d+\}\{[^}]*\}|\\hline|[{}]", "", c).strip() for c in cells]
        rows.append(cells)
    return rows


def numbers(cells: list[str]) -> list[float | None]:
    out: list[float | None] = []
    for c in cells:
        for part in c.split("/"):
            out.append(None if part.strip() == "-" else float(part))
    return out


@pytest.mark.skipif(not TEX.is_file(), reason=f"paper source not found at {TEX}")
def test_published_numbers_match_the_paper_source() -> None:
    rows = [r for r in tex_rows("tab:wod_obj") if r[1][:1].isdigit()]
    assert [tuple(numbers(r[1:])) for r in rows] == [vals for _, _, vals in paper.TABLE_I]
    for label, data in (
        ("tab:wod_veh_range", paper.RANGE_CAR),
        ("tab:wod_ped_range", paper.RANGE_PEDESTRIAN),
        ("tab:wod_cyc_range", paper.RANGE_CYCLIST),
    ):
        rows = [r for r in tex_rows(label) if "/" in r[1] and r[1][:1].isdigit()]
        assert [tuple(numbers(r[1:])) for r in rows] == [vals for _, _, vals in data]
    rows = [r for r in tex_rows("tab:kitti-val") if r[1][:1].isdigit()]
    assert [tuple(numbers(r[1:])) for r in rows] == [vals for _, _, vals in paper.KITTI_VAL]
    assert [r[0].split()[0] for r in rows] == [m.split()[0] for _, m, _ in paper.KITTI_VAL]


def test_published_table_is_labelled_and_tidy() -> None:
    pub = paper.published_table()
    assert pub["dataset"].str.contains("published").all()
    assert set(pub["table"]) == {"I", "II", "III", "IV", "V"}
    row = pub[(pub["table"] == "V") & (pub["method"] == "POP-RCNN-V") & (pub["difficulty"] == "Moderate")]
    assert row["value"].tolist() == [85.92] and row["iou"].tolist() == [0.7]
    assert paper.RUNTIME["POP-RCNN-V"] == (142, 1583)
