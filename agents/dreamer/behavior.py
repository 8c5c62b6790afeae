"""Actor–critic learning in imagination (DreamerV3, 2023 paper).

- Imagination of ``horizon`` (15) steps from every posterior state of the batch.
- λ-returns (λ = 0.95, γ = 0.997 = 1 - 1/333) bootstrapped with the critic, discounted by
  the predicted continue probability.
- One critic per reward stream: two-hot (255 symlog bins) with a zero-initialised output,
  trained on the λ-return, regularised towards a slow EMA copy of itself (fraction 0.02
  per update, regulariser weight 1).
- Return normalisation per stream: scale = max(1, EMA(P95) - EMA(P5)) (decay 0.99).
- Actor: bounded Normal, trained by backpropagating the normalised returns through the
  dynamics (continuous actions), entropy bonus 3e-4; streams mix as
  Σ_k w_k · (R_k - sg(v_k)) / S_k / Σ_k w_k.

Departure, stated: the 2023 code leaves the baseline v_k un-stopped under the backprop
estimator; a baseline cannot change the optimum of the return, so we stop its gradient.
"""
from __future__ import annotations

import copy
from typing import Callable, Mapping

import torch
import torch.nn as nn
from torch.profiler import record_function

from .dists import BoundedNormal, TwoHot
from .nets import MLP, adam

__all__ = ["lambda_return", "ReturnNormalizer", "Actor", "Critic", "Behavior"]


def lambda_return(reward: torch.Tensor, value: torch.Tensor, disc: torch.Tensor,
                  lam: float) -> torch.Tensor:
    """λ-returns ``[H, N]``.

    ``reward[t]`` and ``disc[t]`` (γ · continue) belong to the transition t → t+1,
    ``value`` has H+1 entries. R_t = r_t + d_t ((1 - λ) v_{t+1} + λ R_{t+1}), R_H = v_H.
    """
    horizon = reward.shape[0]
    last = value[-1]
    out = []
    for t in reversed(range(horizon)):
        last = reward[t] + disc[t] * ((1.0 - lam) * value[t + 1] + lam * last)
        out.append(last)
    return torch.stack(out[::-1])


class ReturnNormalizer(nn.Module):
    """Return scale of DreamerV3: EMA of the 5th and 95th percentiles of the λ-returns.

    ``stats()`` gives (offset, scale) with scale = max(floor, EMA(P95) - EMA(P5)), floor 1:
    large returns are scaled down to a unit range, small ones are not scaled up (so noise
    in sparse-reward tasks is not amplified). The EMAs start at zero, as in DreamerV3.
    """

    def __init__(self, decay: float = 0.99, floor: float = 1.0, lo: float = 0.05,
                 hi: float = 0.95):
        super().__init__()
        self.decay, self.floor, self.q = decay, floor, (lo, hi)
        self.register_buffer("low", torch.zeros(()))
        self.register_buffer("high", torch.zeros(()))
        # the quantile levels live on the module's device (not in checkpoints): a tensor
        # built from a list at every update would be a host-to-device copy
        self.register_buffer("levels", torch.tensor(self.q), persistent=False)

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        flat = x.detach().flatten().to(torch.float32)
        q = torch.quantile(flat, self.levels.to(flat.dtype))
        self.low.mul_(self.decay).add_((1 - self.decay) * q[0])
        self.high.mul_(self.decay).add_((1 - self.decay) * q[1])

    def stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(offset, scale): normalised = (x - offset) / scale."""
        return self.low.clone(), torch.clamp(self.high - self.low, min=self.floor)


class Actor(nn.Module):
    def __init__(self, feat_dim: int, action_dim: int, units: int, layers: int,
                 min_std: float = 0.1, max_std: float = 1.0):
        super().__init__()
        self.net = MLP(feat_dim, 2 * action_dim, units, layers, outscale=1.0)
        self.min_std, self.max_std = min_std, max_std

    def forward(self, feat: torch.Tensor) -> BoundedNormal:
        mean, std = self.net(feat).chunk(2, -1)
        return BoundedNormal(mean, std, self.min_std, self.max_std)


class Critic(nn.Module):
    """Two-hot value head with a slow EMA copy (used as a regularisation target)."""

    def __init__(self, feat_dim: int, units: int, layers: int, bins: int):
        super().__init__()
        self.net = MLP(feat_dim, bins, units, layers, outscale=0.0)
        self.slow = copy.deepcopy(self.net)
        for p in self.slow.parameters():
            p.requires_grad_(False)

    def forward(self, feat: torch.Tensor) -> TwoHot:
        return TwoHot(self.net(feat))

    def value(self, feat: torch.Tensor) -> torch.Tensor:
        return self(feat).mean()

    @torch.no_grad()
    def slow_value(self, feat: torch.Tensor) -> torch.Tensor:
        return TwoHot(self.slow(feat)).mean()

    @torch.no_grad()
    def update_slow(self, fraction: float) -> None:
        for s, p in zip(self.slow.parameters(), self.net.parameters()):
            s.lerp_(p, fraction)


RewardFn = Callable[[dict], torch.Tensor]


class Behavior(nn.Module):
    """Actor plus one critic and one return normaliser per reward stream."""

    def __init__(self, feat_dim: int, action_dim: int, streams: list[str],
                 cfg: Mapping):
        super().__init__()
        self.cfg = dict(cfg)
        self.feat_dim, self.action_dim = feat_dim, action_dim
        self.generator: torch.Generator | None = None
        self.streams = list(streams)
        self.reset(self.streams)

    def reset(self, streams: list[str] | None = None) -> None:
        """(Re-)initialise the actor, the critics, the normalisers and their optimisers."""
        cfg = self.cfg
        self.actor = self.build_actor()
        self.critics = nn.ModuleDict({k: self.build_critic() for k in self.streams})
        self.retnorms = nn.ModuleDict({k: ReturnNormalizer(cfg["retnorm_decay"],
                                                           cfg["retnorm_floor"])
                                       for k in self.streams})
        self.actor_opt = adam(self.actor.parameters(), cfg["lr_actor_critic"], cfg["eps_ac"])
        critic_params = [p for c in self.critics.values() for p in c.net.parameters()]
        self.critic_opt = adam(critic_params, cfg["lr_actor_critic"], cfg["eps_ac"])

    def build_actor(self) -> nn.Module:
        """The policy network (a variant plugs its own)."""
        cfg = self.cfg
        return Actor(self.feat_dim, self.action_dim, cfg["units"], cfg["layers"],
                     cfg["actor_min_std"], cfg["actor_max_std"])

    def build_critic(self) -> "Critic":
        """One stream's critic (a variant plugs its own)."""
        cfg = self.cfg
        return Critic(self.feat_dim, cfg["units"], cfg["layers"], cfg["bins"])

    def act(self, feat: torch.Tensor, explore: bool) -> torch.Tensor:
        dist = self.actor(feat)
        return dist.sample(self.generator) if explore else dist.mode()

    def update(self, wm, start: dict, start_cont: torch.Tensor,
               rewards: Mapping[str, RewardFn], weights: Mapping[str, float],
               make_traj: Callable | None = None,
               actor_reg: Callable | None = None) -> dict[str, torch.Tensor]:
        """One actor and critic update from the (detached) start states ``[N, ...]``.

        ``rewards[k](traj) -> [H, N]`` for every stream k with ``weights[k] > 0``;
        ``actor_reg(traj) -> scalar`` (optional) is added to the actor loss (e.g. an
        action-smoothness penalty).
        """
        cfg = self.cfg
        gamma, lam = cfg["gamma"], cfg["lam"]
        active = [k for k in self.streams if weights.get(k, 0.0) > 0]
        if not active:
            return {}

        def policy(feat):
            dist = self.actor(feat)
            return dist.sample(self.generator), dist.entropy()

        with record_function("behavior/imagine"):
            traj = wm.imagine(policy, start, cfg["imag_horizon"])
        feat = traj["feat"]
        cont = wm.cont(feat)
        cont = torch.cat([start_cont.unsqueeze(0), cont[1:]], 0)
        disc = gamma * cont[1:]
        weight = (torch.cumprod(gamma * cont, 0) / gamma).detach()
        traj_obj = make_traj(traj) if make_traj is not None else traj
        total_w = sum(weights[k] for k in active)
        feat_sg = feat[:-1].detach()
        w = weight[:-1]
        adv = 0.0
        critic_loss = 0.0
        # metrics as device tensors (the agent converts them once, after the update)
        metrics: dict[str, torch.Tensor] = {}
        with record_function("behavior/returns"):
            for k in active:
                critic = self.critics[k]
                rew = rewards[k](traj_obj)
                # one critic forward serves both losses: the actor backpropagates through
                # the values into the trajectory; the critic loss below only reaches the
                # critic's parameters (backward(inputs=...)), so it equals the loss on a
                # stop-gradient trajectory without a second forward
                logits = critic.net(feat)
                value = TwoHot(logits).mean()
                ret = lambda_return(rew, value, disc, lam)
                self.retnorms[k].update(ret)
                _, scale = self.retnorms[k].stats()
                adv = adv + weights[k] / total_w * (ret - value[:-1].detach()) / scale
                dist = TwoHot(logits[:-1])
                loss = -dist.log_prob(ret.detach())
                loss = loss - cfg["slowreg"] * dist.log_prob(critic.slow_value(feat_sg))
                critic_loss = critic_loss + (loss * w).mean()
                # reported per unit of weight: the weights grow as the continue head
                # learns, which would make the raw weighted mean rise on its own
                metrics[f"{k}_critic_loss"] = (loss * w).detach().sum() / w.sum().clamp(min=1e-8)
                metrics[f"{k}_reward"] = rew.detach().mean()
                metrics[f"{k}_return"] = ret.detach().mean()
                metrics[f"{k}_scale"] = scale
        ent = traj["entropy"][:-1]
        actor_loss = -((adv + cfg["actent"] * ent) * w).mean()
        if actor_reg is not None:
            reg = actor_reg(traj_obj)
            if reg is not None:
                actor_loss = actor_loss + reg
                metrics["actor_reg"] = reg.detach()
        actor_params = list(self.actor.parameters())
        critic_params = [p for k in active for p in self.critics[k].net.parameters()]
        self.actor_opt.zero_grad(set_to_none=True)
        self.critic_opt.zero_grad(set_to_none=True)
        with record_function("behavior/backward"):
            # the critic's first: its backward (only to the critic's parameters) never
            # enters the imagined trajectory, so the trajectory's graph — a compiled
            # backward among it, which torch lets run only once (DreamSAC's V
            # derivative) — is backpropagated once, by the actor's, which keeps nothing
            critic_loss.backward(inputs=critic_params, retain_graph=True)
            actor_loss.backward(inputs=actor_params)
        metrics["actor_grad_norm"] = nn.utils.clip_grad_norm_(actor_params, cfg["grad_clip"])
        for k in active:   # each critic is clipped on its own
            norm = nn.utils.clip_grad_norm_(list(self.critics[k].net.parameters()), cfg["grad_clip"])
            metrics[f"{k}_critic_grad_norm"] = norm
        self.actor_opt.step()
        self.critic_opt.step()
        for k in active:
            self.critics[k].update_slow(cfg["slow_critic_fraction"])
        metrics["actor_loss"] = actor_loss.detach()
        # summed in float64, one stream after the other: the sum of the streams' floats
        total = metrics[f"{active[0]}_critic_loss"].double()
        for k in active[1:]:
            total = total + metrics[f"{k}_critic_loss"].double()
        metrics["critic_loss"] = total
        metrics["actor_entropy"] = ent.detach().mean()
        return metrics
