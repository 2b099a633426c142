"""benchmarks/heading_probe.py: the RPN direction error at positive anchors, checked against the model's own forward."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
SIM = REPO / "assets" / "kitti_sim"
sys.path.insert(0, str(REPO / "benchmarks"))
import heading_probe  # noqa: E402 - a benchmark script, imported from its folder

from detector.rpn_targets import assign_anchor_targets  # noqa: E402
from detector.train.data import TrainDataset, collate  # noqa: E402


def test_the_error_is_that_of_the_models_own_direction_logits() -> None:
    model = heading_probe.open_model(str(heading_probe.DEMO_MODELS["voxel_rcnn_lite"]), warn_prefix="").eval()
    ds = TrainDataset(SIM, "train", model.cfg, None)
    pos = heading_probe.positives(model, ds, 1)
    w, b = heading_probe.head_weights(model)
    got = heading_probe.wrong(w, b, pos, model.cfg.class_names)
    # oracle: the full forward's direction map, read at the positive anchors of independently assigned targets
    batch, gt = collate([ds[0]])
    with torch.no_grad():
        dirs = model(batch, trace=True).trace.proposals.dir_preds[0]  # type: ignore[union-attr]
    h, w_, _ = dirs.shape
    a = model.rpn.head.num_anchors
    t = assign_anchor_targets(model.rpn.anchors.view(h, w_, a, 7), gt.boxes[0], gt.labels[0], model.cfg.rpn)
    labels, target = t.labels.reshape(h, w_, a), t.dir_targets.reshape(h, w_, a)
    bad = dirs.reshape(h, w_, a, -1).argmax(-1) != target
    for k, name in enumerate(model.cfg.class_names, start=1):
        m = labels == k
        assert got[name]["anchors"] == int(m.sum())
        if m.any():
            assert abs(got[name]["wrong_pct"] - 100.0 * float(bad[m].float().mean())) < 1e-9
    assert sum(v["anchors"] for v in got.values()) > 0  # the frame has positives at all


def test_the_refit_finds_a_direction_the_features_carry() -> None:
    g = torch.Generator().manual_seed(0)
    p, c, a = 400, 6, 4
    feats = torch.randn(p, c, generator=g)
    feats[:, 0] = torch.sign(feats[:, 0]) * (1 + feats[:, 0].abs())  # a margin on feature 0
    direction = (feats[:, 0] > 0).long()
    pos = heading_probe.Positives(feats, torch.randint(0, a, (p,), generator=g), direction, 1 + direction % 2)
    w = torch.zeros(a, 2, c)
    w[:, 0, 0], w[:, 1, 0] = 1.0, -1.0  # every bin backwards
    before = heading_probe.wrong(w, torch.zeros(a, 2), pos, ("A", "B"))
    assert before["A"]["wrong_pct"] == 100.0 and before["B"]["wrong_pct"] == 100.0
    rw, rb = heading_probe.refit(w, torch.zeros(a, 2), pos, lr=0.01)
    after = heading_probe.wrong(rw, rb, pos, ("A", "B"))
    assert after["A"]["wrong_pct"] == 0.0 and after["B"]["wrong_pct"] == 0.0
    # a direction the features do not carry stays at chance: labels independent of the features
    noise = heading_probe.Positives(feats, pos.anchor, torch.randint(0, 2, (p,), generator=g), pos.label)
    held = heading_probe.Positives(feats.flip(0), pos.anchor.flip(0), torch.randint(0, 2, (p,), generator=g), pos.label)
    nw, nb = heading_probe.refit(torch.zeros(a, 2, c), torch.zeros(a, 2), noise)
    chance = heading_probe.wrong(nw, nb, held, ("A", "B"))
    assert all(25.0 < v["wrong_pct"] < 75.0 for v in chance.values())


def test_cli_writes_both_heads_and_refuses_bad_input(tmp_path: Path) -> None:
    out = tmp_path / "probe.json"
    cmd = [sys.executable, "benchmarks/heading_probe.py", "--data", str(SIM), "--split", "train", "--frames", "1"]
    cmd += ["--models", "pop_rcnn_v_lite", "--probe-data", str(SIM), "--probe-frames", "1", "--out", str(out)]
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-400:]
    res = json.loads(out.read_text())["pop_rcnn_v_lite"]
    assert res["frames"] == 1 and set(res) >= {"model head", "refit head", "refit head, on its own frames"}
    assert res["model head"]["Car"]["anchors"] == res["refit head"]["Car"]["anchors"] > 0
    assert "direction bin wrong at positive anchors: Car" in r.stdout
    for bad, words in (
        (["--data", str(SIM), "--split", "nosuch"], "no split 'nosuch'"),
        (["--data", str(tmp_path)], "no split 'val'"),
        (["--data", str(SIM), "--frames", "0"], "must be ≥ 1"),
    ):
        r = subprocess.run([*cmd[:2], *bad], cwd=REPO, capture_output=True, text=True)
        assert r.returncode == 2 and words in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
