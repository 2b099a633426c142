"""Published numbers of the POP-RCNN paper, for the report's side-by-side tables. PUBLISHED NUMBERS, NOT OURS.

Every value here is copied from the paper (`../shared/paper/pop-rcnn.tex`) and summarised in
`../shared/reference/DETECTOR.md` §2.9. They were measured on the **Waymo Open Dataset** validation split (202
sequences; Tables I-IV; the ablations on a 10 % training subset) and on the **KITTI val** split (3,769 frames; Table V),
with the official tools. Any number this workbench computes comes from a different dataset (our own split, often the
simulator's), different labels and a re-implemented protocol, so the two can be laid side by side but never compared
as equals; every table built from this module says so.

Notes on the transcription: "-" in the paper is ``None``; the KITTI val table lists Voxel-RCNN and PV-RCNN twice (the
second block, "POP-RCNN vs. baseline", is the comparison the paper discusses, with PV-RCNN's Cyclist numbers only
there); Part-A2's KITTI val Cyclist row reads 73.07 / 88.31 / 70.20 (Easy below Moderate) in the paper and is kept as
printed. Table I reports "mAP/mAPH"; the paper's KITTI tables are 3D AP R40 at IoU 0.7 (Car) and 0.5 (Cyclist).
"""

from __future__ import annotations

import pandas as pd

from workbench.analysis.matching import MATCH_IOU

__all__ = [
    "ABLATION_COMPONENTS",
    "ABLATION_FUSE",
    "ABLATION_RANGE",
    "KITTI_VAL",
    "RANGE_CAR",
    "RANGE_CYCLIST",
    "RANGE_PEDESTRIAN",
    "RUNTIME",
    "SOURCE",
    "TABLE_I",
    "published_table",
]

SOURCE = "POP-RCNN paper (published numbers; Waymo Open Dataset val / KITTI val, not this dataset)"
#: IoU of the Table V rows (KITTI val, Car and Cyclist only): the project's one table restricted to those classes.
#: Tables I-IV (Waymo) use :data:`workbench.analysis.matching.MATCH_IOU` as it is; both are the official thresholds.
KITTI_IOU = {c: MATCH_IOU[c] for c in ("Car", "Cyclist")}

#: Table I, WOD val by object type: (method, group, (Veh L1 mAP, mAPH, Veh L2 mAP, mAPH, Ped L1 ..., Cyc L2 mAPH)).
TABLE_I: tuple[tuple[str, str, tuple[float | None, ...]], ...] = (
    ("SECOND", "others", (72.27, 71.69, 63.85, 63.33, 68.7, 58.18, 60.72, 51.31, 60.62, 59.28, 58.34, 57.05)),
    ("PillarNet-34", "others", (79.1, 78.6, 70.9, 70.5, 80.6, 74.0, 72.3, 66.2, 72.3, 71.2, 69.7, 68.7)),
    ("Part-A2", "others", (74.82, 74.32, 65.88, 65.42, 71.76, 63.64, 62.53, 55.3, 67.35, 66.15, 65.05, 63.89)),
    ("PV-RCNN++ (1f)", "others", (79.25, 78.78, 70.61, 70.18, 81.83, 76.28, 73.17, 68.0, 73.72, 72.66, 71.21, 70.19)),
    ("PDV", "others", (76.85, 76.33, 69.3, 68.81, 74.19, 65.96, 65.85, 58.28, 68.71, 67.55, 66.49, 65.36)),
    ("VoxSet", "others", (77.82, None, 70.21, None, None, None, None, None, None, None, None, None)),
    ("BtcDet", "others", (78.58, 78.06, 70.1, 69.61, None, None, None, None, None, None, None, None)),
    ("Pyramid-PV", "others", (76.3, 75.68, 67.23, 66.68, None, None, None, None, None, None, None, None)),
    ("CasA", "others", (78.55, 78.06, 69.67, 69.23, 77.22, 70.6, 68.06, 62.08, 68.19, 66.76, 65.73, 64.33)),
    ("CenterPoint", "others", (76.7, 76.2, 68.8, 68.3, 79.0, 72.9, 71.0, 65.3, None, None, None, None)),
    ("SST_TS (1f)", "others", (76.22, 75.79, 68.04, 67.64, 81.39, 74.05, 72.82, 65.93, None, None, None, None)),
    ("CenterFormer (1f)", "others", (75.2, 74.7, 70.2, 69.7, 78.6, 73.0, 73.6, 68.3, 72.3, 71.3, 69.8, 68.8)),
    ("M3DETR", "others", (75.71, 75.08, 66.58, 66.02, None, None, None, None, None, None, None, None)),
    ("Voxel-RCNN", "POP-RCNN vs. baseline", (75.59, None, 66.59, None, None, None, None, None, None, None, None, None)),
    (
        "POP-RCNN-V",
        "POP-RCNN vs. baseline",
        (77.89, 77.42, 69.47, 69.04, 80.04, 74.06, 71.58, 66.01, 73.75, 72.68, 71.04, 69.98),
    ),
    (
        "PV-RCNN†",
        "POP-RCNN vs. baseline",
        (78.0, 77.5, 69.43, 68.98, 79.21, 73.03, 70.42, 64.72, 71.46, 70.27, 68.95, 67.79),
    ),
    (
        "POP-RCNN-PV",
        "POP-RCNN vs. baseline",
        (78.84, 78.37, 70.55, 70.13, 81.68, 76.17, 73.43, 68.22, 73.52, 72.38, 70.83, 69.73),
    ),
)

#: Tables II-IV, WOD val by range: (level, method, (0-30 mAP, mAPH, 30-50 mAP, mAPH, 50+ mAP, mAPH)).
RANGE_CAR: tuple[tuple[str, str, tuple[float | None, ...]], ...] = (
    ("LEVEL_1", "Part-A2", (92.35, None, 75.91, None, 54.06, None)),
    ("LEVEL_1", "CT3D", (92.51, None, 75.07, None, 55.36, None)),
    ("LEVEL_1", "PV-RCNN++ (1f)", (93.34, None, 78.08, None, 57.19, None)),
    ("LEVEL_1", "Pyramid-PV", (92.67, 92.2, 74.91, 74.21, 54.54, 53.45)),
    ("LEVEL_1", "VoxSet", (92.5, None, 70.1, None, 43.2, None)),
    ("LEVEL_1", "PDV", (93.13, 92.71, 75.49, 74.91, 54.75, 53.9)),
    ("LEVEL_1", "BtcDet", (96.11, None, 77.64, None, 54.45, None)),
    ("LEVEL_1", "M3DETR", (92.69, 92.22, 73.65, 72.94, 52.96, 51.8)),
    ("LEVEL_1", "Voxel-RCNN", (92.49, None, 74.09, None, 53.15, None)),
    ("LEVEL_1", "POP-RCNN-V", (92.74, 92.33, 77.05, 76.53, 57.4, 56.7)),
    ("LEVEL_1", "PV-RCNN", (92.96, None, 76.47, None, 55.96, None)),
    ("LEVEL_1", "POP-RCNN-PV", (92.95, 92.57, 77.72, 77.21, 57.98, 57.26)),
    ("LEVEL_2", "CT3D", (91.76, None, 68.93, None, 42.6, None)),
    ("LEVEL_2", "PDV", (92.41, 91.99, 69.36, 68.81, 42.16, 41.48)),
    ("LEVEL_2", "BtcDet", (95.99, None, 70.56, None, 43.87, None)),
    ("LEVEL_2", "M3DETR", (91.92, 91.45, 65.73, 65.1, 40.44, 39.52)),
    ("LEVEL_2", "Voxel-RCNN", (91.74, None, 67.89, None, 40.8, None)),
    ("LEVEL_2", "POP-RCNN-V", (91.54, 91.13, 70.78, 70.3, 44.96, 44.39)),
    ("LEVEL_2", "POP-RCNN-PV", (91.79, 91.41, 71.42, 70.94, 45.46, 44.87)),
)

RANGE_PEDESTRIAN: tuple[tuple[str, str, tuple[float | None, ...]], ...] = (
    ("LEVEL_1", "Part-A2", (81.87, None, 73.65, None, 62.34, None)),
    ("LEVEL_1", "PV-RCNN++ (1f)", (84.88, None, 79.65, None, 70.64, None)),
    ("LEVEL_1", "PDV", (80.32, 73.6, 72.97, 63.28, 61.69, 50.07)),
    ("LEVEL_1", "POP-RCNN-V", (85.3, 80.83, 79.75, 73.13, 71.77, 62.44)),
    ("LEVEL_1", "PV-RCNN", (83.33, None, 78.53, None, 69.36, None)),
    ("LEVEL_1", "POP-RCNN-PV", (86.22, 81.91, 80.5, 74.09, 72.68, 63.63)),
    ("LEVEL_2", "PDV", (75.26, 68.82, 65.78, 56.85, 47.46, 38.3)),
    ("LEVEL_2", "POP-RCNN-V", (80.73, 76.38, 72.56, 66.37, 57.46, 49.46)),
    ("LEVEL_2", "POP-RCNN-PV", (81.65, 77.51, 73.41, 67.38, 58.65, 50.88)),
)

RANGE_CYCLIST: tuple[tuple[str, str, tuple[float | None, ...]], ...] = (
    ("LEVEL_1", "Part-A2", (80.87, None, 62.57, None, 45.04, None)),
    ("LEVEL_1", "PV-RCNN++ (1f)", (83.65, None, 68.9, None, 51.41, None)),
    ("LEVEL_1", "PDV", (80.86, 79.83, 62.61, 61.45, 46.23, 44.12)),
    ("LEVEL_1", "POP-RCNN-V", (83.25, 82.23, 69.02, 68.21, 53.46, 52.11)),
    ("LEVEL_1", "PV-RCNN", (81.1, None, 65.65, None, 52.58, None)),
    ("LEVEL_1", "POP-RCNN-PV", (82.94, 81.84, 68.44, 67.2, 53.6, 52.16)),
    ("LEVEL_2", "PDV", (80.42, 79.4, 58.95, 57.87, 43.05, 41.09)),
    ("LEVEL_2", "POP-RCNN-V", (82.66, 81.64, 65.19, 64.05, 49.81, 48.55)),
    ("LEVEL_2", "POP-RCNN-PV", (82.36, 81.26, 64.73, 63.55, 49.55, 48.61)),
)

#: Table V, KITTI val, 3D AP R40: (group, method, (Car Easy, Mod., Hard, Cyclist Easy, Mod., Hard)).
KITTI_VAL: tuple[tuple[str, str, tuple[float | None, ...]], ...] = (
    ("RGB+LiDAR", "CLOCs", (89.49, 79.31, 77.36, 87.57, 67.92, 63.67)),
    ("RGB+LiDAR", "DVF", (93.07, 85.84, 83.13, None, None, None)),
    ("RGB+LiDAR", "CAT-Det", (90.12, 81.46, 79.15, 87.64, 72.82, 68.2)),
    ("RGB+LiDAR", "SFD†", (95.47, 88.56, 85.74, None, None, None)),
    ("LiDAR", "PointPillars", (87.75, 78.39, 75.18, 81.57, 62.94, 58.98)),
    ("LiDAR", "Part-A2", (89.47, 79.47, 78.54, 73.07, 88.31, 70.2)),
    ("LiDAR", "SA-SSD", (92.23, 84.3, 81.36, None, None, None)),
    ("LiDAR", "Voxel-RCNN", (92.38, 85.29, 82.86, None, None, None)),
    ("LiDAR", "PV-RCNN", (92.57, 84.83, 82.69, None, None, None)),
    ("LiDAR", "VoTr-TSD", (89.04, 84.04, 79.14, None, None, None)),
    ("LiDAR", "Pyramid-PV", (89.37, 84.38, 78.84, None, None, None)),
    ("LiDAR", "PDV", (92.56, 85.29, 83.05, 92.72, 74.23, 69.6)),
    ("LiDAR", "SASA", (88.76, 82.16, 77.16, None, None, None)),
    ("LiDAR", "SE-SSD", (92.13, 82.64, 82.4, None, None, None)),
    ("LiDAR", "BtcDet", (93.15, 86.28, 83.86, 91.45, 74.7, 70.08)),
    ("LiDAR", "SPG", (92.53, 85.31, 82.82, None, None, None)),
    ("POP-RCNN vs. baseline", "Voxel-RCNN", (92.38, 85.29, 82.86, None, None, None)),
    ("POP-RCNN vs. baseline", "POP-RCNN-V", (93.05, 85.92, 83.53, None, None, None)),
    ("POP-RCNN vs. baseline", "PV-RCNN", (92.57, 84.83, 82.69, 88.88, 71.95, 66.78)),
    ("POP-RCNN vs. baseline", "POP-RCNN-PV", (92.71, 85.49, 83.1, 94.56, 74.62, 70.07)),
)

#: Table VII, POP-RCNN-PV on 10 % WOD, Vehicle LEVEL_2 by range: (config, (0-30 mAP, mAPH, 30-50 ..., 50+ ...)).
ABLATION_RANGE: tuple[tuple[str, tuple[float, ...]], ...] = (
    ("1: PDV density confidence + POP-Pool (1718 MB)", (90.74, 90.31, 67.42, 67.01, 39.87, 39.03)),
    ("2: DADCS + RoI grid pyramid (2134 MB)", (90.40, 90.12, 68.23, 67.31, 40.10, 39.39)),
    ("Ours: DADCS + POP-Pool (1722 MB)", (90.60, 90.17, 68.86, 68.38, 42.14, 41.60)),
)

#: Table VIII, POP-RCNN-PV on 10 % WOD, LEVEL_2 mAPH: (config, (Vehicle, Pedestrian, Cyclist)).
ABLATION_COMPONENTS: tuple[tuple[str, tuple[float, ...]], ...] = (
    ("3: baseline", (66.53, 61.71, 66.79)),
    ("4: + POP-Pool", (66.33, 61.95, 66.83)),
    ("5: + POP-Pool + POP-Fuse", (67.39, 62.75, 67.43)),
    ("Ours: + POP-Pool + POP-Fuse + DADCS", (67.74, 63.62, 67.93)),
)

#: Table IX, POP-Fuse depth / internal channels on 10 % WOD, LEVEL_2 mAPH: (name, depth, C_i, (Veh, Ped, Cyc)).
ABLATION_FUSE: tuple[tuple[str, int, int, tuple[float, ...]], ...] = (
    ("POP-Fuse-9", 9, 400, (66.59, 62.02, 67.27)),
    ("POP-Fuse-11", 11, 320, (67.22, 62.35, 67.81)),
    ("POP-Fuse-14", 14, 256, (67.74, 63.62, 67.93)),
    ("POP-Fuse-16", 16, 216, (67.46, 63.68, 67.93)),
    ("POP-Fuse-20", 20, 160, (67.54, 63.13, 67.33)),
)

#: Table X, per KITTI val sample on one GTX 1080: method -> (inference ms, memory MB).
RUNTIME: dict[str, tuple[int, int]] = {
    "Voxel-RCNN": (72, 1334),
    "POP-RCNN-V": (142, 1583),
    "PV-RCNN": (191, 2293),
    "POP-RCNN-PV": (206, 1722),
}

_CATS = ("Car", "Pedestrian", "Cyclist")
_RANGES = ("0-30", "30-50", "50+")


def published_table() -> pd.DataFrame:
    """Tables I-V as tidy rows in the layout of ``metrics.csv`` plus ``table``, ``method``, ``group``, ``dataset``.

    ``metric`` is ``waymo_ap`` / ``waymo_aph`` (Tables I-IV) or ``kitti_3d_r40`` (Table V); ``value`` in percent;
    ``None`` entries of the paper are left out. Categories use the KITTI names (``Car`` = Waymo Vehicle).
    """
    rows = []
    wod = "Waymo Open Dataset val (published)"
    for method, group, vals in TABLE_I:
        for k, v in enumerate(vals):
            if v is None:
                continue
            cat, level, kind = _CATS[k // 4], ("LEVEL_1", "LEVEL_2")[(k // 2) % 2], ("waymo_ap", "waymo_aph")[k % 2]
            rows.append(("I", method, group, wod, kind, cat, level, "all", MATCH_IOU[cat], v))
    for table, cat, data in (
        ("II", "Car", RANGE_CAR),
        ("III", "Pedestrian", RANGE_PEDESTRIAN),
        ("IV", "Cyclist", RANGE_CYCLIST),
    ):
        for level, method, vals in data:
            for k, v in enumerate(vals):
                if v is not None:
                    kind = ("waymo_ap", "waymo_aph")[k % 2]
                    rows.append((table, method, "", wod, kind, cat, level, _RANGES[k // 2], MATCH_IOU[cat], v))
    for group, method, vals in KITTI_VAL:
        for k, v in enumerate(vals):
            if v is not None:
                cat = ("Car", "Cyclist")[k // 3]
                diff = ("Easy", "Moderate", "Hard")[k % 3]
                rows.append(
                    ("V", method, group, "KITTI val (published)", "kitti_3d_r40", cat, diff, "all", KITTI_IOU[cat], v)
                )
    cols = ["table", "method", "group", "dataset", "metric", "category", "difficulty", "range", "iou", "value"]
    return pd.DataFrame(rows, columns=cols)
