"""The backbone's actor–critic update, with imagination in chunks of start states (memory).

DreamSAC's actor gradient runs back through the integrator (every step's ∂H is built
with ``create_graph``, so the backward is a chain of Hessian-vector products): at the
``paper`` preset the graph costs ~35 MiB per start state (bench/README.md, "Memory at the
paper preset"), 110 GiB for the 50 × 64 = 3 200 starts of a batch. ``imag_chunk`` = C
bounds that by C starts at a time, with the *same estimator*:

1. All of the update's action noise is drawn at once (``[H+1, N, A]``), so a start state
   sees the same noise whatever the chunking.
2. Without a graph, imagination from all N starts gives the rewards (the streams update
   their running statistics here, once, as in one pass), the λ-returns, the return
   normalisers' update (percentiles over all N × H returns) and the critic loss (its
   graph reaches only the critic's parameters).
3. Chunk by chunk, with the graph and the streams' statistics frozen, imagination is run
   again from C starts with their noise; the chunk's share of the actor loss (the loss is
   a mean over starts: the chunk's sum over N) is backpropagated and the actor's
   gradients accumulate.

The result is the one-pass update up to the order of floating-point sums (a test checks
parameters after an update to 1e-6). Cost: one more imagination forward without a graph
(≈ +25 % of the behaviour update's time on CPU, measured in bench/README.md); nothing of
fidelity. ``imag_chunk`` None (or ≥ N) is one pass, as the backbone's.

Requires an actor whose distribution offers ``sample_from(noise)`` (DreamSAC's
tanh-Gaussian) and an ``actor_reg`` that is a mean over start states.
"""
from __future__ import annotations

import contextlib
from typing import Callable, Iterator, Mapping

import torch
import torch.nn as nn
from torch.profiler import record_function

from agents.dreamer.behavior import Behavior, lambda_return
from agents.dreamer.dists import TwoHot
from agents.explore.rnd import RunningMeanStd

__all__ = ["ChunkedBehavior", "frozen_statistics"]


@contextlib.contextmanager
def frozen_statistics(fns) -> Iterator[None]:
    """Reward functions (bound methods of streams) keep their running statistics."""
    mods = {id(m): m for fn in fns for owner in [getattr(fn, "__self__", None)]
            if isinstance(owner, nn.Module)
            for m in owner.modules() if isinstance(m, RunningMeanStd)}
    for m in mods.values():
        m.frozen = True
    try:
        yield
    finally:
        for m in mods.values():
            m.frozen = False


class ChunkedBehavior(Behavior):
    """:class:`agents.dreamer.behavior.Behavior` with ``imag_chunk`` (module docstring)."""

    def update(self, wm, start: dict, start_cont: torch.Tensor,
               rewards: Mapping[str, Callable], weights: Mapping[str, float],
               make_traj: Callable | None = None,
               actor_reg: Callable | None = None) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        active = [k for k in self.streams if weights.get(k, 0.0) > 0]
        if not active:
            return {}
        n = start_cont.shape[0]
        chunk = int(cfg.get("imag_chunk") or n)
        horizon = cfg["imag_horizon"]
        noise = torch.randn((horizon + 1, n, self.action_dim), generator=self.generator,
                            dtype=start_cont.dtype, device=start_cont.device)
        actor_params = list(self.actor.parameters())
        critic_params = [p for k in active for p in self.critics[k].net.parameters()]
        self.actor_opt.zero_grad(set_to_none=True)
        self.critic_opt.zero_grad(set_to_none=True)
        metrics: dict[str, torch.Tensor] = {}
        if chunk >= n:
            scales = None
            actor_loss, ent = self._actor_pass(wm, start, start_cont, slice(0, n), noise,
                                               rewards, weights, active, make_traj,
                                               actor_reg, n, scales, metrics)
        else:
            with record_function("behavior/imagine_all_no_graph"), torch.no_grad():
                traj, feat, disc, w = self._rollout(wm, start, start_cont, slice(0, n), noise)
                traj_obj = make_traj(traj) if make_traj is not None else traj
                rets = {}
                for k in active:
                    rew = rewards[k](traj_obj)    # the streams' statistics update here
                    value = self.critics[k].value(feat)
                    rets[k] = lambda_return(rew, value, disc, cfg["lam"])
                    self.retnorms[k].update(rets[k])
                    metrics[f"{k}_reward"] = rew.mean()
                ent = traj["entropy"][:-1].mean()
            scales = {k: self.retnorms[k].stats()[1] for k in active}
            with record_function("behavior/critic"):
                critic_loss = self._critic_loss(feat, rets, w, active, metrics)
                critic_loss.backward(inputs=critic_params)
            del traj, traj_obj, feat, disc, w, rets
            actor_loss = torch.zeros((), device=start_cont.device)
            with frozen_statistics(rewards[k] for k in active):
                for lo in range(0, n, chunk):
                    part, _ = self._actor_pass(wm, start, start_cont, slice(lo, min(n, lo + chunk)),
                                               noise, rewards, weights, active, make_traj,
                                               actor_reg, n, scales, metrics)
                    actor_loss = actor_loss + part
        metrics["actor_grad_norm"] = nn.utils.clip_grad_norm_(actor_params, cfg["grad_clip"])
        for k in active:   # each critic is clipped on its own
            metrics[f"{k}_critic_grad_norm"] = nn.utils.clip_grad_norm_(
                list(self.critics[k].net.parameters()), cfg["grad_clip"])
        self.actor_opt.step()
        self.critic_opt.step()
        for k in active:
            self.critics[k].update_slow(cfg["slow_critic_fraction"])
        metrics["actor_loss"] = actor_loss
        total = metrics[f"{active[0]}_critic_loss"].double()
        for k in active[1:]:
            total = total + metrics[f"{k}_critic_loss"].double()
        metrics["critic_loss"] = total
        metrics["actor_entropy"] = ent
        for k in active:
            metrics[f"{k}_scale"] = self.retnorms[k].stats()[1]
        return metrics

    # -- pieces ------------------------------------------------------------------------
    def _rollout(self, wm, start: dict, start_cont: torch.Tensor, rows: slice,
                 noise: torch.Tensor):
        """Imagination from ``start[rows]`` with their noise: (traj, feat, disc, weight)."""
        gamma = self.cfg["gamma"]
        eps = noise[:, rows]
        step = iter(range(eps.shape[0]))

        def policy(feat):
            dist = self.actor(feat)
            return dist.sample_from(eps[next(step)]), dist.entropy()

        traj = wm.imagine(policy, {k: v[rows] for k, v in start.items()},
                          self.cfg["imag_horizon"])
        feat = traj["feat"]
        cont = torch.cat([start_cont[rows].unsqueeze(0), wm.cont(feat)[1:]], 0)
        weight = (torch.cumprod(gamma * cont, 0) / gamma).detach()
        return traj, feat, gamma * cont[1:], weight[:-1]

    def _critic_loss(self, feat: torch.Tensor, rets: dict, w: torch.Tensor, active: list,
                     metrics: dict, logits: dict | None = None) -> torch.Tensor:
        """Two-hot loss on the λ-returns plus the slow-critic regulariser, per stream
        (``logits``: the critics' outputs on ``feat`` when the caller has them)."""
        cfg = self.cfg
        feat_sg = feat[:-1].detach()
        total = 0.0
        for k in active:
            critic = self.critics[k]
            dist = TwoHot(critic.net(feat_sg) if logits is None else logits[k][:-1])
            loss = -dist.log_prob(rets[k].detach())
            loss = loss - cfg["slowreg"] * dist.log_prob(critic.slow_value(feat_sg))
            total = total + (loss * w).mean()
            metrics[f"{k}_critic_loss"] = (loss * w).detach().sum() / w.sum().clamp(min=1e-8)
            metrics[f"{k}_return"] = rets[k].detach().mean()
        return total

    def _actor_pass(self, wm, start, start_cont, rows: slice, noise, rewards, weights,
                    active, make_traj, actor_reg, n: int, scales: dict | None,
                    metrics: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Imagination with the graph from ``rows``; backward of their share of the actor
        loss (and, in one pass — ``scales`` None —, of the critic loss too)."""
        cfg = self.cfg
        with record_function("behavior/imagine"):
            traj, feat, disc, w = self._rollout(wm, start, start_cont, rows, noise)
        traj_obj = make_traj(traj) if make_traj is not None else traj
        total_w = sum(weights[k] for k in active)
        adv = 0.0
        rets, outs = {}, {}
        with record_function("behavior/returns"):
            for k in active:
                rew = rewards[k](traj_obj)
                # one critic forward: the actor backpropagates through the values into the
                # trajectory; the critic loss reaches only the critic (backward(inputs=))
                logits = self.critics[k].net(feat)
                value = TwoHot(logits).mean()
                ret = lambda_return(rew, value, disc, cfg["lam"])
                outs[k] = logits
                if scales is None:
                    self.retnorms[k].update(ret)
                    scale = self.retnorms[k].stats()[1]
                    metrics[f"{k}_reward"] = rew.detach().mean()
                    rets[k] = ret
                else:
                    scale = scales[k]
                adv = adv + weights[k] / total_w * (ret - value[:-1].detach()) / scale
        ent = traj["entropy"][:-1]
        share = (rows.stop - rows.start) / n
        # the loss is a mean over all n starts: this chunk contributes its sum / (H·n)
        actor_loss = -((adv + cfg["actent"] * ent) * w).mean() * share
        if actor_reg is not None:
            reg = actor_reg(traj_obj)
            if reg is not None:
                actor_loss = actor_loss + reg * share
                metrics["actor_reg"] = metrics.get("actor_reg", 0.0) + reg.detach() * share
        with record_function("behavior/backward"):
            if scales is None:
                critic_loss = self._critic_loss(feat, rets, w, active, metrics, outs)
                # the critic's first, as the backbone's (agents/dreamer/behavior.py)
                critic_loss.backward(inputs=[p for k in active
                                             for p in self.critics[k].net.parameters()],
                                     retain_graph=True)
                actor_loss.backward(inputs=list(self.actor.parameters()))
            else:
                actor_loss.backward(inputs=list(self.actor.parameters()))
        return actor_loss.detach(), ent.detach().mean()
