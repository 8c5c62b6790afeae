"""Viewpoint-robust contrastive loss L_vr (supplementary §6.3, Eq. 15).

InfoNCE over a batch of K frames, each seen in two augmented views: 2K embeddings, the
positive of view i is the other view of the same frame, the negatives are the other
2(K − 1) views of the batch (no memory bank); cosine similarity over temperature τ
(0.07). The loss is the mean of ℓ_{i,j} over all 2K anchors.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["info_nce"]


def info_nce(z1: torch.Tensor, z2: torch.Tensor, tau: float = 0.07) -> torch.Tensor:
    """``z1, z2: [K, D]`` (row k of each is a view of frame k) → scalar loss."""
    if z1.shape != z2.shape or z1.dim() != 2:
        raise ValueError("info_nce needs two [K, D] tensors of the same shape")
    k = z1.shape[0]
    z = F.normalize(torch.cat([z1, z2], 0).float(), dim=-1)
    sim = z @ z.T / tau
    sim = sim.masked_fill(torch.eye(2 * k, dtype=torch.bool, device=z.device), float("-inf"))
    # made on the device: a CPU tensor moved there would be a host-to-device copy
    target = torch.cat([torch.arange(k, 2 * k, device=z.device),
                        torch.arange(0, k, device=z.device)])
    return F.cross_entropy(sim, target)
