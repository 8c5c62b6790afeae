"""Viewpoint augmentations of §6.3, batched on tensors with kornia.

In order: random resized crop (scale 0.8–1.0, ratio 0.75–1.33), random perspective
(distortion 0.5, p 0.5), colour jitter (0.4, 0.4, 0.4, 0.1, p 0.8), Gaussian blur
(σ 0.1–2.0, p 0.5; kernel ≈ 10 % of the image side, odd: 7 at 64 px — the paper's 23 is
10 % of a ~224 px image). Spatial and chromatic only: every frame is transformed on its
own, nothing touches time.

Seeded: kornia draws from torch's global generator, so :meth:`ViewAugment.__call__` takes
a seed (or a ``torch.Generator``, on any device, to draw one from) and runs kornia inside
``torch.random.fork_rng`` — the global generator is left untouched and the same seed gives
the same views. Pass a seed drawn on the host inside an update: drawing it from a CUDA
generator is a device-to-host copy.
"""
from __future__ import annotations

import kornia.augmentation as K
import torch
import torch.nn as nn

__all__ = ["blur_kernel", "ViewAugment"]


def blur_kernel(size: int) -> int:
    k = max(3, int(round(0.1 * size)))
    return k if k % 2 else k + 1


class ViewAugment(nn.Module):
    """Images ``[N, H, W, C]`` in the model's scale (obs/255 - 0.5) → augmented, same shape."""

    def __init__(self, size: int = 64):
        super().__init__()
        k = blur_kernel(size)
        self.pipe = K.AugmentationSequential(
            K.RandomResizedCrop((size, size), scale=(0.8, 1.0), ratio=(0.75, 1.33), p=1.0),
            K.RandomPerspective(0.5, p=0.5),
            K.ColorJitter(0.4, 0.4, 0.4, 0.1, p=0.8),
            K.RandomGaussianBlur((k, k), (0.1, 2.0), p=0.5),
        )

    def forward(self, images: torch.Tensor, generator: torch.Generator | int | None = None
                ) -> torch.Tensor:
        if isinstance(generator, int):
            seed = generator
        else:
            device = generator.device if generator is not None else images.device
            seed = int(torch.randint(0, 2 ** 31 - 1, (1,), generator=generator, device=device))
        x = (images.float() + 0.5).clamp(0.0, 1.0).permute(0, 3, 1, 2)
        devices = [images.device] if images.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(seed)
            y = self.pipe(x)
        return (y.permute(0, 2, 3, 1) - 0.5).to(images.dtype).contiguous()
