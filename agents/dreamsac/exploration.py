"""Symmetry exploration (supplementary §6.1, §6.4, Algorithm 1 lines 5–8): r_sym =
|H(Z_{t+1}) − H(Z_t)|, RND, windowed-std normalisation (Eq. 16) and the linear annealing
between them (Eqs. 17–18).

:class:`AnnealedSymmetry` is one backbone reward stream (one critic, one return
normaliser) whose reward is Eq. 17,

    r_int = (1 − w_t) · r_RND / σ_RND + w_t · r_sym / σ_sym,   w_t = clip(t / T_anneal, 0, 1),

with t the agent's count of reward-free env steps. Where r_int is computed
(``intr_source``):

- ``"real"`` (default; Algorithm 1 lines 6–8): on the *real* transitions of the replayed
  batch, r_RND of the observation reached and |ΔH| between consecutive posterior latents
  (steps whose t+1 starts an episode have no transition and are masked out). A two-hot
  latent head learns r_int from the stop-gradient posterior features, and imagination reads
  that head — the route the extrinsic reward takes. Algorithm 1 stores r_int in the buffer
  at interaction time; the evaluator's buffer holds no agent data, so r_int is computed when
  the transition is replayed, with the current RND predictor, H_phi and w_t (a stored value
  would be stale in all three).
- ``"imagined"`` (issue 6's reading, kept as an option): r_RND from the RND stream's latent
  head and |ΔH| along the imagined (leapfrog) rollout itself. The actor can then raise its
  reward by steering into states where the prior's H drifts, i.e. by exploiting the
  model's integration error rather than the environment's.

σ_RND and σ_sym follow the reward's *current* scale: :class:`WindowedMeanStd`, an EMA of
the batch mean and second moment with decay 0.99 (DreamerV3's normaliser decay: a window
of about 100 updates). An all-time std (``RunningMeanStd``) lags a reward whose scale
changes — as RND's and |ΔH|'s do while the models learn — and tilts the Eq. 17 balance.
A term whose weight is 0 is not computed (nor, for RND, trained).
"""
from __future__ import annotations

from typing import Any, Mapping

import torch
import torch.nn as nn

from agents.dreamer.dists import TwoHot
from agents.dreamer.nets import MLP, adam
from agents.dreamer.streams import Imagined, ReplayContext, RewardStream

__all__ = ["T_ANNEAL", "anneal_weight", "scaled_t_anneal", "symmetry_reward", "real_symmetry_reward",
           "WindowedMeanStd", "AnnealedSymmetry", "INTR_SOURCES"]

INTR_SOURCES = ("real", "imagined")
PAPER_PRETRAIN_STEPS = 2_000_000

# Supplementary Table 6: env steps over which the exploration reward anneals from RND to
# the symmetry reward (Eq. 18), per suite task, at the paper's PAPER_PRETRAIN_STEPS.
T_ANNEAL: dict[str, int] = {
    "AcrobotSwingup": 200_000, "ReacherHard": 500_000, "HopperHop": 500_000,
    "WalkerWalk": 500_000, "WalkerRun": 500_000, "CheetahRun": 500_000,
    "QuadrupedRun": 1_000_000, "QuadrupedEscape": 1_000_000, "HumanoidWalk": 1_000_000,
    "FetchReach": 200_000, "FetchPush": 500_000, "FetchSlide": 1_000_000,
}
# the value used when no task is known (no env ID, or one outside the suite): Acrobot's
T_ANNEAL_UNKNOWN_TASK = T_ANNEAL["AcrobotSwingup"]


def anneal_weight(t: float, t_anneal: float) -> float:
    """Eq. 18: clip(t / T_anneal, 0, 1); T_anneal ≤ 0 means symmetry from the start."""
    if t_anneal <= 0:
        return 1.0
    return float(min(max(t / t_anneal, 0.0), 1.0))


def scaled_t_anneal(env_id: str | None, pretrain_steps: int | None,
                    reference: int = PAPER_PRETRAIN_STEPS) -> int | None:
    """Table 6's T_anneal of the env's task (``T_ANNEAL``), scaled by pretrain_steps / 2·10⁶
    (the paper's pretraining length), so the RND → symmetry switch happens at the same
    fraction of a shorter run. None when the task is unknown."""
    if env_id is None:
        return None
    from ood_suite.catalog import entry
    try:
        t = T_ANNEAL[entry(env_id).task]
    except KeyError:
        return None
    if pretrain_steps:
        t = t * pretrain_steps / reference
    return max(1, int(round(t)))


def symmetry_reward(dynamics, state: dict) -> torch.Tensor:
    """|H(Z_{t+1}) − H(Z_t)| along a trajectory ``[H+1, N, ...]`` → ``[H, N]`` (fp32)."""
    energy = getattr(dynamics, "trajectory_energy", dynamics.energy)(state).float()
    return (energy[1:] - energy[:-1]).abs()


def real_symmetry_reward(dynamics, post: dict, is_first: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """|H(Z_{t+1}) − H(Z_t)| between consecutive posterior latents of a replayed batch
    ``[B, T, ...]`` → (reward ``[B, T−1]`` for arriving at t+1, validity mask ``[B, T−1]``:
    0 where t+1 starts an episode, so no transition leads to it)."""
    with torch.no_grad():           # H of the point the prior flows, not of a sample's noise
        energy = dynamics.energy(dynamics.flow_state(post)).float()
    valid = (~is_first[:, 1:].to(torch.bool)).to(energy.dtype)
    return (energy[:, 1:] - energy[:, :-1]).abs() * valid, valid


class WindowedMeanStd(nn.Module):
    """Mean and std of a reward over a recent window: EMAs (decay ``decay``) of the batch
    mean and second moment, the exact running average while fewer than 1 / (1 − decay)
    batches have been seen (so the start is not biased towards 0). Decay 0.99, DreamerV3's
    normaliser decay: a batch's weight halves after 69 updates. Same interface as
    ``RunningMeanStd`` (``update``, ``mean``, ``std``); no host synchronisation."""

    def __init__(self, decay: float = 0.99, eps: float = 1e-8):
        super().__init__()
        self.decay, self.eps = decay, eps
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("sq", torch.zeros((), dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor, weight: torch.Tensor | None = None) -> None:
        """``weight`` (same shape as x, 0/1): the entries to count (a masked batch)."""
        x = x.detach().to(torch.float64)
        if x.numel() == 0:
            return
        if weight is None:
            b_mean, b_sq = x.mean(), (x * x).mean()
        else:
            w = weight.detach().to(torch.float64)
            n = w.sum().clamp(min=1.0)
            b_mean, b_sq = (w * x).sum() / n, (w * x * x).sum() / n
        self.count += 1.0
        rate = torch.clamp(1.0 / self.count, min=1.0 - self.decay)
        self.mean.lerp_(b_mean, rate)
        self.sq.lerp_(b_sq, rate)

    @property
    def var(self) -> torch.Tensor:
        return torch.clamp(self.sq - self.mean * self.mean, min=0.0)

    @property
    def std(self) -> torch.Tensor:
        return torch.sqrt(self.var + self.eps)


def _rnd_real_reward(rnd, ctx: ReplayContext) -> tuple[torch.Tensor, dict[str, Any]]:
    """Train RND's predictor on the replayed frames and return r_RND / σ_RND ``[B, T]`` of
    those frames (before the step). RND's own latent head is not used on this path (the
    stream's head learns r_int), so it is not trained."""
    rnd.obs_rms.update(ctx.image.reshape(-1, *ctx.image.shape[-3:]))
    err = rnd.raw_reward(ctx.image)
    pred_loss = err.mean()
    rnd.rew_rms.update(err.detach())
    reward = err.detach() / rnd.rew_rms.std.to(err.dtype)
    rnd.opt.zero_grad(set_to_none=True)
    pred_loss.backward()
    nn.utils.clip_grad_norm_(list(rnd.predictor.parameters()), rnd.clip)
    rnd.opt.step()
    return reward, {"rnd_pred_loss": pred_loss.detach(), "rnd_reward_std": rnd.rew_rms.std}


class AnnealedSymmetry(RewardStream):
    """Eq. 17 as one reward stream; ``source`` picks where r_int is computed (see the
    module docstring). ``feat_dim`` and ``cfg`` (the agent's) build the r_int head of
    ``source="real"``."""

    name = "intr"

    def __init__(self, rnd: RewardStream | None, source: str = "real", feat_dim: int = 0,
                 cfg: Mapping[str, Any] | None = None):
        super().__init__()
        if source not in INTR_SOURCES:
            raise ValueError(f"unknown intr_source {source!r}; expected one of {INTR_SOURCES}")
        self.rnd = rnd
        self.source = source
        self.sym_rms = WindowedMeanStd()
        self.w = 1.0 if rnd is None else 0.0
        self.head = None
        self._parts: dict[str, torch.Tensor] = {}
        if source == "real":
            if cfg is None or feat_dim <= 0:
                raise ValueError("intr_source='real' needs feat_dim and cfg for its reward head")
            self.head = MLP(feat_dim, cfg["bins"], cfg["units"], cfg["layers"], outscale=0.0)
            self.opt = adam(self.head.parameters(), cfg["lr_world_model"], cfg["eps_model"])
            self.clip = cfg["grad_clip"]

    def _mix(self, r_rnd, r_sym, weight=None) -> torch.Tensor:
        """(1 − w)·r_RND/σ_RND + w·r_sym/σ_sym (σ_sym updated first), recording each
        term's mean for the metrics; a term of weight 0 is absent (None)."""
        total = 0.0
        parts = {}
        mean = (lambda x: x.mean()) if weight is None else (
            lambda x: (x * weight).sum() / weight.sum().clamp(min=1.0))
        if r_rnd is not None:
            total = (1.0 - self.w) * r_rnd
            parts["intr_rnd_term"] = mean(total).detach()
        if r_sym is not None:
            self.sym_rms.update(r_sym, weight)
            sym = self.w * r_sym / self.sym_rms.std.to(r_sym.dtype)
            parts["intr_sym_term"] = mean(sym).detach()
            total = total + sym
        zero = next(iter(parts.values())).new_zeros(())
        rnd_t, sym_t = parts.get("intr_rnd_term", zero), parts.get("intr_sym_term", zero)
        parts["intr_rnd_share"] = rnd_t / (rnd_t + sym_t).clamp(min=1e-8)
        parts["intr_sym_std"] = self.sym_rms.std
        self._parts = parts
        return total

    def update(self, ctx: ReplayContext) -> dict[str, Any]:
        out: dict[str, Any] = {"anneal_w": self.w}
        use_rnd = self.rnd is not None and self.w < 1.0
        if self.source == "imagined":
            if use_rnd:
                out.update(self.rnd.update(ctx))
            out.update(self._parts)        # the terms of the previous imagined reward
            return out
        r_rnd = None
        if use_rnd:
            r_rnd, m = _rnd_real_reward(self.rnd, ctx)
            r_rnd = r_rnd[:, 1:]           # r_RND of the frame each transition reaches
            out.update(m)
        valid = (~ctx.is_first[:, 1:].to(torch.bool)).to(torch.float32)
        r_sym = None
        if self.w > 0.0:
            r_sym, valid = real_symmetry_reward(ctx.dynamics, ctx.post, ctx.is_first)
        target = self._mix(r_rnd, r_sym, valid).detach()
        out.update(self._parts)
        logp = TwoHot(self.head(ctx.feat[:, 1:])).log_prob(target)
        loss = -(logp * valid).sum() / valid.sum().clamp(min=1.0)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(list(self.head.parameters()), self.clip)
        self.opt.step()
        out["intr_head_loss"] = loss.detach()
        out["intr_reward_real"] = (target * valid).sum() / valid.sum().clamp(min=1.0)
        return out

    def reward(self, traj: Imagined) -> torch.Tensor:
        if self.source == "real":
            return TwoHot(self.head(traj.feat[1:])).mean()
        r_rnd = r_sym = None
        if self.rnd is not None and self.w < 1.0:
            r_rnd = self.rnd.reward(traj)
        if self.w > 0.0:
            r_sym = symmetry_reward(traj.dynamics, traj.state)
        return self._mix(r_rnd, r_sym)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        out = {} if self.rnd is None else {f"rnd_{k}": o for k, o in self.rnd.optimizers().items()}
        if self.head is not None:
            out["head"] = self.opt
        return out

    def extra_state(self) -> dict[str, Any]:
        return {"w": self.w}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.w = float(state.get("w", self.w))
