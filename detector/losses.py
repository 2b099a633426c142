"""Elementwise loss primitives shared by both heads (`../shared/reference/DETECTOR.md` §1.7, §1.12; paper §III-D).

The paper's L_cls and L_reg (eq. 10-11) are built from these: smooth-L1 for every regression term of the RPN
(:mod:`detector.rpn_targets`) and of the refinement head (:mod:`detector.roi_targets`), and the sigmoid focal loss of
the RPN classification.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["sigmoid_focal_loss", "smooth_l1"]


def smooth_l1(x: Tensor, beta: float) -> Tensor:
    """Elementwise ``0.5 x² / β`` for ``|x| < β`` else ``|x| − 0.5 β`` (β = 0: plain L1)."""
    ax = x.abs()
    if beta < 1e-5:
        return ax
    return torch.where(ax < beta, 0.5 * ax * ax / beta, ax - 0.5 * beta)


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Elementwise focal loss: BCE-with-logits × α_t × (1 − p_t)^γ.

    ``targets`` of dtype bool (hard labels, the RPN's one-hot) take a shorter path with the same values: with
    ``z = −x`` for a positive and ``x`` for a negative, ``1 − p_t = sigmoid(z)`` and the BCE is ``softplus(z)``, so the
    loss is ``α_t · sigmoid(z)^γ · softplus(z)`` (five elementwise passes over the (B, anchors, classes) tensor instead
    of eleven).
    """
    if targets.dtype == torch.bool:
        z = torch.where(targets, -logits, logits)
        alpha_t = torch.where(targets, alpha, 1.0 - alpha).to(logits.dtype)
        return alpha_t * torch.sigmoid(z).pow(gamma) * F.softplus(z)
    p = torch.sigmoid(logits)
    alpha_t = targets * alpha + (1 - targets) * (1 - alpha)
    pt = targets * (1 - p) + (1 - targets) * p  # 1 - p_t
    bce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    return alpha_t * pt.pow(gamma) * bce
