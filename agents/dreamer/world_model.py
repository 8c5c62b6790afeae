"""DreamerV3 world model (2023 paper): encoder, dynamics, decoder, reward and continue heads.

Loss per step (then averaged over batch and time), as in DreamerV3 v1 (arXiv 2301.04104):

    L = L_image + L_reward + L_cont + β_dyn · max(free, KL[sg(post) || prior])
                                    + β_rep · max(free, KL[post || sg(prior)])

with β_dyn = 0.5, β_rep = 0.1, free bits = 1.0 nat (the KL is summed over the latents of
one step before clipping). The image loss is the squared error summed over pixels
(targets obs/255 - 0.5); the reward head is two-hot over 255 symlog bins with a
zero-initialised output layer; the continue head is a Bernoulli.

Pluggable pieces: ``encoder``, ``dynamics`` (see :mod:`agents.dreamer.rssm` for the
protocol), ``decoder`` and ``extra_losses`` (modules called as
``loss(wm, data, embed, post) -> (scalar, metrics)``, e.g. a contrastive loss) can be given
to the constructor. Parameters are grouped for the phases of the protocols:
``encoder`` (the CNN and the dynamics' posterior path), ``dynamics`` (everything else but
the reward head) and ``reward`` (the reward head), see :meth:`WorldModel.param_groups`.
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping

import numpy as np
import torch
import torch.nn as nn
import torch.utils.checkpoint

from .dists import Bernoulli, TwoHot, mse_sum
from .nets import MLP, ConvDecoder, ConvEncoder
from .rssm import RSSM, State, detach_state

__all__ = ["WorldModel", "preprocess"]


def model_image(pixels: torch.Tensor) -> torch.Tensor:
    """uint8 pixels → the model's image scale, float32 obs/255 - 0.5 (the encoder's input
    and the decoder's target; every reader of pixels goes through here)."""
    return pixels.to(torch.float32) / 255.0 - 0.5


def preprocess(batch: Mapping[str, Any], device: torch.device | str = "cpu"
               ) -> dict[str, torch.Tensor]:
    """Replay batch (numpy, see the agent contract) → torch tensors the model reads.

    Adds ``image`` (float32, obs/255 - 0.5), ``prev_action`` (the action that led to each
    observation; zero at index 0 and where ``is_first``), ``cont`` (1 - is_terminal) and
    ``first_steps`` (a list, on the host: does any row start an episode at step t? The
    dynamics reads it instead of asking the device at every step).
    """
    obs = batch["obs"]
    if isinstance(obs, Mapping):
        obs = obs.get("pixels", obs.get("image"))
    obs = torch.as_tensor(np.asarray(obs), device=device)
    out: dict[str, torch.Tensor] = {}
    out["image"] = model_image(obs)
    action = torch.as_tensor(np.asarray(batch["action"]), dtype=torch.float32, device=device)
    out["action"] = action
    first = np.asarray(batch["is_first"], dtype=bool)
    is_first = torch.as_tensor(first, device=device)
    out["is_first"] = is_first
    out["first_steps"] = first.any(0).tolist()
    prev = torch.zeros_like(action)
    prev[:, 1:] = action[:, :-1]
    out["prev_action"] = torch.where(is_first.unsqueeze(-1), torch.zeros_like(prev), prev)
    if "is_terminal" in batch:
        term = torch.as_tensor(np.asarray(batch["is_terminal"]), dtype=torch.float32,
                               device=device)
    else:
        term = torch.zeros(is_first.shape, dtype=torch.float32, device=device)
    out["cont"] = 1.0 - term
    if "reward" in batch and batch["reward"] is not None:
        out["reward"] = torch.as_tensor(np.asarray(batch["reward"]), dtype=torch.float32,
                                        device=device)
    return out


class WorldModel(nn.Module):
    def __init__(self, image_shape: tuple[int, int, int], action_dim: int,
                 cfg: Mapping[str, Any], encoder: nn.Module | None = None,
                 dynamics: nn.Module | None = None, decoder: nn.Module | None = None,
                 extra_losses: Iterable[nn.Module] = ()):
        super().__init__()
        self.cfg = dict(cfg)
        h, w, c = image_shape
        if h != w:
            raise ValueError(f"square images expected, got {image_shape}")
        self.encoder = encoder or ConvEncoder(cfg["depth"], h, channels=c)
        self.dynamics = dynamics or RSSM(
            self.encoder.out_dim, action_dim, deter=cfg["deter"], hidden=cfg["hidden"],
            stoch=cfg["stoch"], classes=cfg["classes"], unimix=cfg["unimix"])
        feat = self.dynamics.feat_dim
        self.decoder = decoder or ConvDecoder(feat, cfg["depth"], h, channels=c)
        self.reward_head = MLP(feat, cfg["bins"], cfg["units"], cfg["layers"], outscale=0.0)
        self.cont_head = MLP(feat, 1, cfg["units"], cfg["layers"], outscale=1.0)
        self.extra_losses = nn.ModuleList(extra_losses)

    # -- parameter groups for the phases -----------------------------------------
    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        enc = list(self.encoder.parameters())
        post = getattr(self.dynamics, "posterior_parameters", None)
        enc += list(post()) if post is not None else []
        enc_ids = {id(p) for p in enc}
        rew = list(self.reward_head.parameters())
        rew_ids = {id(p) for p in rew}
        dyn = [p for p in self.parameters() if id(p) not in enc_ids and id(p) not in rew_ids]
        return {"encoder": enc, "dynamics": dyn, "reward": rew}

    # -- pieces ----------------------------------------------------------------------
    def embed(self, image: torch.Tensor) -> torch.Tensor:
        lead = image.shape[:-3]
        flat = image.reshape(-1, *image.shape[-3:])
        if self.cfg.get("checkpoint_encoder") and torch.is_grad_enabled():
            # activation checkpointing: the encoder's activations (the bulk of a large
            # CNN's memory per frame) are recomputed in the backward, not stored
            out = torch.utils.checkpoint.checkpoint(self.encoder, flat, use_reentrant=False)
        else:
            out = self.encoder(flat)
        return out.reshape(*lead, -1)

    def observe(self, data: Mapping[str, torch.Tensor], embed: torch.Tensor | None = None,
                state: State | None = None) -> tuple[State, State, torch.Tensor]:
        if embed is None:
            embed = self.embed(data["image"])
        post, prior = self.dynamics.observe(embed, data["prev_action"], data["is_first"],
                                            state, data.get("first_steps"))
        return post, prior, embed

    def reward(self, feat: torch.Tensor) -> torch.Tensor:
        return TwoHot(self.reward_head(feat)).mean()

    def cont(self, feat: torch.Tensor) -> torch.Tensor:
        """The continue flag of imagined states: the Bernoulli's mode, as DreamerV3 (2023)
        uses it — a 0/1 weight with no gradient (the actor is not pushed through the
        continue head, and discounting is not softened by its uncertainty)."""
        return Bernoulli(self.cont_head(feat).squeeze(-1)).mode()

    def reward_loss(self, feat: torch.Tensor, reward: torch.Tensor) -> torch.Tensor:
        return -TwoHot(self.reward_head(feat)).log_prob(reward)

    def kl_losses(self, post: State, prior: State) -> tuple[torch.Tensor, torch.Tensor,
                                                             torch.Tensor]:
        """(dyn, rep, raw KL) per step; dyn trains only the prior, rep only the posterior."""
        free = self.cfg["free_bits"]
        dyn_raw = self.dynamics.kl(detach_state(post), prior)
        rep_raw = self.dynamics.kl(post, detach_state(prior))
        return dyn_raw.clamp(min=free), rep_raw.clamp(min=free), dyn_raw.detach()

    def loss(self, data: Mapping[str, torch.Tensor], embed: torch.Tensor | None = None,
             state: State | None = None
             ) -> tuple[torch.Tensor, State, dict[str, torch.Tensor]]:
        """Total world-model loss (scalar), the posterior states and metrics."""
        cfg = self.cfg
        post, prior, embed = self.observe(data, embed, state)
        feat = self.dynamics.feat(post)
        b, t = feat.shape[:2]
        recon = self.decoder(feat.reshape(b * t, -1)).reshape(data["image"].shape)
        image_loss = mse_sum(recon, data["image"], 3)
        cont_loss = -Bernoulli(self.cont_head(feat).squeeze(-1)).log_prob(data["cont"])
        dyn, rep, kl = self.kl_losses(post, prior)
        per_step = (cfg["image_scale"] * image_loss + cfg["cont_scale"] * cont_loss
                    + cfg["beta_dyn"] * dyn + cfg["beta_rep"] * rep)
        # tensors: the agent converts them once, after the update (no sync inside it)
        metrics = {"image_loss": image_loss.detach().mean(),
                   "cont_loss": cont_loss.detach().mean(),
                   "dyn_loss": dyn.detach().mean(), "rep_loss": rep.detach().mean(),
                   "kl": kl.mean()}
        if "reward" in data:
            reward_loss = self.reward_loss(feat, data["reward"])
            per_step = per_step + cfg["reward_scale"] * reward_loss
            metrics["reward_loss"] = reward_loss.detach().mean()
        total = per_step.mean()
        for extra in self.extra_losses:
            value, extra_metrics = extra(self, data, embed, post)
            total = total + value
            metrics.update(extra_metrics)
        metrics["model_loss"] = total.detach()
        return total, post, metrics

    def imagine(self, policy, start: State, horizon: int) -> dict[str, Any]:
        """Roll the dynamics ``horizon`` steps from ``start`` (``[N, ...]``) under ``policy``.

        ``policy(feat) -> (action, entropy)`` sees stop-gradient features, so the actor's
        gradient flows through its sampled actions and the dynamics (DreamerV3's backprop
        estimator for continuous actions). Returns ``state`` (stacked ``[H+1, N, ...]``),
        ``feat`` ``[H+1, N, F]``, ``action`` and ``entropy`` ``[H+1, N(, A)]``.
        """
        step = getattr(self.dynamics, "imagine_step", self.dynamics.img_step)
        state = getattr(self.dynamics, "imagine_start", lambda s: s)(start)
        states, feats, actions, ents = [], [], [], []
        for i in range(horizon + 1):
            feat = self.dynamics.feat(state)
            action, ent = policy(feat.detach())
            states.append(state)
            feats.append(feat)
            actions.append(action)
            ents.append(ent)
            if i < horizon:
                state = step(state, action)
        stacked = {k: torch.stack([s[k] for s in states]) for k, v in states[0].items()
                   if isinstance(v, torch.Tensor)}
        return {"state": stacked, "feat": torch.stack(feats), "action": torch.stack(actions),
                "entropy": torch.stack(ents)}
