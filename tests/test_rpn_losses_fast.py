"""The RPN losses computed on the positive anchors only, with the focal loss's bool-target path, against the previous
implementation (kept verbatim below): the same values and gradients, in float64 to 1e-12 (issue 21)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor

from detector.losses import sigmoid_focal_loss, smooth_l1
from detector.rpn_targets import _sin_difference, rpn_losses


def _previous_focal(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    p = torch.sigmoid(logits)
    alpha_t = targets * alpha + (1 - targets) * (1 - alpha)
    pt = targets * (1 - p) + (1 - targets) * p  # 1 - p_t
    bce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    return alpha_t * pt.pow(gamma) * bce


def _previous_rpn_losses(cls_preds, box_preds, dir_preds, labels, box_targets, dir_targets, *, num_classes,
                         cls_weight=1.0, loc_weight=2.0, dir_weight=0.2):  # fmt: skip
    b = cls_preds.shape[0]
    positives = labels > 0
    negatives = labels == 0
    pos_norm = positives.sum(dim=1, keepdim=True).float().clamp_min(1.0)
    cls_w = (negatives.float() + positives.float()) / pos_norm
    reg_w = positives.float() / pos_norm
    one_hot = F.one_hot(labels.clamp_min(0), num_classes + 1)[..., 1:].to(cls_preds.dtype)
    cls = (_previous_focal(cls_preds, one_hot) * cls_w[..., None]).sum() / b
    p, t = _sin_difference(box_preds, box_targets)
    loc = (smooth_l1(p - t, 1.0 / 9.0).sum(dim=-1) * reg_w).sum() / b
    ce = F.cross_entropy(dir_preds.reshape(-1, dir_preds.shape[-1]), dir_targets.reshape(-1), reduction="none")
    direction = (ce.view_as(reg_w) * reg_w).sum() / b
    return {"rpn_cls": cls * cls_weight, "rpn_loc": loc * loc_weight, "rpn_dir": direction * dir_weight}


def _inputs(seed: int, b: int, n: int, k: int, positives: float) -> tuple[Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    cls = (3 * torch.randn(b, n, k, generator=g, dtype=torch.float64)).requires_grad_()
    box = torch.randn(b, n, 7, generator=g, dtype=torch.float64).requires_grad_()
    dirs = torch.randn(b, n, 2, generator=g, dtype=torch.float64).requires_grad_()
    u = torch.rand(b, n, generator=g)
    labels = torch.where(u < positives, torch.randint(1, k + 1, (b, n), generator=g), 0)
    labels = torch.where((u > 0.9) & (u < 0.95), -1, labels)  # ignored anchors
    targets = torch.randn(b, n, 7, generator=g, dtype=torch.float64)
    return cls, box, dirs, labels, targets, torch.randint(0, 2, (b, n), generator=g)


@pytest.mark.parametrize(("seed", "positives"), [(0, 0.01), (1, 0.2), (2, 0.0)], ids=["1%", "20%", "none"])
def test_rpn_losses_equal_the_previous_implementation(seed: int, positives: float) -> None:
    cls, box, dirs, labels, targets, dir_t = _inputs(seed, b=2, n=3000, k=3, positives=positives)
    if positives == 0.0:
        labels[0, :5] = 2  # one frame with positives, one without (its loc/dir terms are 0)
    new = rpn_losses(cls, box, dirs, labels, targets, dir_t, num_classes=3)
    grads_new = torch.autograd.grad(sum(new.values()), (cls, box, dirs))
    old = _previous_rpn_losses(cls, box, dirs, labels, targets, dir_t, num_classes=3)
    grads_old = torch.autograd.grad(sum(old.values()), (cls, box, dirs))
    for key in old:
        torch.testing.assert_close(new[key], old[key], rtol=1e-12, atol=1e-12)
    for gn, go in zip(grads_new, grads_old, strict=True):
        torch.testing.assert_close(gn, go, rtol=1e-12, atol=1e-12)
    assert old["rpn_loc"].item() > 0


def test_focal_loss_bool_targets_equal_float_targets() -> None:
    g = torch.Generator().manual_seed(3)
    x = (10 * torch.randn(500, 4, generator=g, dtype=torch.float64)).requires_grad_()
    t = torch.rand(500, 4, generator=g) < 0.3
    for alpha, gamma in ((0.25, 2.0), (0.5, 1.5)):
        fast = sigmoid_focal_loss(x, t, alpha, gamma)
        ref = _previous_focal(x, t.double(), alpha, gamma)
        # 1e-9: at |x| near 30 the previous 1 - sigmoid(x) cancels (relative error ~1e-10); sigmoid(-x) does not
        torch.testing.assert_close(fast, ref, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(torch.autograd.grad(fast.sum(), x)[0], torch.autograd.grad(ref.sum(), x)[0])
    torch.testing.assert_close(sigmoid_focal_loss(x, t.double()), _previous_focal(x, t.double()))  # float path kept
