"""DreamSAC's actor and critic (§7.2.4) on the backbone's behaviour learner.

Both are MLPs of ``ac_layers`` × ``ac_units`` (paper: 4 × 256) with ELU. The actor is a
tanh-Gaussian: a = tanh(u), u ~ N(μ, σ), σ in [min_std, max_std]; its mode is tanh(μ).
Its entropy is H[N(μ, σ)] + Σ log(1 − tanh²(u)) at the last drawn sample (a one-sample
estimate of the change of variables; at μ before any sample), computed as
2(log 2 − u − softplus(−2u)): exact for every u, finite where tanh²(u) rounds to 1, and
with the restoring gradient −2·sign(u) of a saturated sample. (The former
log(1 − tanh²u + 1e-6) floored at −13.8 per dimension and passed no gradient once
|u| ≳ 7, so an actor that drifted into saturation stayed there: a bang-bang policy.)
The critic is the backbone's two-hot value head with a slow EMA copy. Everything else
(λ-returns, return normalisation per stream, the backprop estimator) is the backbone's
:class:`agents.dreamer.behavior.Behavior`.
"""
from __future__ import annotations

import copy
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from agents.dreamer.behavior import Critic

from .chunked import ChunkedBehavior

__all__ = ["elu_mlp", "log_one_minus_tanh_sq", "TanhNormal", "TanhActor", "EluCritic",
           "DreamSACBehavior"]


def elu_mlp(inp: int, out: int, units: int, layers: int, outscale: float = 1.0) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = inp
    for _ in range(layers):
        mods += [nn.Linear(d, units), nn.ELU()]
        d = units
    head = nn.Linear(d, out)
    if outscale == 0.0:
        nn.init.zeros_(head.weight)
    else:
        head.weight.data.mul_(outscale)
    nn.init.zeros_(head.bias)
    mods.append(head)
    return nn.Sequential(*mods)


def log_one_minus_tanh_sq(u: torch.Tensor) -> torch.Tensor:
    """log(1 − tanh²u) = log(4 e^{−2u} / (1 + e^{−2u})²), without the cancellation."""
    return 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))


class TanhNormal:
    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        self.loc, self.std = mean, std
        self._u = None

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        eps = torch.randn(self.loc.shape, generator=generator, dtype=self.loc.dtype,
                          device=self.loc.device)
        return self.sample_from(eps)

    def sample_from(self, eps: torch.Tensor) -> torch.Tensor:
        """The sample for standard-normal noise ``eps`` (drawn by the caller)."""
        self._u = self.loc + self.std * eps.to(self.loc.dtype)
        return torch.tanh(self._u)

    def mode(self) -> torch.Tensor:
        return torch.tanh(self.loc)

    def entropy(self) -> torch.Tensor:
        u = self.loc if self._u is None else self._u
        base = (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(self.std)).sum(-1)
        return base + log_one_minus_tanh_sq(u).sum(-1)


class TanhActor(nn.Module):
    def __init__(self, feat_dim: int, action_dim: int, units: int, layers: int,
                 min_std: float = 0.1, max_std: float = 1.0):
        super().__init__()
        self.net = elu_mlp(feat_dim, 2 * action_dim, units, layers)
        self.min_std, self.max_std = min_std, max_std

    def forward(self, feat: torch.Tensor) -> TanhNormal:
        mean, raw = self.net(feat).chunk(2, -1)
        std = (self.max_std - self.min_std) * torch.sigmoid(raw + 2.0) + self.min_std
        return TanhNormal(mean, std)


class EluCritic(Critic):
    def __init__(self, feat_dim: int, units: int, layers: int, bins: int):
        nn.Module.__init__(self)
        self.net = elu_mlp(feat_dim, bins, units, layers, outscale=0.0)
        self.slow = copy.deepcopy(self.net)
        for p in self.slow.parameters():
            p.requires_grad_(False)


class DreamSACBehavior(ChunkedBehavior):
    """The backbone's behaviour learner with §7.2.4's tanh-Gaussian actor and ELU critics,
    imagining in chunks of ``imag_chunk`` start states (:mod:`.chunked`)."""

    def build_actor(self) -> nn.Module:
        cfg = self.cfg
        return TanhActor(self.feat_dim, self.action_dim, cfg["ac_units"], cfg["ac_layers"],
                         cfg["actor_min_std"], cfg["actor_max_std"])

    def build_critic(self) -> Critic:
        cfg = self.cfg
        return EluCritic(self.feat_dim, cfg["ac_units"], cfg["ac_layers"], cfg["bins"])
