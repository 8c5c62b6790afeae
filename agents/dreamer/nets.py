"""Network pieces of the DreamerV3 backbone: LayerNorm + SiLU everywhere (2023 paper).

- :class:`MLP` — ``layers`` × (Linear → LayerNorm → SiLU), then an optional output layer.
- :class:`ConvEncoder` — 64×64×3 pixels → a flat embedding (stride-2 4×4 convs, channel
  LayerNorm + SiLU, down to 4×4).
- :class:`ConvDecoder` — features → 64×64×3 image mean (mirror of the encoder with
  transposed convolutions; the last layer has no norm/activation).

Weights use a truncated normal with fan-average scaling (DreamerV3's ``winit: normal,
fan: avg``); output layers take an ``outscale`` (0 → zero-initialised, as the reward and
critic heads require).
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn

__all__ = ["init_weights", "MLP", "ConvEncoder", "ConvDecoder", "ChannelNorm", "adam"]


def adam(params, lr: float, eps: float) -> torch.optim.Adam:
    """Adam (no weight decay) with the fused kernel: ~4x faster steps than the default
    multi-tensor path on this CPU (measured: 11 ms vs 45 ms for 6 M parameters)."""
    params = list(params)
    return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)


def init_weights(module: nn.Module, scale: float = 1.0) -> None:
    """Truncated-normal fan-avg init of ``module``'s weight (``scale`` 0 → zeros)."""
    w = module.weight
    if scale == 0.0:
        nn.init.zeros_(w)
    else:
        if isinstance(module, nn.Linear):
            fan_in, fan_out = w.shape[1], w.shape[0]
        else:  # conv / transposed conv: receptive field times channels
            # fan-avg is symmetric in in/out, so conv and transposed conv agree
            receptive = w[0, 0].numel()
            fan_in, fan_out = w.shape[1] * receptive, w.shape[0] * receptive
        std = scale * math.sqrt(1.0 / ((fan_in + fan_out) / 2.0)) / 0.87962566103423978
        nn.init.trunc_normal_(w, std=std, a=-2 * std, b=2 * std)
    if getattr(module, "bias", None) is not None:
        nn.init.zeros_(module.bias)


class ChannelNorm(nn.Module):
    """LayerNorm over the channel axis of an NCHW tensor (per pixel, as in DreamerV3)."""

    def __init__(self, channels: int, eps: float = 1e-3):
        super().__init__()
        self.norm = nn.LayerNorm(channels, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class MLP(nn.Module):
    """``layers`` hidden blocks of Linear → LayerNorm → SiLU, then a Linear to ``out``."""

    def __init__(self, inp: int, out: int | None, units: int, layers: int,
                 outscale: float = 1.0):
        super().__init__()
        blocks: list[nn.Module] = []
        dim = inp
        for _ in range(layers):
            lin = nn.Linear(dim, units, bias=False)
            init_weights(lin)
            blocks += [lin, nn.LayerNorm(units, eps=1e-3), nn.SiLU()]
            dim = units
        self.trunk = nn.Sequential(*blocks)
        self.out_dim = dim if out is None else out
        self.head = None
        if out is not None:
            self.head = nn.Linear(dim, out)
            init_weights(self.head, outscale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.trunk(x)
        return x if self.head is None else self.head(x)


class ConvEncoder(nn.Module):
    """Pixels ``[N, H, W, 3]`` (float, already centred: obs/255 - 0.5) → ``[N, E]``."""

    def __init__(self, depth: int = 32, image_size: int = 64, min_res: int = 4,
                 channels: int = 3):
        super().__init__()
        stages = int(round(math.log2(image_size / min_res)))
        layers: list[nn.Module] = []
        cin, cout = channels, depth
        for _ in range(stages):
            conv = nn.Conv2d(cin, cout, 4, 2, 1, bias=False)
            init_weights(conv)
            layers += [conv, ChannelNorm(cout), nn.SiLU()]
            cin, cout = cout, cout * 2
        self.net = nn.Sequential(*layers)
        self.out_channels = cin
        self.out_dim = cin * min_res * min_res

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # NHWC input viewed as NCHW is a channels-last tensor: no copy, and the convs and
        # channel LayerNorms keep that layout
        x = x.permute(0, 3, 1, 2)
        return self.net(x).flatten(1)


class ConvDecoder(nn.Module):
    """Features ``[N, F]`` → image mean ``[N, H, W, 3]`` in the encoder's centred scale."""

    def __init__(self, feat_dim: int, depth: int = 32, image_size: int = 64,
                 min_res: int = 4, channels: int = 3):
        super().__init__()
        stages = int(round(math.log2(image_size / min_res)))
        self.min_res = min_res
        self.top = depth * 2 ** (stages - 1)
        self.inp = nn.Linear(feat_dim, self.top * min_res * min_res)
        init_weights(self.inp)
        layers: list[nn.Module] = []
        cin = self.top
        for i in range(stages):
            last = i == stages - 1
            cout = channels if last else cin // 2
            deconv = nn.ConvTranspose2d(cin, cout, 4, 2, 1, bias=last)
            init_weights(deconv)
            layers.append(deconv)
            if not last:
                layers += [ChannelNorm(cout), nn.SiLU()]
            cin = cout
        self.net = nn.Sequential(*layers)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        x = self.inp(feat).reshape(-1, self.top, self.min_res, self.min_res)
        # channels-last end to end: the channel LayerNorms and the NHWC output need no
        # copies (an NCHW stack cost a full image copy per call on CPU)
        x = x.contiguous(memory_format=torch.channels_last)
        return self.net(x).permute(0, 2, 3, 1)
