"""The DreamSAC agent (``ood-eval --agent dreamsac``): a plug on the DreamerV3 backbone.

Shared with the backbone (:class:`agents.dreamer.agent.DreamerAgent`, unchanged): the
world-model container and its loss (reconstruction, continue, reward head; KL balancing
with β_dyn 0.5, β_rep 0.1 and free bits), the phase logic and parameter freezing, the
behaviour learner (imagination, λ-returns, per-stream critics and return normalisers),
the reward-stream plugs (RND, ICM, Plan2Explore), acting, checkpoints.
Swapped in: the encoder (ResNet trunk), the dynamics (SAVi posterior + Hamiltonian prior),
the decoder, the extra loss γ·L_vr, the actor and critic (tanh-Gaussian, ELU MLPs), the
annealed symmetry stream, the action-smoothness penalty, and the config.

Phases (the backbone's freezing, over these parameter groups):
- ``pretrain`` — reward-free; world model on L_pred + β_dyn L_dyn + β_rep L_rep + γ L_vr;
  actor and critic on r_int of Eq. 17 (``exploration`` switch).
- ``adapt_a`` (Opt A) — encoder q_phi (with h_t's GRU, which the posterior reads) and
  dynamics p_phi (H_phi, g_phi, σ; decoder, continue head) frozen; the reward head learns
  from the frozen features (pretraining has no reward); actor and critics re-initialised
  and trained on the extrinsic reward.
- ``adapt_b`` (Opt B) — q_phi frozen (trunk, slot init/predictor, slot attention,
  posterior MLP, h_t's GRU); the dynamics group (H_phi with g_phi and σ; the decoder and
  continue head, which do not feed q_phi) fine-tuned at ``lr_dynamics_finetune`` = 1e-5;
  L_vr is skipped (it trains only q_phi); actor re-initialised and trained.
- ``scratch`` / ``evaluate`` — as the backbone's.

Action smoothness (Eq. 6 of the main paper is not available; the form used):
L_actor += λ_s · (1 / ((H−1)·N)) Σ_{t=1}^{H−1} Σ_n ‖μ̄_t^n − μ̄_{t−1}^n‖², μ̄_t = tanh(μ_θ(s_t))
the policy's mean action at the imagined states s_0 … s_{H−1} (detached) whose actions drive
the H imagined transitions, λ_s = 0.01. On the *sampled* actions the penalty would also
penalise the policy's noise (E‖a_t − a_{t−1}‖² grows with σ²) and drive σ to its floor;
on the mean it regularises the policy's mapping only.
"""
from __future__ import annotations

from typing import Any, Mapping

import gymnasium as gym
import numpy as np
import torch

from agents.dreamer.agent import DreamerAgent
from agents.dreamer.streams import Imagined, RewardStream
from agents.dreamer.world_model import WorldModel
from ood_suite.evaluator.agent import EXPLORE, PRETRAIN

from .behavior import DreamSACBehavior
from .config import EXPLORATION, resolve_config
from .exploration import (T_ANNEAL_UNKNOWN_TASK, AnnealedSymmetry, WindowedMeanStd,
                          anneal_weight, scaled_t_anneal)
from .world_model import SlotDecoder, SlotHamiltonianDynamics, ViewpointLoss, make_trunk

__all__ = ["DreamSAC", "smoothness_penalty"]


def smoothness_penalty(actions: torch.Tensor, lambda_s: float) -> torch.Tensor:
    """λ_s · mean over t ≥ 1 and rows of ‖a_t − a_{t−1}‖², ``actions: [T, N, A]`` (the
    agent passes the policy's mean actions)."""
    if actions.shape[0] < 2:
        return actions.new_zeros(())
    diff = actions[1:] - actions[:-1]
    return lambda_s * (diff * diff).sum(-1).mean()


class DreamSAC(DreamerAgent):
    """DreamSAC: DreamerV3 with a slot-Hamiltonian world model and symmetry exploration."""
    name = "dreamsac"
    # part of every stored result's key: bump when results would change. 2: imagination
    # differentiable through the integrator (the actor's gradient), Opt B freezes h_t's
    # GRU, no prior at a mid-episode chunk start. 3: the backbone's imagined continue is
    # the head's mode (DreamerV3 version 2). 4: issue 15 — r_int on real transitions via a
    # reward head, windowed Eq. 16 normaliser, smoothness on the policy mean, SAVi's
    # transformer predictor, L_dyn reaches the encoder (DreamerV3's gradient path); and
    # issue 14 — the augmentations' seeds come from a host generator (no device sync),
    # imagination draws its action noise for all starts at once and may run in chunks.
    # 5: the actor's entropy uses the exact log(1 − tanh²u) (its old 1e-6 floor let the
    # actor saturate into a bang-bang policy; issue 17). 6: the posterior mean is softly
    # bounded (post_bound = 5; unbounded, the world model diverged in pretraining). 7:
    # L_dyn trains the prior only (dyn_to_encoder = False; through Z_{t−1} it collapsed
    # the posterior to one point). 8: the posterior's and prior's stds are bounded
    # (max_std = 1; unbounded, they widened each other until samples were mostly noise).
    # 9: the prior flows the posterior's mean, not its sample (prior_from_mean; a
    # volume-keeping flow carried the sample's noise into every prediction). 10: the
    # `small` preset compiles V's derivative (compile_potential; the same numbers to
    # float rounding, in other kernels). 11: the `small` preset lets L_dyn's q part train
    # the posterior's p through the Euler drift (drift_to_encoder = 1; version 10's p
    # carried none of q's velocity, and its cpu Train score was below random). 12: the
    # actor's entropy weight is 0.01 (actent; the backbone's 3e-4 let the tanh-Gaussian's
    # unbounded entropy collapse to a deterministic actor within Opt A's first updates).
    version = "12"

    behavior_class = DreamSACBehavior
    resolve_config = staticmethod(resolve_config)

    def __init__(self, observation_space: gym.Space, action_space: gym.spaces.Box,
                 config: Mapping[str, Any] | None = None, seed: int = 0):
        # host-side draws (the augmentations' seeds for kornia) come from a CPU generator,
        # so an update on a GPU never waits for a number drawn on the device
        self.host_generator = torch.Generator(device="cpu")
        self.host_generator.manual_seed(int(seed) + 0x5EED)
        super().__init__(observation_space, action_space, config, seed)
        self.env_steps = 0                   # reward-free env steps seen (t of Eq. 18)
        self.t_anneal = self.cfg["t_anneal"]

    def stream_names(self) -> tuple[str, ...]:
        return EXPLORATION[self.cfg["exploration"]]

    def _share_generator(self) -> None:
        super()._share_generator()
        for m in self.wm.modules():
            if hasattr(m, "host_generator"):
                m.host_generator = self.host_generator

    # -- construction --------------------------------------------------------------------
    def build_world_model(self) -> WorldModel:
        cfg = self.cfg
        h, _, c = self.image_shape
        trunk = make_trunk(cfg, h, c)
        dyn = SlotHamiltonianDynamics(trunk.locations, trunk.loc_dim, self.action_dim, cfg)
        dec = SlotDecoder(dyn.feat_dim, cfg["depth"], h, c)
        return WorldModel(self.image_shape, self.action_dim, cfg, encoder=trunk, dynamics=dyn,
                          decoder=dec, extra_losses=[ViewpointLoss(h, cfg)])

    def build_stream(self, name: str) -> RewardStream:
        if name == "intr":
            rnd = None if self.cfg["exploration"] == "symmetry_only" else self.build_stream("rnd")
            return AnnealedSymmetry(rnd, self.cfg["intr_source"], self.wm.dynamics.feat_dim,
                                    self.cfg)
        stream = super().build_stream(name)
        if name == "rnd":
            # Eq. 16 with a std that follows the reward's current scale (the backbone's
            # DreamerV3+RND keeps its all-time RunningMeanStd)
            stream.rew_rms = WindowedMeanStd().to(stream.rew_rms.mean.device)
        return stream

    # -- phases and annealing ------------------------------------------------------------
    def begin_phase(self, phase: str, **info: Any) -> None:
        if phase == PRETRAIN and self.cfg["t_anneal"] is None:
            self.t_anneal = scaled_t_anneal(info.get("env_id"), info.get("total_steps"),
                                            self.cfg["t_anneal_reference"])
        super().begin_phase(phase, **info)

    def anneal_weight(self) -> float:
        if self.cfg["exploration"] == "symmetry_only":
            return 1.0
        if self.t_anneal is None:     # no task known: Acrobot's Table 6 value, unscaled
            return anneal_weight(self.env_steps, T_ANNEAL_UNKNOWN_TASK)
        return anneal_weight(self.env_steps, self.t_anneal)

    def policy(self, obs: Any, is_first: np.ndarray, state: Any, mode: str):
        if self.phase == PRETRAIN and mode == EXPLORE:
            self.env_steps += int(np.asarray(is_first).size)
        return super().policy(obs, is_first, state, mode)

    def train(self, batch: Mapping[str, np.ndarray]) -> dict[str, float]:
        w = self.anneal_weight()
        for s in self.streams:
            if isinstance(s, AnnealedSymmetry):
                s.w = 1.0 if s.rnd is None else w
        return super().train(batch)

    def actor_regularizer(self, traj: Imagined) -> torch.Tensor | None:
        lam = float(self.cfg["lambda_s"])
        if lam == 0.0:
            return None
        # the policy's mean at the states that choose a_0 … a_{H−1} (see the docstring)
        mean = self.behavior.actor(traj.feat[:-1].detach()).mode()
        return smoothness_penalty(mean, lam)

    # -- checkpoints -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        out = super().state_dict()
        out["dreamsac"] = {"env_steps": self.env_steps, "t_anneal": self.t_anneal,
                           "host_generator": self.host_generator.get_state()}
        return out

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        super().load_state_dict(state)
        extra = state.get("dreamsac", {})
        self.env_steps = int(extra.get("env_steps", 0))
        self.t_anneal = extra.get("t_anneal", self.t_anneal)
        if "host_generator" in extra:
            self.host_generator.set_state(extra["host_generator"].cpu())
