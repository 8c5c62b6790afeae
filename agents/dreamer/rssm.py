"""Recurrent state-space model (RSSM) of DreamerV3 (2023 paper), and the dynamics protocol.

State: a dict with ``deter`` ``[..., D]`` (GRU state), ``stoch`` ``[..., S, C]`` (one-hot
samples of S categoricals with C classes, straight-through), ``logits`` ``[..., S, C]``
(the distribution the sample came from).

The world model talks to its dynamics only through the methods below, so another latent
model (e.g. DreamSAC's Hamiltonian prior with Gaussian (q, p) latents) can replace the
RSSM without touching the world model, the behaviour learner or the exploration plugs:

- ``feat_dim``; ``feat(state) -> [..., feat_dim]`` — features every head reads;
- ``initial(batch) -> state`` — the (learned) state of a fresh episode;
- ``observe(embed [B,T,E], prev_action [B,T,A], is_first [B,T], state|None,
  first_steps=None) -> (post, prior)`` — posterior and prior states ``[B, T, ...]``;
  ``first_steps`` (T bools, known on the host: does any row start an episode at step t?)
  lets the model skip the reset of a step with none, without asking the device;
- ``obs_step(state, prev_action, embed, is_first, sample=True) -> post`` — one filtering
  step (acting; ``sample=False`` takes the posterior's mode, for deterministic evaluation);
- ``img_step(state, action) -> prior`` — one prior step (used by imagination; a model
  may expose ``imagine_step`` to integrate differently there, and ``imagine_start(state)
  -> state`` to prepare the start states; entries of an imagined state that are not
  tensors, such as an integrator's cache, are carried from step to step, not stacked);
- ``posterior_parameters()`` (optional) — the posterior path, frozen with the encoder;
- ``kl(lhs, rhs) -> [...]`` — KL[lhs || rhs] per step, summed over latents; the world model
  applies the stop-gradients, free bits and β weights;
- ``deter(state)``, ``stoch(state)`` — flat deterministic / stochastic parts (Plan2Explore);
- ``generator`` attribute — the torch.Generator used for sampling (set by the agent).
"""
from __future__ import annotations

import torch
import torch.nn as nn

from .dists import OneHotDist, categorical_kl
from .nets import init_weights

State = dict[str, torch.Tensor]

__all__ = ["RSSM", "State", "detach_state", "stack_states", "flatten_state"]


def detach_state(state: State) -> State:
    return {k: v.detach() for k, v in state.items()}


def stack_states(states: list[State], dim: int) -> State:
    return {k: torch.stack([s[k] for s in states], dim) for k in states[0]}


def flatten_state(state: State, leading: int = 2) -> State:
    """Merge the first ``leading`` axes (e.g. B, T → N)."""
    return {k: v.reshape(-1, *v.shape[leading:]) for k, v in state.items()}


class _Dense(nn.Sequential):
    """Linear → LayerNorm → SiLU."""

    def __init__(self, inp: int, out: int):
        lin = nn.Linear(inp, out, bias=False)
        init_weights(lin)
        super().__init__(lin, nn.LayerNorm(out, eps=1e-3), nn.SiLU())


class RSSM(nn.Module):
    """GRU (with LayerNorm) deterministic path + S×C categorical stochastic state."""

    def __init__(self, embed_dim: int, action_dim: int, deter: int = 512,
                 hidden: int = 512, stoch: int = 32, classes: int = 32,
                 unimix: float = 0.01):
        super().__init__()
        self.deter_dim, self.hidden, self.stoch_dim, self.classes = deter, hidden, stoch, classes
        self.action_dim = action_dim
        self.unimix = unimix
        self.feat_dim = deter + stoch * classes
        self.generator: torch.Generator | None = None
        # prior path: (stoch, action) -> GRU -> prior logits
        self.img_in = _Dense(stoch * classes + action_dim, hidden)
        self.gru = nn.Linear(deter + hidden, 3 * deter, bias=False)
        init_weights(self.gru)
        self.gru_norm = nn.LayerNorm(3 * deter, eps=1e-3)
        self.img_out = _Dense(deter, hidden)
        self.img_logits = nn.Linear(hidden, stoch * classes)
        init_weights(self.img_logits)
        # posterior path: (deter, embed) -> posterior logits. The first layer is split in
        # a deter part and an embed part so the embed part runs once for all T (speed).
        self.obs_deter = nn.Linear(deter, hidden, bias=False)
        self.obs_embed = nn.Linear(embed_dim, hidden, bias=False)
        init_weights(self.obs_deter)
        init_weights(self.obs_embed)
        self.obs_norm = nn.Sequential(nn.LayerNorm(hidden, eps=1e-3), nn.SiLU())
        self.obs_logits = nn.Linear(hidden, stoch * classes)
        init_weights(self.obs_logits)
        # learned initial state (deter = tanh(w), stoch = mode of its prior)
        self.initial_deter = nn.Parameter(torch.zeros(deter))

    # -- protocol -----------------------------------------------------------------
    def feat(self, state: State) -> torch.Tensor:
        return torch.cat([state["deter"], state["stoch"].flatten(-2)], -1)

    def deter(self, state: State) -> torch.Tensor:
        return state["deter"]

    def stoch(self, state: State) -> torch.Tensor:
        return state["stoch"].flatten(-2)

    def initial(self, batch: int) -> State:
        deter = torch.tanh(self.initial_deter).expand(batch, -1)
        logits = self._prior_logits(deter)
        stoch = OneHotDist(logits, self.unimix).mode()
        return {"deter": deter, "stoch": stoch, "logits": logits}

    def posterior_parameters(self) -> list[nn.Parameter]:
        """The posterior path q(z | h, x): frozen with the encoder in Opt B."""
        mods = (self.obs_deter, self.obs_embed, self.obs_norm, self.obs_logits)
        return [p for m in mods for p in m.parameters()]

    def kl(self, lhs: State, rhs: State) -> torch.Tensor:
        return categorical_kl(lhs["logits"], rhs["logits"], self.unimix)

    def img_step(self, state: State, action: torch.Tensor) -> State:
        deter = self._gru_step(state, action)
        logits = self._prior_logits(deter)
        stoch = OneHotDist(logits, self.unimix).sample(self.generator)
        return {"deter": deter, "stoch": stoch, "logits": logits}

    def obs_step(self, state: State, prev_action: torch.Tensor, embed: torch.Tensor,
                 is_first: torch.Tensor, sample: bool = True) -> State:
        state, prev_action = self._reset(state, prev_action, is_first)
        deter = self._gru_step(state, prev_action)
        return self._posterior(deter, self.obs_embed(embed), sample)

    def observe(self, embed: torch.Tensor, prev_action: torch.Tensor,
                is_first: torch.Tensor, state: State | None = None,
                first_steps: list[bool] | None = None) -> tuple[State, State]:
        b, t = embed.shape[:2]
        if state is None:
            state = self.initial(b)
        if first_steps is None:      # one device sync for the sequence, not one per step
            first_steps = is_first.any(0).tolist()
        embed_proj = self.obs_embed(embed)            # [B, T, H], all steps at once
        posts = []
        for i in range(t):
            state, act = self._reset(state, prev_action[:, i], is_first[:, i], first_steps[i])
            deter = self._gru_step(state, act)
            state = self._posterior(deter, embed_proj[:, i])
            posts.append(state)
        post = stack_states(posts, 1)
        # the prior logits are not needed by the recurrence: compute them for all steps
        prior_logits = self._prior_logits(post["deter"])
        prior = {"deter": post["deter"], "logits": prior_logits,
                 "stoch": OneHotDist(prior_logits, self.unimix).mode()}
        return post, prior

    # -- pieces -------------------------------------------------------------------
    def _reset(self, state: State, action: torch.Tensor, is_first: torch.Tensor,
               any_first: bool | None = None) -> tuple[State, torch.Tensor]:
        # a step where no row starts an episode keeps the state as it is (the same graph,
        # so the same gradients, as with the select); ``any_first`` comes from the host
        if not (bool(is_first.any()) if any_first is None else any_first):
            return state, action
        first = is_first.to(torch.bool)
        init = self.initial(first.shape[0])
        mask = first.view(-1, 1)
        state = {
            "deter": torch.where(mask, init["deter"], state["deter"]),
            "stoch": torch.where(mask.unsqueeze(-1), init["stoch"], state["stoch"]),
            "logits": torch.where(mask.unsqueeze(-1), init["logits"], state["logits"]),
        }
        action = torch.where(mask, torch.zeros_like(action), action)
        return state, action

    def _gru_step(self, state: State, action: torch.Tensor) -> torch.Tensor:
        # DreamerV3 action clip: a / max(1, |a|) with a stop-gradient on the divisor
        action = action / torch.clamp(action.abs(), min=1.0).detach()
        x = self.img_in(torch.cat([state["stoch"].flatten(-2), action], -1))
        deter = state["deter"]
        parts = self.gru_norm(self.gru(torch.cat([deter, x], -1)))
        reset, cand, update = parts.chunk(3, -1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * deter

    def _prior_logits(self, deter: torch.Tensor) -> torch.Tensor:
        logits = self.img_logits(self.img_out(deter))
        return logits.reshape(*deter.shape[:-1], self.stoch_dim, self.classes)

    def _posterior(self, deter: torch.Tensor, embed_proj: torch.Tensor,
                   sample: bool = True) -> State:
        h = self.obs_norm(self.obs_deter(deter) + embed_proj)
        logits = self.obs_logits(h).reshape(*deter.shape[:-1], self.stoch_dim, self.classes)
        dist = OneHotDist(logits, self.unimix)
        stoch = dist.sample(self.generator) if sample else dist.mode()
        return {"deter": deter, "stoch": stoch, "logits": logits}
