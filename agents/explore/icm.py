"""Intrinsic curiosity module (Pathak et al. 2017) on the backbone's latent features.

An embedding e = φ(feat) of the world model's (stop-gradient) features is shaped by an
inverse model that predicts the action from (e_t, e_{t+1}) — an MSE loss, since actions
are continuous. A forward model predicts e_{t+1} from (e_t, a_t); its error is the
reward, ½‖f(e_t, a_t) - e_{t+1}‖², on imagined transitions. The forward loss does not
train the embedding (stop-gradient), so the embedding cannot collapse to make the world
trivially predictable. Loss = (1 - β) L_inverse + β L_forward, β = 0.2 (ICM's default).
"""
from __future__ import annotations

from typing import Any, Mapping

import torch
import torch.nn as nn

from agents.dreamer.nets import MLP, adam
from agents.dreamer.streams import Imagined, ReplayContext, RewardStream

__all__ = ["ICM"]


class ICM(RewardStream):
    name = "icm"

    def __init__(self, feat_dim: int, action_dim: int, cfg: Mapping[str, Any]):
        super().__init__()
        dim, units, layers = cfg["icm_dim"], cfg["units"], cfg["layers"]
        self.embed = MLP(feat_dim, dim, units, layers)
        self.inverse = MLP(2 * dim, action_dim, units, layers)
        self.forward_model = MLP(dim + action_dim, dim, units, layers)
        self.beta, self.scale, self.clip = cfg["icm_beta"], cfg["icm_scale"], cfg["grad_clip"]
        self.opt = adam(self.parameters(), cfg["icm_lr"], 1e-8)

    def forward_error(self, e: torch.Tensor, action: torch.Tensor, e_next: torch.Tensor
                      ) -> torch.Tensor:
        pred = self.forward_model(torch.cat([e, action], -1))
        return 0.5 * ((pred - e_next) ** 2).sum(-1)

    def update(self, ctx: ReplayContext) -> dict[str, float]:
        e = self.embed(ctx.feat)
        valid = (~ctx.is_first[:, 1:]).to(e.dtype)           # transitions inside an episode
        denom = valid.sum().clamp(min=1.0)
        action = ctx.action[:, :-1]
        inv_pred = torch.tanh(self.inverse(torch.cat([e[:, :-1], e[:, 1:]], -1)))
        inv_loss = (((inv_pred - action) ** 2).sum(-1) * valid).sum() / denom
        fwd = self.forward_error(e[:, :-1].detach(), action, e[:, 1:].detach())
        fwd_loss = (fwd * valid).sum() / denom
        loss = (1 - self.beta) * inv_loss + self.beta * fwd_loss
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.parameters(), self.clip)
        self.opt.step()
        return {"icm_inverse_loss": inv_loss.detach(), "icm_forward_loss": fwd_loss.detach()}

    def reward(self, traj: Imagined) -> torch.Tensor:
        e = self.embed(traj.feat)
        return self.scale * self.forward_error(e[:-1], traj.action[:-1], e[1:])
