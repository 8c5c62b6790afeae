"""Plan2Explore (Sekar et al. 2020) on the backbone's latents.

An ensemble of K one-step models predicts the next stochastic state z_{t+1} (the
posterior sample, flattened) from (h_t, z_t, a_t). The intrinsic reward of an imagined
transition is the ensemble's disagreement: the variance over members of their
predictions, averaged over the output dimensions (as in the Plan2Explore paper) — zero
when the members agree, and smooth there (a standard deviation has an infinite gradient at
zero spread).

The ensemble is one :class:`BatchedMLP`: the members' weights are stacked ``[K, in, out]``
and every layer is one batched matmul, so K members cost one (larger) kernel call per
layer instead of K Python-level forward passes.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import torch
import torch.nn as nn
import torch.nn.functional as F

from agents.dreamer.nets import adam
from agents.dreamer.streams import Imagined, ReplayContext, RewardStream

__all__ = ["BatchedMLP", "Plan2Explore"]


class BatchedMLP(nn.Module):
    """K independent MLPs (Linear → LayerNorm → SiLU blocks, then Linear), evaluated at once.

    ``forward(x)``: ``x`` ``[N, in]`` (shared input) or ``[K, N, in]`` → ``[K, N, out]``.
    """

    def __init__(self, members: int, inp: int, out: int, units: int, layers: int):
        super().__init__()
        self.members = members
        dims = [inp] + [units] * layers + [out]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.norm_w = nn.ParameterList()
        self.norm_b = nn.ParameterList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            std = math.sqrt(1.0 / ((a + b) / 2.0)) / 0.87962566103423978
            w = torch.empty(members, a, b)
            nn.init.trunc_normal_(w, std=std, a=-2 * std, b=2 * std)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(members, 1, b)))
            if i < len(dims) - 2:
                self.norm_w.append(nn.Parameter(torch.ones(members, 1, b)))
                self.norm_b.append(nn.Parameter(torch.zeros(members, 1, b)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n_layers = len(self.weights)
        for i in range(n_layers):
            w, b = self.weights[i], self.biases[i]
            if x.dim() == 2:    # shared input: [N, in] @ [K, in, out] broadcasts to [K, N, out]
                x = torch.matmul(x, w) + b
            else:
                x = torch.baddbmm(b, x, w)
            if i < n_layers - 1:
                x = F.layer_norm(x, x.shape[-1:], eps=1e-3) * self.norm_w[i] + self.norm_b[i]
                x = F.silu(x)
        return x


class Plan2Explore(RewardStream):
    name = "p2e"

    def __init__(self, deter_dim: int, stoch_dim: int, action_dim: int,
                 cfg: Mapping[str, Any]):
        super().__init__()
        self.ensemble = BatchedMLP(cfg["p2e_members"], deter_dim + stoch_dim + action_dim,
                                   stoch_dim, cfg["p2e_units"], cfg["p2e_layers"])
        self.scale, self.clip = cfg["p2e_scale"], cfg["grad_clip"]
        self.opt = adam(self.parameters(), cfg["p2e_lr"], 1e-8)

    def _inputs(self, dynamics: nn.Module, state: dict, action: torch.Tensor) -> torch.Tensor:
        return torch.cat([dynamics.deter(state), dynamics.stoch(state), action], -1)

    def disagreement(self, inputs: torch.Tensor) -> torch.Tensor:
        """Variance over members of the predictions, mean over outputs: ``[..., in] -> [...]``."""
        lead = inputs.shape[:-1]
        preds = self.ensemble(inputs.reshape(-1, inputs.shape[-1]))   # [K, N, out]
        # Var_k(p) = mean_k d_k² - (mean_k d_k)² with d_k = p_k - p_0 (shift-invariant; d_0 =
        # 0): members that agree give exactly 0, and it costs half of torch.var over the
        # leading axis (a strided reduction: 0.70 vs 0.35 CPU-s forward + backward for
        # 5 × 3840 × 1024 here; var was 27 % of a Plan2Explore update in the profile)
        k = preds.shape[0]
        d = preds[1:] - preds[:1]
        var = d.pow(2).sum(0) / k - (d.sum(0) / k).pow(2)
        return var.clamp(min=0.0).mean(-1).reshape(lead)

    def update(self, ctx: ReplayContext) -> dict[str, float]:
        dyn = ctx.dynamics
        inp = self._inputs(dyn, {k: v[:, :-1] for k, v in ctx.post.items()},
                           ctx.action[:, :-1])
        target = dyn.stoch({k: v[:, 1:] for k, v in ctx.post.items()})
        valid = (~ctx.is_first[:, 1:]).reshape(-1).to(inp.dtype)
        preds = self.ensemble(inp.reshape(-1, inp.shape[-1]))           # [K, N, out]
        err = ((preds - target.reshape(1, -1, target.shape[-1])) ** 2).mean(-1)   # [K, N]
        # each member's own mean loss, summed over members (members train independently)
        loss = ((err * valid).sum(-1) / valid.sum().clamp(min=1.0)).sum()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.parameters(), self.clip)
        self.opt.step()
        return {"p2e_loss": loss.detach() / self.ensemble.members}

    def reward(self, traj: Imagined) -> torch.Tensor:
        inp = self._inputs(traj.dynamics, {k: v[:-1] for k, v in traj.state.items()},
                           traj.action[:-1])
        return self.scale * self.disagreement(inp)
