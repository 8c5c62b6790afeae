"""Distributions and transforms of the DreamerV3 backbone.

We follow the 2023 DreamerV3 paper (Hafner et al., arXiv:2301.04104 v1): symlog
predictions, two-hot discrete regression over 255 bins, categorical latents with 1 %
unimix and straight-through gradients, and a bounded Normal actor for continuous actions.

Every function here is pure torch and fp32; sampling takes an optional
``torch.Generator`` so an agent can own (and checkpoint) its randomness.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = [
    "symlog", "symexp", "TwoHot", "OneHotDist", "categorical_kl", "BoundedNormal",
    "Bernoulli", "mse_sum",
]


def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) * log(1 + |x|): compresses large magnitudes, identity-like near 0."""
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`symlog`: sign(x) * (exp(|x|) - 1)."""
    return torch.sign(x) * torch.expm1(torch.abs(x))


class TwoHot:
    """Two-hot categorical regression in symlog space (DreamerV3 reward and critic heads).

    A scalar y is encoded as weights on the two bins adjacent to symlog(y) so that the
    weighted bin average equals symlog(y) exactly; the loss is the cross-entropy of the
    head's softmax against that target, and the prediction is symexp of the expected bin.
    """

    def __init__(self, logits: torch.Tensor, low: float = -20.0, high: float = 20.0):
        self.logits = logits
        self.bins = torch.linspace(low, high, logits.shape[-1], device=logits.device,
                                   dtype=logits.dtype)

    @staticmethod
    def encode(y: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
        """Two-hot weights ``[..., K]`` of ``symlog(y)`` over ``bins`` (sum to 1)."""
        x = symlog(y).clamp(bins[0], bins[-1])
        k = bins.shape[0]
        # index of the bin just below x (the last bin maps to itself)
        below = torch.bucketize(x, bins, right=True) - 1
        below = below.clamp(0, k - 2)
        above = below + 1
        lo, hi = bins[below], bins[above]
        w_hi = ((x - lo) / (hi - lo)).clamp(0.0, 1.0)
        w_lo = 1.0 - w_hi
        target = torch.zeros(*x.shape, k, device=x.device, dtype=x.dtype)
        target.scatter_(-1, below.unsqueeze(-1), w_lo.unsqueeze(-1))
        target.scatter_add_(-1, above.unsqueeze(-1), w_hi.unsqueeze(-1))
        return target

    @staticmethod
    def decode(weights: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
        """symexp of the weighted bin average (inverse of :meth:`encode`)."""
        return symexp((weights * bins).sum(-1))

    def mean(self) -> torch.Tensor:
        return self.decode(torch.softmax(self.logits, -1), self.bins)

    def log_prob(self, y: torch.Tensor) -> torch.Tensor:
        target = self.encode(y.detach(), self.bins)
        return (target * torch.log_softmax(self.logits, -1)).sum(-1)


def _unimix_probs(logits: torch.Tensor, unimix: float) -> torch.Tensor:
    probs = torch.softmax(logits, -1)
    if unimix > 0:
        probs = (1.0 - unimix) * probs + unimix / logits.shape[-1]
    return probs


class OneHotDist:
    """Independent categoricals ``[..., S, C]`` with unimix and straight-through samples.

    ``unimix`` mixes 1 % of a uniform distribution into the softmax so no class has
    probability 0 (keeps the KL bounded). ``sample`` returns one-hot vectors whose
    gradient is the gradient of the probabilities (straight-through estimator).
    """

    def __init__(self, logits: torch.Tensor, unimix: float = 0.01):
        self.probs = _unimix_probs(logits, unimix)
        self.log_probs = torch.log(self.probs)

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        # inverse-CDF sampling: one uniform per categorical (torch.multinomial draws one
        # exponential per class and was 6 % of an update on CPU)
        probs = self.probs.detach()
        cdf = probs.cumsum(-1)
        u = torch.rand(probs.shape[:-1] + (1,), generator=generator, dtype=probs.dtype,
                       device=probs.device) * cdf[..., -1:]
        idx = (cdf <= u).sum(-1).clamp(max=probs.shape[-1] - 1)
        hard = F.one_hot(idx, probs.shape[-1]).to(probs.dtype)
        return hard + self.probs - probs

    def mode(self) -> torch.Tensor:
        idx = self.probs.argmax(-1)
        hard = F.one_hot(idx, self.probs.shape[-1]).to(self.probs.dtype)
        return hard + self.probs - self.probs.detach()

    def entropy(self) -> torch.Tensor:
        """Summed over the S latents."""
        return -(self.probs * self.log_probs).sum((-1, -2))


def categorical_kl(lhs_logits: torch.Tensor, rhs_logits: torch.Tensor,
                   unimix: float = 0.01) -> torch.Tensor:
    """KL[lhs || rhs] of unimixed categoricals ``[..., S, C]``, summed over the S latents."""
    p = _unimix_probs(lhs_logits, unimix)
    q = _unimix_probs(rhs_logits, unimix)
    return (p * (torch.log(p) - torch.log(q))).sum((-1, -2))


class BoundedNormal:
    """The DreamerV3 continuous actor: Normal(tanh(mean), std in [min_std, max_std]).

    Samples are reparameterised (the actor's gradient flows through the dynamics) and
    clipped to [-1, 1] with a straight-through gradient; ``mode`` is tanh(mean).
    """

    def __init__(self, mean: torch.Tensor, std_raw: torch.Tensor,
                 min_std: float = 0.1, max_std: float = 1.0):
        self.mean = torch.tanh(mean)
        self.std = (max_std - min_std) * torch.sigmoid(std_raw + 2.0) + min_std

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        eps = torch.randn(self.mean.shape, generator=generator, dtype=self.mean.dtype,
                          device=self.mean.device)
        x = self.mean + self.std * eps
        return x + (x.clamp(-1.0, 1.0) - x).detach()

    def mode(self) -> torch.Tensor:
        return self.mean

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        z = (x - self.mean) / self.std
        return (-0.5 * z * z - torch.log(self.std) - 0.5 * math.log(2 * math.pi)).sum(-1)

    def entropy(self) -> torch.Tensor:
        return (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(self.std)).sum(-1)


class Bernoulli:
    """Continue head: Bernoulli with logits; ``mean`` is the continue probability."""

    def __init__(self, logits: torch.Tensor):
        self.logits = logits

    def mean(self) -> torch.Tensor:
        return torch.sigmoid(self.logits)

    def mode(self) -> torch.Tensor:
        return (self.logits > 0).to(self.logits.dtype)

    def log_prob(self, y: torch.Tensor) -> torch.Tensor:
        return -F.binary_cross_entropy_with_logits(self.logits, y, reduction="none")


def mse_sum(pred: torch.Tensor, target: torch.Tensor, dims: int) -> torch.Tensor:
    """Squared error summed over the last ``dims`` dimensions (DreamerV3's MSE "dist")."""
    return ((pred - target) ** 2).sum(tuple(range(-dims, 0)))
