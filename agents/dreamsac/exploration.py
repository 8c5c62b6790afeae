"""Symmetry exploration (supplementary §6.1, §6.4): r_sym = |H(Z_{t+1}) − H(Z_t)|, RND,
running-std normalisation (Eq. 16) and the linear annealing between them (Eqs. 17–18).

:class:`AnnealedSymmetry` is one backbone reward stream (one critic, one return
normaliser) whose reward is exactly Eq. 17,

    r_int = (1 − w_t) · r_RND / σ_RND + w_t · r_sym / σ_sym,   w_t = clip(t / T_anneal, 0, 1),

with t the agent's count of reward-free env steps. RND is the backbone's pixel RND stream
(its latent head is trained on r_RND / σ_RND, so it is already normalised); σ_sym is the
running standard deviation of the raw imagined r_sym values (updated without gradient each
time they are computed). A term whose weight is 0 is not computed (nor, for RND, trained).
"""
from __future__ import annotations

from typing import Any

import torch

from agents.dreamer.streams import Imagined, ReplayContext, RewardStream
from agents.explore.rnd import RunningMeanStd

__all__ = ["anneal_weight", "scaled_t_anneal", "symmetry_reward", "AnnealedSymmetry"]

PAPER_PRETRAIN_STEPS = 2_000_000


def anneal_weight(t: float, t_anneal: float) -> float:
    """Eq. 18: clip(t / T_anneal, 0, 1); T_anneal ≤ 0 means symmetry from the start."""
    if t_anneal <= 0:
        return 1.0
    return float(min(max(t / t_anneal, 0.0), 1.0))


def scaled_t_anneal(env_id: str | None, pretrain_steps: int | None,
                    reference: int = PAPER_PRETRAIN_STEPS) -> int | None:
    """Table 6's T_anneal of the env's task, scaled by pretrain_steps / 2·10⁶ (the paper's
    pretraining length), so the RND → symmetry switch happens at the same fraction of a
    shorter run. None when the task is unknown."""
    if env_id is None:
        return None
    from ood_suite.catalog import TASKS, entry
    try:
        task = entry(env_id).task
    except KeyError:
        return None
    t = TASKS[task].t_anneal
    if pretrain_steps:
        t = t * pretrain_steps / reference
    return max(1, int(round(t)))


def symmetry_reward(dynamics, state: dict) -> torch.Tensor:
    """|H(Z_{t+1}) − H(Z_t)| along a trajectory ``[H+1, N, ...]`` → ``[H, N]`` (fp32)."""
    energy = getattr(dynamics, "trajectory_energy", dynamics.energy)(state).float()
    return (energy[1:] - energy[:-1]).abs()


class AnnealedSymmetry(RewardStream):
    name = "intr"

    def __init__(self, rnd: RewardStream | None):
        super().__init__()
        self.rnd = rnd
        self.sym_rms = RunningMeanStd(())
        self.w = 1.0 if rnd is None else 0.0

    def update(self, ctx: ReplayContext) -> dict[str, float]:
        out = {"anneal_w": self.w}
        if self.rnd is not None and self.w < 1.0:
            out.update(self.rnd.update(ctx))
        return out

    def reward(self, traj: Imagined) -> torch.Tensor:
        total = 0.0
        if self.rnd is not None and self.w < 1.0:
            total = (1.0 - self.w) * self.rnd.reward(traj)
        if self.w > 0.0:
            r = symmetry_reward(traj.dynamics, traj.state)
            self.sym_rms.update(r.detach())
            total = total + self.w * r / self.sym_rms.std.to(r.dtype)
        return total

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {} if self.rnd is None else {f"rnd_{k}": o for k, o in self.rnd.optimizers().items()}

    def extra_state(self) -> dict[str, Any]:
        return {"w": self.w}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.w = float(state.get("w", self.w))
