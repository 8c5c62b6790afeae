"""DreamSAC's world model pieces, plugged into the backbone's ``WorldModel`` (§6.2, §7).

:class:`SlotHamiltonianDynamics` implements the backbone's dynamics protocol
(:mod:`agents.dreamer.rssm`), so the backbone's world model, behaviour learner and reward
streams run on it unchanged. State (a dict, like the RSSM's):

- ``deter`` ``[..., Dh]`` — the recurrent state h_t, a GRU over (Z_{t-1}, a_{t-1}). It is
  history for the posterior q_phi(Z_t | x_t, h_t) and context for the decoder and every
  head; the prior never reads it (§7.1: the prior is Markov on Z);
- ``z`` ``[..., N, 2d]`` — the latent Z_t = (q, p): per slot q = z[..., :d], p = z[..., d:]
  (d = 64); the first 3 coordinates of q are spatial (the Hamiltonian core's convention);
- ``mean``, ``std`` — the Gaussian the sample came from (posterior or prior);
- ``slots`` ``[..., N, S]`` — the slot-attention output, carried to initialise the next
  frame's slots (SAVi's temporal prediction; imagination carries them unchanged).

Posterior: h_t → SAVi predictor (a transformer block over the previous slots, plus a
projection of h_t) → Slot Attention (3 rounds) on the trunk's features of x_t → per-slot MLP on
[slot, h_t] → mean and std (in [min_std, max_std]) of Z_t.

Prior: p_phi(Z_t | Z_{t-1}, a_{t-1}) = N(Φ(Z_{t-1}, a_{t-1}), σ(Φ)) with Φ one step of the
Hamiltonian integrator (Euler in world-model training, ``train_integrator``; leapfrog in
imagination and open-loop prediction, ``imag_integrator``) and σ a per-coordinate head on
the predicted mean. At an episode's first step the prior is N(0, I); at the first step
of a replayed chunk that starts mid-episode (no previous Z is known) it is the detached
posterior, so the KL terms are 0 there.
In ``observe`` the prior of every step is computed from the previous step's posterior
mean (``prior_from_mean``; its sample in versions ≤ 8), in one batched integrator call
over B × T: a Hamiltonian flow keeps phase-space volume, so it cannot shrink a sample's
noise, and a prior fed samples carries that noise into every prediction. Imagination
starts from the posterior mean for the same reason; the decoder and the heads still see
samples (the reparameterised path that trains the std). Gradient paths (Eq. 19):
L_dyn = KL[sg(q_t) || p(· | sg(Z_{t−1}), a_{t−1})] trains H_phi, g_phi and σ only, and
L_rep = KL[q || sg(p)] the encoder only. ``dyn_to_encoder`` > 0 lets that share of
L_dyn's gradient reach the encoder through Z_{t−1} too (1: DreamerV3's path, versions
4–6): over DreamSAC's 768 continuous coordinates that gradient is ~30× the
reconstruction's on the encoder at initialisation, and the posterior collapsed to one
frame-independent point (bench/dreamsac_loss_share.py; BENCHMARK.md, "Budgets"); at a
share of 0.2 it still stills the posterior's motion (bench/README.md, "Why DreamSAC's
prior does not predict"). ``drift_to_encoder`` > 0 lets a share of the gradient of
L_dyn's q part reach p_{t−1} alone, through the Euler drift q_{t−1} + Δt ∂T/∂p(p_{t−1})
(a separable H): the one signal that asks p to carry q's velocity, which nothing else
in the loss does (the same bench's momentum check).
"""
from __future__ import annotations

import functools
from typing import Any, Mapping

import torch
import torch.nn as nn
import torch.nn.functional as F

from .augment import ViewAugment
from .contrastive import info_nce
from .encoder import ResNetTrunk, SlotAttention, SlotPredictor
from . import integrators as _int
from agents.dreamer import runtime
from .hamiltonian import HamiltonianDynamics

__all__ = ["gaussian_kl", "scale_gradient", "SlotHamiltonianDynamics", "SlotDecoder",
           "ViewpointLoss", "make_trunk"]

State = dict[str, torch.Tensor]


def _fp32(x):
    if isinstance(x, torch.Tensor):
        return x.float() if x.is_floating_point() else x
    if isinstance(x, dict):
        return {k: _fp32(v) for k, v in x.items()}
    return x


def full_precision(method):
    """The Hamiltonian in fp32 whatever the ``precision`` (bf16 autocast stops here)."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        device = self.initial_deter.device.type
        if not torch.is_autocast_enabled(device):
            return method(self, *args, **kwargs)
        with runtime.full_precision(device):
            return method(self, *[_fp32(a) for a in args],
                          **{k: _fp32(v) for k, v in kwargs.items()})
    return wrapper


def gaussian_kl(m1, s1, m2, s2) -> torch.Tensor:
    """KL[N(m1, s1²) || N(m2, s2²)] summed over the last two axes (slots, coordinates)."""
    var1, var2 = s1 * s1, s2 * s2
    kl = torch.log(s2 / s1) + (var1 + (m1 - m2) ** 2) / (2.0 * var2) - 0.5
    return kl.sum((-1, -2))


def scale_gradient(x: torch.Tensor, share: float) -> torch.Tensor:
    """``x``, with the gradient that passes through it scaled by ``share`` (0: detached,
    1: unchanged); the value is ``x`` exactly."""
    if share == 1:
        return x
    if share == 0 or not x.requires_grad:
        return x.detach()
    y = x.clone()                   # the hook scales this path's gradient only
    y.register_hook(lambda grad: grad * share)
    return y


def make_trunk(cfg: Mapping[str, Any], image_size: int, channels: int) -> ResNetTrunk:
    return ResNetTrunk(cfg["resnet_width"], cfg["resnet_stages"], image_size,
                       cfg["slot_in"], channels)


class SlotHamiltonianDynamics(nn.Module):
    def __init__(self, locations: int, loc_dim: int, action_dim: int, cfg: Mapping[str, Any]):
        super().__init__()
        self.n, self.d = cfg["num_slots"], cfg["slot_dim"] // 2
        self.slot_dim = cfg["slot_dim"]
        self.locations, self.loc_dim = locations, loc_dim
        self.action_dim = action_dim
        self.deter_dim = cfg["deter"]
        self.min_std, self.max_std = cfg["min_std"], cfg["max_std"]
        self.post_bound = cfg["post_bound"]
        self.dyn_to_encoder = cfg["dyn_to_encoder"]
        self.prior_from_mean = cfg["prior_from_mean"]
        self.drift_to_encoder = cfg["drift_to_encoder"]
        self.train_integrator = cfg["train_integrator"]
        self.imag_integrator = cfg["imag_integrator"]
        self.imag_noise = bool(cfg["imag_noise"])
        self.feat_dim = self.deter_dim + self.n * self.slot_dim
        self.generator: torch.Generator | None = None
        S, Dh, hid = self.slot_dim, self.deter_dim, cfg["hidden"]
        # --- recurrent state h_t
        self.gru_in = nn.Sequential(nn.Linear(self.n * S + action_dim, hid), nn.LayerNorm(hid),
                                    nn.ELU())
        self.gru = nn.GRUCell(hid, Dh)
        self.initial_deter = nn.Parameter(torch.zeros(Dh))
        # --- posterior path (frozen with the encoder)
        self.slot_init = nn.Parameter(torch.randn(self.n, S) * 0.1)
        self.predictor = SlotPredictor(S, 4, cfg["slot_mlp"])
        self.pred_h = nn.Linear(Dh, S)
        self.slot_attn = SlotAttention(loc_dim, S, cfg["slot_iters"], cfg["slot_mlp"])
        # posterior MLP on [slot, h_t]; its first layer is split so h_t's part is one
        # matmul per step for all slots (no concatenation of h_t onto every slot)
        self.post_slot = nn.Linear(S, hid)
        self.post_h = nn.Linear(Dh, hid, bias=False)
        self.post_net = nn.Sequential(nn.ELU(), nn.Linear(hid, 2 * S))
        # --- prior: the controlled Hamiltonian and a std head
        self.ham = HamiltonianDynamics(
            action_dim, slot_dim=self.d, spatial_dim=cfg["spatial_dim"],
            separable=cfg["ham_separable"], integrator=self.train_integrator, dt=cfg["dt"],
            width=cfg["ham_width"], layers=cfg["ham_layers"], heads=cfg["ham_heads"],
            n_rbf=cfg["ham_rbf"], compile_potential=cfg["compile_potential"])
        self.prior_std = nn.Linear(S, S)
        nn.init.zeros_(self.prior_std.weight)
        nn.init.zeros_(self.prior_std.bias)

    # -- protocol ---------------------------------------------------------------------
    def feat(self, state: State) -> torch.Tensor:
        return torch.cat([state["deter"], state["z"].flatten(-2)], -1)

    def deter(self, state: State) -> torch.Tensor:
        return state["deter"]

    def stoch(self, state: State) -> torch.Tensor:
        return state["z"].flatten(-2)

    def qp(self, state: State) -> tuple[torch.Tensor, torch.Tensor]:
        z = state["z"]
        return z[..., :self.d], z[..., self.d:]

    @full_precision
    def energy(self, state: State) -> torch.Tensor:
        return self.ham.energy(*self.qp(state))

    def initial(self, batch: int) -> State:
        p = self.slot_init
        z = p.new_zeros(batch, self.n, self.slot_dim)
        return {"deter": torch.tanh(self.initial_deter).expand(batch, -1), "z": z,
                "mean": z, "std": torch.ones_like(z),
                "slots": p.unsqueeze(0).expand(batch, -1, -1)}

    def posterior_parameters(self) -> list[nn.Parameter]:
        """q_phi: the slot path and the recurrent history h_t it reads. The GRU belongs
        here, not to the prior (which never reads h_t): fine-tuning it in adaptation B
        would change q_phi, which Algorithm 1 freezes (only H_phi is fine-tuned)."""
        mods = (self.gru_in, self.gru, self.predictor, self.pred_h, self.slot_attn,
                self.post_slot, self.post_h, self.post_net)
        return [self.initial_deter, self.slot_init] + [p for m in mods for p in m.parameters()]

    def kl(self, lhs: State, rhs: State) -> torch.Tensor:
        return gaussian_kl(lhs["mean"], lhs["std"], rhs["mean"], rhs["std"])

    # -- pieces -------------------------------------------------------------------------
    def _sample(self, mean, std, sample: bool) -> torch.Tensor:
        if not sample:
            return mean
        eps = torch.randn(mean.shape, generator=self.generator, dtype=mean.dtype,
                          device=mean.device)
        return mean + std * eps

    def _std(self, raw: torch.Tensor) -> torch.Tensor:
        if self.max_std is None:
            return F.softplus(raw + 0.5413) + self.min_std      # softplus(0.5413) = 1
        # bounded (config.py, max_std); the middle of the range at raw = 0
        return self.min_std + (self.max_std - self.min_std) * torch.sigmoid(raw)

    def _recur(self, state: State, action: torch.Tensor) -> torch.Tensor:
        action = action / torch.clamp(action.abs(), min=1.0).detach()
        x = self.gru_in(torch.cat([state["z"].flatten(-2), action], -1))
        return self.gru(x, state["deter"])

    def _reset(self, state: State, action: torch.Tensor, is_first: torch.Tensor,
               any_first: bool | None = None):
        if not (bool(is_first.any()) if any_first is None else any_first):
            return state, action
        init = self.initial(is_first.shape[0])
        m = is_first.to(torch.bool).view(-1, 1)
        out = {k: torch.where(m.view(-1, *([1] * (v.dim() - 1))), init[k], v)
               for k, v in state.items()}
        return out, torch.where(m, torch.zeros_like(action), action)

    def _posterior(self, state: State, deter: torch.Tensor, kv, sample: bool) -> State:
        prev = state["slots"]
        init = self.predictor(prev) + self.pred_h(deter).unsqueeze(-2)
        slots, _ = self.slot_attn(None, init, kv)
        x = self.post_slot(slots) + self.post_h(deter).unsqueeze(-2)
        mean, raw = self.post_net(x).chunk(2, -1)
        if self.post_bound is not None:
            # a soft bound on the posterior's mean: unbounded, the latents' scale drifts up
            # in reward-free pretraining (raising the signal over the fixed min_std noise)
            # until the Hamiltonian prior cannot follow them (BENCHMARK.md, "Budgets")
            mean = self.post_bound * torch.tanh(mean / self.post_bound)
        std = self._std(raw)
        return {"deter": deter, "z": self._sample(mean, std, sample), "mean": mean,
                "std": std, "slots": slots}

    def _locs(self, embed: torch.Tensor) -> torch.Tensor:
        return embed.reshape(*embed.shape[:-1], self.locations, self.loc_dim)

    def encode_frames(self, embed: torch.Tensor) -> torch.Tensor:
        """Posterior mean ``[K, N, S]`` of single frames from a fresh state (for L_vr)."""
        state = self.initial(embed.shape[0])
        kv = self.slot_attn.keys_values(self._locs(embed))
        return self._posterior(state, state["deter"], kv, sample=False)["mean"]

    @full_precision
    def prior_from(self, z: torch.Tensor, action: torch.Tensor, integrator: str | None = None,
                   create_graph: bool | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Prior (mean, std) of the next Z from Z ``[..., N, S]`` and action ``[..., A]``."""
        q, p = z[..., :self.d], z[..., self.d:]
        q1, p1 = self.ham.step(q, p, action, integrator=integrator or self.train_integrator,
                               create_graph=create_graph)
        mean = torch.cat([q1, p1], -1)
        return mean, self._std(self.prior_std(mean))

    def obs_step(self, state: State, prev_action: torch.Tensor, embed: torch.Tensor,
                 is_first: torch.Tensor, sample: bool = True) -> State:
        state, prev_action = self._reset(state, prev_action, is_first)
        deter = self._recur(state, prev_action)
        kv = self.slot_attn.keys_values(self._locs(embed))
        return self._posterior(state, deter, kv, sample)

    def observe(self, embed: torch.Tensor, prev_action: torch.Tensor, is_first: torch.Tensor,
                state: State | None = None, first_steps: list[bool] | None = None
                ) -> tuple[State, State]:
        b, t = embed.shape[:2]
        fresh = state is None
        if first_steps is None:      # one device sync for the sequence, not one per step
            first_steps = is_first.any(0).tolist()
        if fresh:
            state = self.initial(b)
        k_all, v_all = self.slot_attn.keys_values(self._locs(embed))    # all frames at once
        ks, vs = k_all.unbind(1), v_all.unbind(1)     # one backward for all t (not T selects)
        posts = []
        z0 = self.flow_state(state)["z"]
        for i in range(t):
            state, act = self._reset(state, prev_action[:, i], is_first[:, i], first_steps[i])
            deter = self._recur(state, act)
            state = self._posterior(state, deter, (ks[i], vs[i]), sample=True)
            posts.append(state)
        post = {k: torch.stack([s[k] for s in posts], 1) for k in posts[0]}
        # prior of every step from the previous posterior (its mean, or with
        # prior_from_mean=False its sample), batched over B×T; the share dyn_to_encoder
        # of L_dyn's gradient reaches the encoder through it (module doc)
        flowed = torch.cat([z0.unsqueeze(1), self.flow_state(post)["z"][:, :-1]], 1)
        prev_z = scale_gradient(flowed, self.dyn_to_encoder)
        mean, std = self.prior_from(prev_z, prev_action)
        if self.drift_to_encoder:
            # q's Euler drift once more, the same values, from the p the encoder gave:
            # the share drift_to_encoder of L_dyn's gradient on the predicted q trains
            # p_{t−1} to carry q's change (q_{t−1} and the force stay as dyn_to_encoder
            # has them: a still latent cannot lower this term)
            p_prev = scale_gradient(flowed[..., self.d:], self.drift_to_encoder)
            drift = prev_z[..., :self.d].float() + self.ham.dt * self.ham.H.kinetic_grad(p_prev)
            mean = torch.cat([drift, mean[..., self.d:]], -1)
        first = is_first.to(torch.bool).view(b, t, 1, 1)
        mean = torch.where(first, torch.zeros_like(mean), mean)
        std = torch.where(first, torch.ones_like(std), std)
        if fresh:
            # a chunk that starts mid-episode has no previous Z: its first prior is unknown
            # (Φ(0, a) would train H_phi at Z = 0 towards arbitrary posteriors). Set it to
            # the detached posterior, so both KL terms are 0 there and train nothing.
            unknown = ~first[:, :1]
            mean = torch.cat([torch.where(unknown, post["mean"][:, :1].detach(), mean[:, :1]),
                              mean[:, 1:]], 1)
            std = torch.cat([torch.where(unknown, post["std"][:, :1].detach(), std[:, :1]),
                             std[:, 1:]], 1)
        prior = {"deter": post["deter"], "z": mean, "mean": mean, "std": std,
                 "slots": post["slots"]}
        return post, prior

    def _carries_cache(self, integrator: str) -> bool:
        """Leapfrog on a separable H along the integrated (noiseless) points: what a step
        computes at its end point is valid at the next step's start."""
        return integrator == "leapfrog" and self.ham.separable and not self.imag_noise

    def flow_state(self, state: State) -> State:
        """The state with Z the point the prior flows: the posterior's mean with
        ``prior_from_mean`` (imagination's start, the real |ΔH|), else unchanged."""
        return {**state, "z": state["mean"]} if self.prior_from_mean else state

    @full_precision
    def imagine_start(self, state: State) -> State:
        """Imagination's start states, with the leapfrog cache at their q (computed here
        instead of in the first step, so the start state holds its potential too). With
        ``prior_from_mean`` imagination starts from the posterior's mean, the point the
        prior was trained to flow."""
        state = self.flow_state(state)
        if not self._carries_cache(self.imag_integrator):
            return state
        q = state["z"][..., :self.d]
        cache = _int.leapfrog_cache(self.ham.H, self.ham.g, q)
        return {**state, **self._cache_entries(cache)}

    @staticmethod
    def _cache_entries(cache) -> State:
        # the tensors (stacked along the trajectory) and the cache itself (carried only)
        return {"potential": cache.V, "potential_grad": cache.dVdq, "leapfrog": cache}

    @full_precision
    def img_step(self, state: State, action: torch.Tensor, integrator: str | None = None
                 ) -> State:
        """One imagined step. With a separable H and leapfrog, what is known at the new q
        (∂V/∂q, V, g_phi(q)) is carried in the state and reused by the next step (one
        derivative of V and one g_phi per step) and by :meth:`trajectory_energy`.

        Under grad mode (the actor's update) the step is differentiable end to end: the
        derivatives of H are built with ``create_graph``, so the actor's backward through
        the trajectory carries every path from an action to later states — a → p through
        the force g(q)a, p → q through ∂H/∂p, q → p through the force field ∂H/∂q (a
        Hessian-vector product) — not only the direct kick. Under no_grad (acting,
        evaluation) no graph is built.

        Without ``imag_noise`` the step is deterministic, so its ``std`` is 0 (the prior's
        std head is not evaluated)."""
        deter = self._recur(state, action)
        integrator = integrator or self.imag_integrator
        q, p = state["z"][..., :self.d], state["z"][..., self.d:]
        differentiable = torch.is_grad_enabled()
        extra = {}
        if integrator == "leapfrog" and self.ham.separable:
            q1, p1, cache = _int.separable_leapfrog_step(
                self.ham.H, self.ham.g, q, p, action, self.ham.dt,
                create_graph=differentiable, cache=state.get("leapfrog"))
            if self._carries_cache(integrator):
                extra = self._cache_entries(cache)
        else:
            q1, p1 = self.ham.step(q, p, action, integrator=integrator,
                                   create_graph=differentiable)
        mean = torch.cat([q1, p1], -1)
        if self.imag_noise:
            std = self._std(self.prior_std(mean))
            z = self._sample(mean, std, True)
        else:
            z, std = mean, torch.zeros_like(mean)
        return {"deter": deter, "z": z, "mean": mean, "std": std, "slots": state["slots"],
                **extra}

    def imagine_step(self, state: State, action: torch.Tensor) -> State:
        return self.img_step(state, action, self.imag_integrator)

    @full_precision
    def trajectory_energy(self, state: State) -> torch.Tensor:
        """H_phi along an imagined trajectory ``[H+1, N, ...]``, reusing the potential the
        integrator computed at every point (no second pass of V). Same value, and the same
        gradient with respect to the trajectory, as ``energy``: V enters as its first-order
        expansion V(q̄) + ∂V/∂q(q̄)·(q − q̄) at q̄ = q. No gradient reaches H_phi's
        parameters through V: for rewards only (the actor's objective), never for a loss
        on H_phi."""
        if "potential" not in state:
            return self.energy(state)
        q, p = self.qp(state)
        # both detached: the expansion alone carries ∂V/∂q (V and ∂V/∂q may hold their
        # graphs from a differentiable rollout; using them would count the path twice)
        dv = (state["potential_grad"].detach() * (q - q.detach())).sum((-1, -2))
        return self.ham.H.kinetic(p) + state["potential"].detach() + dv


class SlotDecoder(nn.Module):
    """[h_t, Z_t] → image ``[N, H, W, C]``: a linear map to 4×4, then 4 transposed convs
    (4×4, stride 2) with ELU between them (§7.2.4)."""

    def __init__(self, feat_dim: int, depth: int = 32, image_size: int = 64, channels: int = 3):
        super().__init__()
        if image_size != 64:
            raise ValueError("the 4-layer decoder produces 64×64 images")
        self.top = depth * 8
        self.inp = nn.Linear(feat_dim, self.top * 16)
        chans = [self.top, depth * 4, depth * 2, depth, channels]
        layers: list[nn.Module] = []
        for i in range(4):
            layers.append(nn.ConvTranspose2d(chans[i], chans[i + 1], 4, 2, 1))
            if i < 3:
                layers.append(nn.ELU())
        self.net = nn.Sequential(*layers)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        x = F.elu(self.inp(feat)).reshape(-1, self.top, 4, 4)
        # channels-last, like the backbone's decoder: oneDNN's fast path on CPU (measured
        # 2-3x on the last layer's backward), and the NHWC output is then free
        x = x.contiguous(memory_format=torch.channels_last)
        return self.net(x).permute(0, 2, 3, 1)


class ViewpointLoss(nn.Module):
    """γ · L_vr as a backbone ``extra_losses`` plug: K random frames of the batch, two views
    each, the single-frame posterior means (all slots, flattened) as the embeddings.

    Skipped (zero) when the encoder is frozen (adaptation), since it could train nothing.
    """

    def __init__(self, image_size: int, cfg: Mapping[str, Any]):
        super().__init__()
        self.scale, self.tau = cfg["vr_scale"], cfg["tau"]
        self.frames = cfg["vr_frames"] or cfg["batch_size"]
        self.augment = ViewAugment(image_size)
        self.generator: torch.Generator | None = None       # the agent's (device) generator
        # kornia needs its seeds on the host: a CPU generator (the agent's, checkpointed)
        self.host_generator: torch.Generator | None = None

    def views(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        flat = image.reshape(-1, *image.shape[-3:])
        k = min(self.frames, flat.shape[0])
        idx = torch.randperm(flat.shape[0], generator=self.generator, device=flat.device)[:k]
        x = flat[idx]
        seeds = torch.randint(0, 2 ** 31 - 1, (2,), generator=self.host_generator,
                              device="cpu").tolist()
        return self.augment(x, seeds[0]), self.augment(x, seeds[1])

    def forward(self, wm, data, embed, post) -> tuple[torch.Tensor, dict[str, float]]:
        if self.scale == 0 or not any(p.requires_grad for p in wm.encoder.parameters()):
            return torch.zeros((), device=data["image"].device), {}
        a, b = self.views(data["image"])
        # both views in one pass of the trunk and the slot attention (every frame is
        # encoded on its own: the same values as two passes, with half the calls)
        z = wm.dynamics.encode_frames(wm.embed(torch.cat([a, b], 0))).flatten(1)
        za, zb = z.chunk(2, 0)
        loss = info_nce(za, zb, self.tau)
        return self.scale * loss, {"vr_loss": loss.detach()}
