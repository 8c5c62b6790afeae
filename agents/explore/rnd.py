"""Random network distillation (Burda et al. 2019) on pixel observations.

r_RND(x) = mean_j (f̂(x)_j - f(x)_j)² for a fixed random CNN f and a trained predictor f̂,
on observations normalised per pixel by their running mean/std and clipped to ±5 (as in
RND). The reward is divided by its running standard deviation (DreamSAC supplementary
§6.4, Eq. 16), so its scale stays near 1 during training.

Imagined trajectories have latents, not pixels: ``update`` distils the normalised reward
of the replayed real observations into a two-hot latent head (on the world model's
stop-gradient posterior features), and ``reward`` reads that head on imagined features —
the same route the extrinsic reward takes through the world model's reward head.
"""
from __future__ import annotations

from typing import Any, Mapping

import torch
import torch.nn as nn

from agents.dreamer.dists import TwoHot
from agents.dreamer.nets import MLP, adam, init_weights
from agents.dreamer.streams import Imagined, ReplayContext, RewardStream

__all__ = ["RunningMeanStd", "RND"]


class RunningMeanStd(nn.Module):
    """Running mean and (population) variance of a stream of batches, exact merge (Chan).

    ``frozen`` (set by a caller that evaluates a reward twice, e.g. DreamSAC's chunked
    imagination) makes :meth:`update` a no-op."""

    frozen = False

    def __init__(self, shape: tuple[int, ...] = (), eps: float = 1e-8):
        super().__init__()
        self.eps = eps
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        # batch moments in the input's dtype over a contiguous [N, D] view (a float64 copy
        # of a 512-image batch cost 0.17 CPU-s); the running merge is in float64
        x = x.detach().reshape(-1, self.mean.numel())
        n = x.shape[0]
        if n == 0 or self.frozen:
            return
        b_mean32 = x.mean(0)
        b_var = ((x - b_mean32) ** 2).mean(0).to(torch.float64).reshape(self.mean.shape)
        b_mean = b_mean32.to(torch.float64).reshape(self.mean.shape)
        total = self.count + n
        delta = b_mean - self.mean
        m2 = self.var * self.count + b_var * n + delta ** 2 * self.count * n / total
        self.mean += delta * n / total
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    @property
    def std(self) -> torch.Tensor:
        return torch.sqrt(self.var + self.eps)


def _conv_net(depth: int, out: int, image_size: int, channels: int, extra: int) -> nn.Module:
    layers: list[nn.Module] = []
    cin, cout, res = channels, depth, image_size
    while res > 8:
        conv = nn.Conv2d(cin, cout, 4, 2, 1)
        init_weights(conv)
        layers += [conv, nn.LeakyReLU()]
        cin, cout, res = cout, cout * 2, res // 2
    layers.append(nn.Flatten())
    dim = cin * res * res
    for _ in range(extra):
        lin = nn.Linear(dim, 4 * out)
        init_weights(lin)
        layers += [lin, nn.ReLU()]
        dim = 4 * out
    head = nn.Linear(dim, out)
    init_weights(head)
    layers.append(head)
    return nn.Sequential(*layers)


class RND(RewardStream):
    name = "rnd"

    def __init__(self, image_shape: tuple[int, int, int], feat_dim: int,
                 cfg: Mapping[str, Any]):
        super().__init__()
        h, _, c = image_shape
        self.obs_clip = cfg["rnd_obs_clip"]
        self.target = _conv_net(cfg["rnd_depth"], cfg["rnd_dim"], h, c, extra=0)
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.predictor = _conv_net(cfg["rnd_depth"], cfg["rnd_dim"], h, c, extra=2)
        self.obs_rms = RunningMeanStd((h, h, c))        # per pixel, NHWC like the frames
        self.rew_rms = RunningMeanStd(())
        self.head = MLP(feat_dim, cfg["bins"], cfg["units"], cfg["layers"], outscale=0.0)
        self.opt = adam(list(self.predictor.parameters()) + list(self.head.parameters()),
                        cfg["rnd_lr"], 1e-8)
        self.clip = cfg["grad_clip"]

    def _normalise(self, image: torch.Tensor) -> torch.Tensor:
        """Per-pixel standardised NHWC frames → NCHW (channels-last) network input."""
        x = image.reshape(-1, *image.shape[-3:])
        mean = self.obs_rms.mean.to(x.dtype)
        std = self.obs_rms.std.to(x.dtype)
        x = ((x - mean) / std).clamp(-self.obs_clip, self.obs_clip)
        return x.permute(0, 3, 1, 2)

    def raw_reward(self, image: torch.Tensor) -> torch.Tensor:
        """Prediction error per observation (no normalisation of the reward)."""
        x = self._normalise(image)
        with torch.no_grad():
            target = self.target(x)
        err = ((self.predictor(x) - target) ** 2).mean(-1)
        return err.reshape(image.shape[:-3])

    def normalised_reward(self, image: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.raw_reward(image) / self.rew_rms.std.to(torch.float32)

    def update(self, ctx: ReplayContext) -> dict[str, float]:
        self.obs_rms.update(ctx.image.reshape(-1, *ctx.image.shape[-3:]))
        err = self.raw_reward(ctx.image)                 # [B, T], before this update
        pred_loss = err.mean()
        self.rew_rms.update(err.detach())
        target = err.detach() / self.rew_rms.std.to(err.dtype)
        head_loss = -TwoHot(self.head(ctx.feat)).log_prob(target).mean()
        loss = pred_loss + head_loss
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for g in self.opt.param_groups for p in g["params"]]
        nn.utils.clip_grad_norm_(params, self.clip)
        self.opt.step()
        return {"rnd_pred_loss": pred_loss.detach(), "rnd_head_loss": head_loss.detach(),
                "rnd_reward_real": target.mean(), "rnd_reward_std": self.rew_rms.std}

    def reward(self, traj: Imagined) -> torch.Tensor:
        return TwoHot(self.head(traj.feat[1:])).mean()
