"""``--set FIELD=VALUE``: detector config fields set by dotted path through the strict loader."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from detector.cli import ArgumentParser, add_set_argument, parse
from detector.config import PRESETS, ConfigError, apply_overrides, preset
from workbench.evaluate import main as evaluate_main


def test_overrides_set_nested_fields_and_leave_the_rest() -> None:
    base = preset("voxel_rcnn_lite")
    cfg = apply_overrides(
        base,
        [
            "head.score_thresh=0.05",
            "pool.levels[1].radius=1.25",
            "data.fov_points_only=true",
            "rpn.nms_test.post_max=200",
            "rpn.anchors[0].size=[4.0, 1.7, 1.5]",
            "name=my_model",
        ],
    )
    assert cfg.head.score_thresh == 0.05 and isinstance(cfg.head.score_thresh, float)
    assert cfg.pool.levels[1].radius == 1.25 and cfg.pool.levels[0] == base.pool.levels[0]
    assert cfg.data.fov_points_only is True
    assert cfg.rpn.nms_test.post_max == 200 and cfg.rpn.nms_test.iou_thresh == base.rpn.nms_test.iou_thresh
    assert cfg.rpn.anchors[0].size == (4.0, 1.7, 1.5)
    assert cfg.name == "my_model"
    # everything not named is the preset's
    assert apply_overrides(base, []) == base
    assert cfg.backbone == base.backbone and cfg.fuse == base.fuse
    # the later of two settings of one field wins, as on a command line
    assert apply_overrides(base, ["head.score_thresh=0.1", "head.score_thresh=0.2"]).head.score_thresh == 0.2


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("head.score_thres=0.1", "unknown field 'score_thres'"),
        ("heda.score_thresh=0.1", "unknown field 'heda'"),
        ("head.score_thresh=abc", "head.score_thresh: expected a number"),
        ("head.score_thresh", "expected FIELD=VALUE"),
        ("=0.1", "expected FIELD=VALUE"),
        ("pool.levels[9].radius=1", "index 9 is out of range"),
        ("head.score_thresh.x=1", "head.score_thresh is a value"),
        ("head.nms=3", "head.nms: expected a mapping"),
        ("fuse.depth=0", "fuse.depth must be >= 1"),
        ("pool.mode=grid", "'grid' is not one of"),
        ('class_names=["Car"]', "rpn.anchors classes"),
        ("a-b=1", "'a-b' is not a field name"),
    ],
)
def test_bad_overrides_name_the_field(item: str, message: str) -> None:
    with pytest.raises(ConfigError) as e:
        apply_overrides(preset("pop_rcnn_v_lite"), [item])
    assert message in str(e.value)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_field_of_every_preset_can_be_set_to_its_own_value(name: str) -> None:
    cfg = preset(name)
    items = []

    def walk(node: object, path: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{path}.{k}" if path else k)
        elif isinstance(node, list) and node and isinstance(node[0], dict):
            for i, v in enumerate(node):
                walk(v, f"{path}[{i}]")
        else:
            items.append(f"{path}={json.dumps(node)}")

    walk(cfg.to_dict(), "")
    assert len(items) > 40
    assert apply_overrides(cfg, items) == cfg


def test_set_argument_is_repeatable() -> None:
    p = ArgumentParser(prog="x")
    add_set_argument(p)
    assert parse(p, []).overrides == []
    assert parse(p, ["--set", "head.score_thresh=0.05", "--set", "name=x"]).overrides == [
        "head.score_thresh=0.05",
        "name=x",
    ]


# ----------------------------------------------------------------------------------------------------------------------
# on the command line
# ----------------------------------------------------------------------------------------------------------------------

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "assets" / "kitti_sim"
MODEL = REPO / "assets" / "models" / "voxel_rcnn_lite.safetensors"


def _scores(out: Path) -> list[float]:
    lines = [ln.split() for p in sorted((out / "predictions").glob("*.txt")) for ln in p.read_text().splitlines()]
    return [float(f[15]) for f in lines]


def test_evaluate_set_lowers_the_score_threshold(tmp_path: Path) -> None:
    base = [*("--data", DATA, "--split", "val", "--checkpoint", MODEL), "--no-figures", "--quiet"]
    base = [str(a) for a in base]
    assert evaluate_main([*base, "--out", str(tmp_path / "default")]) == 0
    assert evaluate_main([*base, "--out", str(tmp_path / "low"), "--set", "head.score_thresh=0.05"]) == 0
    default, low = _scores(tmp_path / "default"), _scores(tmp_path / "low")
    assert default and min(default) >= 0.3  # the checkpoint's own threshold
    assert min(low) < 0.3 and len(low) > len(default)
    assert set(default) <= set(low)  # the same detections and more below the old threshold


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--set", "head.score_thres=0.05"], "unknown field 'score_thres'"),
        (["--set", "head.shared_fc=[64, 64]"], "the weights do not fit"),
        (["--set", "head.score_thresh=0.05", "--predictions", "PRED"], "--set changes the detector's config"),
    ],
    ids=["unknown-field", "changes-shape", "with-predictions"],
)
def test_evaluate_bad_set_exits_2_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    (tmp_path / "PRED").mkdir()
    extra = [str(tmp_path / "PRED") if a == "PRED" else a for a in extra]
    if "--predictions" not in extra:
        extra = ["--checkpoint", str(MODEL), *extra]
    out = tmp_path / "out"
    assert evaluate_main(["--data", str(DATA), "--out", str(out), "--quiet", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()
