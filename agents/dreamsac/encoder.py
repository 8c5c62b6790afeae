"""Object-centric encoder q_phi (SAVi, supplementary §7.2.1), in plain torch.

- :class:`ResNetTrunk` — a ResNet-18 cut after its second stage: 7×7/2 stem, 3×3/2 max
  pool, ``stages`` × 2 basic blocks (the second stage strides 2). On a 64×64 image it gives
  an 8×8 feature map. BatchNorm is replaced by GroupNorm: batch statistics would make the
  action of one env depend on the others in the batch, and train/eval modes differ.
  Then sinusoidal 2-D position embeddings are added, and a LayerNorm + 2-layer MLP maps
  every location to the slot-attention input width (Slot Attention's encoder head).
  Output: flat ``[N, L·C]`` (L = locations), so the backbone's ``WorldModel.embed`` can
  reshape it over (B, T) like any embedding.
- :func:`sinusoidal_2d` — the fixed position embedding.
- :class:`SlotAttention` — Locatello et al. (2020): ``iters`` rounds of attention where the
  softmax runs over slots (slots compete for locations), a weighted mean over locations,
  a GRU update and a residual MLP. Equivariant to permutations of its slots: no slot index
  enters the computation.
- :class:`SlotPredictor` — SAVi's predictor (Kipf et al. 2022): one transformer encoder
  block over the slots (multi-head self-attention, 4 heads, then an MLP; residual with
  LayerNorm after each, as SAVi's), so a slot's prediction for the next frame can depend
  on the other slots (interactions), and stays permutation-equivariant.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["SlotPredictor", "BasicBlock", "ResNetTrunk", "sinusoidal_2d", "SlotAttention"]


def _gn(ch: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, ch), ch)


class BasicBlock(nn.Module):
    """ResNet basic block: two 3×3 convs with a projection shortcut when the shape changes."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.n1 = _gn(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.n2 = _gn(cout)
        self.short = None
        if stride != 1 or cin != cout:
            self.short = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _gn(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # in place where autograd allows it (GroupNorm's backward reads its input, not its
        # output): two fewer feature-map allocations per block
        y = F.relu_(self.n1(self.conv1(x)))
        y = self.n2(self.conv2(y))
        return F.relu_(y.add_(x if self.short is None else self.short(x)))


def sinusoidal_2d(h: int, w: int, dim: int) -> torch.Tensor:
    """``[h, w, dim]``: half the channels encode the row, half the column (sin/cos pairs)."""
    if dim % 4:
        raise ValueError("position embedding width must be a multiple of 4")
    quarter = dim // 4
    freq = torch.exp(-math.log(10000.0) * torch.arange(quarter, dtype=torch.float32) / quarter)
    ys = torch.arange(h, dtype=torch.float32)[:, None] * freq     # [h, quarter]
    xs = torch.arange(w, dtype=torch.float32)[:, None] * freq
    ey = torch.cat([ys.sin(), ys.cos()], -1)[:, None, :].expand(h, w, 2 * quarter)
    ex = torch.cat([xs.sin(), xs.cos()], -1)[None, :, :].expand(h, w, 2 * quarter)
    return torch.cat([ey, ex], -1)


class ResNetTrunk(nn.Module):
    """Pixels ``[N, H, W, 3]`` (obs/255 - 0.5) → location features, flat ``[N, L·out]``."""

    def __init__(self, width: int = 64, stages: int = 2, image_size: int = 64,
                 out: int = 128, channels: int = 3):
        super().__init__()
        # ResNet's stem is conv → norm → ReLU → max pool; the ReLU runs after the pool here:
        # max pooling commutes with a non-decreasing function, so the output is the same and
        # the gradient too (up to ties among pooled values), with the ReLU and its
        # backward on a map 4x smaller (the parameters' names are unchanged)
        self.stem = nn.Sequential(nn.Conv2d(channels, width, 7, 2, 3, bias=False), _gn(width),
                                  nn.MaxPool2d(3, 2, 1), nn.ReLU(inplace=True))
        blocks, cin = [], width
        for s in range(stages):
            cout = width * 2 ** s
            stride = 1 if s == 0 else 2
            blocks += [BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1)]
            cin = cout
        self.blocks = nn.Sequential(*blocks)
        self.res = image_size // 4 // 2 ** (stages - 1)
        self.channels = cin
        self.register_buffer("pos", sinusoidal_2d(self.res, self.res, cin).reshape(-1, cin),
                             persistent=False)
        self.head = nn.Sequential(nn.LayerNorm(cin), nn.Linear(cin, out), nn.ReLU(),
                                  nn.Linear(out, out))
        self.locations, self.loc_dim = self.res * self.res, out
        self.out_dim = self.locations * out

    def feature_map(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(self.stem(x.permute(0, 3, 1, 2)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.feature_map(x)                                    # [N, C, r, r]
        f = f.flatten(2).transpose(1, 2) + self.pos                # [N, L, C]
        return self.head(f).flatten(1)


class SlotAttention(nn.Module):
    """Slot Attention over location features ``[B, L, D_in]`` from initial slots ``[B, N, S]``."""

    def __init__(self, in_dim: int, slot_dim: int = 128, iters: int = 3, hidden: int = 256,
                 eps: float = 1e-8):
        super().__init__()
        self.iters, self.eps, self.slot_dim = iters, eps, slot_dim
        self.norm_in = nn.LayerNorm(in_dim)
        self.to_kv = nn.Linear(in_dim, 2 * slot_dim, bias=False)
        self.norm_slots = nn.LayerNorm(slot_dim)
        self.to_q = nn.Linear(slot_dim, slot_dim, bias=False)
        self.gru = nn.GRUCell(slot_dim, slot_dim)
        self.norm_mlp = nn.LayerNorm(slot_dim)
        self.mlp = nn.Sequential(nn.Linear(slot_dim, hidden), nn.ReLU(),
                                 nn.Linear(hidden, slot_dim))

    def keys_values(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """k, v of the inputs; computed once for all frames of a sequence (speed)."""
        k, v = self.to_kv(self.norm_in(inputs)).chunk(2, -1)
        return k * self.slot_dim ** -0.5, v

    def forward(self, inputs: torch.Tensor | None, slots: torch.Tensor,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (slots ``[B, N, S]``, attention ``[B, N, L]`` of the last round)."""
        k, v = kv if kv is not None else self.keys_values(inputs)
        b, n, s = slots.shape
        attn = None
        for _ in range(self.iters):
            prev = slots
            q = self.to_q(self.norm_slots(slots))
            logits = torch.einsum("bns,bls->bnl", q, k)
            attn = torch.softmax(logits, dim=1) + self.eps          # over slots
            weights = attn / attn.sum(-1, keepdim=True)             # mean over locations
            updates = torch.einsum("bnl,bls->bns", weights, v)
            slots = self.gru(updates.reshape(-1, s), prev.reshape(-1, s)).view(b, n, s)
            slots = slots + self.mlp(self.norm_mlp(slots))
        return slots, attn


class SlotPredictor(nn.Module):
    """SAVi's predictor: a post-LayerNorm transformer encoder block over slots ``[B, N, S]``,
    y = LN(x + MHSA(x)), out = LN(y + MLP(y))."""

    def __init__(self, slot_dim: int, heads: int = 4, hidden: int = 256):
        super().__init__()
        if slot_dim % heads:
            raise ValueError(f"slot_dim {slot_dim} is not divisible by {heads} heads")
        self.attn = nn.MultiheadAttention(slot_dim, heads, batch_first=True)
        self.norm_attn = nn.LayerNorm(slot_dim)
        self.mlp = nn.Sequential(nn.Linear(slot_dim, hidden), nn.ReLU(),
                                 nn.Linear(hidden, slot_dim))
        self.norm_mlp = nn.LayerNorm(slot_dim)

    def forward(self, slots: torch.Tensor) -> torch.Tensor:
        y = self.norm_attn(slots + self.attn(slots, slots, slots, need_weights=False)[0])
        return self.norm_mlp(y + self.mlp(y))
