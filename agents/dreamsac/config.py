"""DreamSAC hyperparameters as data: the backbone's keys plus DreamSAC's own (Table 7).

Presets (size and batch; ``smoke`` → tiny, ``cpu`` → small, ``paper`` → paper):

- ``tiny`` — CI wiring checks: 3 slots of 2 × 8, an 8-wide trunk, batch 4 × 16.
- ``small`` — this 2-core CPU (bench/README.md, "DreamSAC (issue 6)"): the paper's slot
  layout (6 slots, 2 × 64, 3 iterations) on a 16-wide trunk; a *separable* H_phi = T(p) +
  V(q) with a 1-layer, 32-wide invariant V (leapfrog then costs one ∂V/∂q per imagined
  step instead of three ∂H, and is exactly symplectic); actor/critic 2 × 256; the
  backbone's small recurrent size, batch 16 × 32.
- ``paper`` — §7.2 and Table 7: ResNet-18 trunk (width 64, two stages), 6 slots of 128,
  H_phi 4 layers × 4 heads × 128, actor and critic 4 × 256 ELU, batch 50 × 64.

Ablation switches (``--set``): ``tau``, ``lambda_s``, ``train_integrator`` /
``imag_integrator`` (Table 10), ``exploration`` (Table 8: ``symmetry`` = RND annealed into
|ΔH| (the paper's), ``symmetry_only``, ``rnd``, ``icm``, ``p2e``, ``none``), ``t_anneal``
(None: Table 6's value for the task scaled by pretrain_steps / 2·10⁶), ``vr_scale`` (γ),
``intr_source`` (``real``: r_int of Eq. 17 on real transitions, learned by a reward head —
Algorithm 1; ``imagined``: |ΔH| along the imagined rollout), ``dyn_to_encoder`` /
``drift_to_encoder`` (the shares of L_dyn's gradient that reach the encoder; the latter 1
at ``small`` since version 11).
"""
from __future__ import annotations

from typing import Any, Mapping

from agents.dreamer import config as base

__all__ = ["DEFAULTS", "PRESETS", "BUDGETS", "EXPLORATION", "resolve_config"]

EXPLORATION = {"symmetry": ("intr",), "symmetry_only": ("intr",), "rnd": ("rnd",),
               "icm": ("icm",), "p2e": ("p2e",), "none": ()}

DEFAULTS: dict[str, Any] = dict(base.DEFAULTS)
DEFAULTS.update({
    "preset": "small",
    # --- SAVi encoder (§7.2.1)
    "resnet_width": 16, "resnet_stages": 2, "slot_in": 64,
    "num_slots": 6, "slot_dim": 128, "slot_iters": 3, "slot_mlp": 256,
    "min_std": 0.1,
    # the posterior's and the prior's std lie in [min_std, max_std] (a sigmoid; None: min_std
    # + softplus, unbounded above). Not in the paper: unbounded, L_dyn widens the prior to
    # cover its error, L_rep widens the posterior to match, and over DreamSAC's 768
    # continuous coordinates the samples became mostly noise (std 4.9 against a spread of
    # 0.35 over frames at 5 000 pretraining steps, version 7; BENCHMARK.md, "Budgets")
    "max_std": 1.0,
    # |posterior mean| < post_bound (a soft tanh bound; None: unbounded, as the paper
    # states it). Not in the paper: unbounded, the latents' scale drifts up in reward-free
    # pretraining until the Hamiltonian prior cannot follow and the KL diverges
    # (BENCHMARK.md, "Budgets"); 5 is 50 posterior stds (min_std) per coordinate
    "post_bound": 5.0,
    # the share of L_dyn's gradient that reaches the encoder through Z_{t−1}, in [0, 1]
    # (1: DreamerV3's path and the seed's Eq. 19, no stop-gradient on Z_{t−1}; 0: L_dyn
    # trains the prior only, versions 7–10: at 1 it dominated the encoder's gradient and
    # collapsed the posterior)
    "dyn_to_encoder": 0.0,
    # the share of the gradient of L_dyn's q part that reaches the encoder's p_{t−1}
    # through the Euler drift alone, in [0, 1] (a separable H, Euler training); 0: none,
    # versions ≤ 10 and the presets whose H is not separable; 1 at `small` (version 11).
    # Without it nothing trains p to carry q's velocity (bench/README.md, "Does the
    # posterior's p carry q's velocity?")
    "drift_to_encoder": 0.0,
    # the prior flows the posterior's mean of Z_{t−1}, imagination starts from it and
    # the real |ΔH| is taken between means (False: the sample, versions ≤ 8). A
    # Hamiltonian flow keeps phase-space volume, so it cannot shrink a sample's noise:
    # fed samples, version 8's prior carried it into every prediction (374 of its KL's
    # 380 nats at 5 000 pretraining steps; from the mean, 6.8)
    "prior_from_mean": True,
    # --- Hamiltonian prior (§6.2, §7.2.2-3)
    "ham_width": 64, "ham_layers": 2, "ham_heads": 4, "ham_rbf": 8,
    "ham_separable": False, "spatial_dim": 3, "dt": 0.1,
    "train_integrator": "euler", "imag_integrator": "leapfrog",
    # torch.compile of a separable H's V and ∂V/∂q (hamiltonian.py, potential_and_grad):
    # the same values, in fewer, fused kernels (bench/README.md, "Compiling V's
    # derivative"); each job compiles at its first update (≈ 1 min from torch's on-disk
    # cache, ≈ 5 min cold)
    "compile_potential": False,
    "imag_noise": False,          # imagination follows the prior mean (the integrator)
    # --- losses (§7.1, Table 7); beta_dyn / beta_rep / free_bits are the backbone's
    "vr_scale": 1.0, "tau": 0.07, "vr_frames": None,   # None: batch_size frames
    # --- exploration (§6.4)
    "exploration": "symmetry", "t_anneal": None, "t_anneal_reference": 2_000_000,
    "intr_source": "real",        # Algorithm 1 l. 6–8; "imagined": |ΔH| along the rollout
    # --- behaviour (§7.2.4, Eq. 6)
    "ac_units": 256, "ac_layers": 4, "lambda_s": 0.01,
    # the actor's entropy weight (the backbone's: 3e-4, set by DreamerV3 for its bounded
    # Normal, whose entropy cannot fall below ≈ −0.9 a dimension). A tanh-Gaussian's
    # entropy is unbounded below (the saturation term), and at 3e-4 it collapsed within
    # ~200 updates of Opt A at the `cpu` budget (version 11, seed 1: +2.3 → −17.7 nats over
    # six dimensions, a near-deterministic, saturated actor); at 0.01 it stays positive
    # (+0.3 to +4.1 through version 12's Opt A, seeds 0–1; bench/README.md, "DreamSAC's
    # actor entropy")
    "actent": 0.01,
    # --- memory (issue 14; bench/README.md, "Memory at the paper preset"): the same
    # gradients, computed in pieces. imag_chunk: start states imagined with a graph at
    # once (None: all; agents/dreamsac/chunked.py); checkpoint_encoder: the ResNet
    # trunk's activations are recomputed in the backward instead of stored.
    "imag_chunk": None, "checkpoint_encoder": False,
})

_TINY = dict(base.PRESETS["tiny"])
_TINY.update({"resnet_width": 8, "resnet_stages": 2, "slot_in": 16, "num_slots": 3,
              "slot_dim": 16, "slot_iters": 3, "slot_mlp": 16, "ham_width": 16,
              "ham_layers": 1, "ham_heads": 2, "ham_rbf": 4, "ham_separable": False,
              "ac_units": 16, "ac_layers": 1, "vr_frames": 4, "imag_chunk": None,
              "checkpoint_encoder": False, "compile_potential": False,
              "drift_to_encoder": 0.0})
_SMALL = dict(base.PRESETS["small"])
_SMALL.update({"resnet_width": 16, "resnet_stages": 2, "slot_in": 64, "num_slots": 6,
               "slot_dim": 128, "slot_iters": 3, "slot_mlp": 128, "ham_width": 32,
               "ham_layers": 1, "ham_heads": 4, "ham_rbf": 8, "ham_separable": True,
               "ac_units": 256, "ac_layers": 2, "vr_frames": 16, "imag_chunk": None,
               "checkpoint_encoder": False, "compile_potential": True,
               "drift_to_encoder": 1.0})
_PAPER = dict(base.PRESETS["paper"])
_PAPER.update({"resnet_width": 64, "resnet_stages": 2, "slot_in": 128, "num_slots": 6,
               "slot_dim": 128, "slot_iters": 3, "slot_mlp": 256, "ham_width": 128,
               "ham_layers": 4, "ham_heads": 4, "ham_rbf": 16, "ham_separable": False,
               "ac_units": 256,
               "ac_layers": 4, "vr_frames": 50, "imag_chunk": 128,
               "checkpoint_encoder": True, "compile_potential": False,
               "drift_to_encoder": 0.0})
PRESETS: dict[str, dict[str, Any]] = {"tiny": _TINY, "small": _SMALL, "paper": _PAPER}
BUDGETS = dict(base.BUDGETS)


def resolve_config(config: Mapping[str, Any] | None = None, budget: str | None = None
                   ) -> dict[str, Any]:
    """DEFAULTS ← preset ← the config's keys: the backbone's rules over DreamSAC's keys."""
    out = base.resolve_config(config, budget, defaults=DEFAULTS, presets=PRESETS,
                              budgets=BUDGETS, label="DreamSAC")
    if out["exploration"] not in EXPLORATION:
        raise ValueError(f"unknown exploration {out['exploration']!r}; "
                         f"expected one of {sorted(EXPLORATION)}")
    from .exploration import INTR_SOURCES
    if out["intr_source"] not in INTR_SOURCES:
        raise ValueError(f"unknown intr_source {out['intr_source']!r}; "
                         f"expected one of {list(INTR_SOURCES)}")
    bound = out["post_bound"]
    # kinds (a number, a bool) are the backbone's check; the ranges are these
    if bound is not None and not bound > 0:
        raise ValueError(f"post_bound must be a positive number or None (null), "
                         f"got {bound!r}")
    top = out["max_std"]
    if top is not None and not top > out["min_std"]:
        raise ValueError(f"max_std must be a number above min_std ({out['min_std']}) or "
                         f"None (null), got {top!r}")
    share = out["dyn_to_encoder"]
    if share is None or not 0.0 <= share <= 1.0:
        raise ValueError(f"dyn_to_encoder must be a number in [0, 1], got {share!r}")
    drift = out["drift_to_encoder"]
    if drift is None or not 0.0 <= drift <= 1.0:
        raise ValueError(f"drift_to_encoder must be a number in [0, 1], got {drift!r}")
    if drift and not (out["ham_separable"] and out["train_integrator"] == "euler"):
        raise ValueError(f"drift_to_encoder={drift} needs ham_separable=true and "
                         "train_integrator=euler (its drift is the analytic Euler one); "
                         "set drift_to_encoder=0 with another H or integrator")
    if out["prior_from_mean"] is None:
        raise ValueError("prior_from_mean must be true or false, got None")
    if out["slot_dim"] % 2:
        raise ValueError("slot_dim must be even (q and p halves)")
    return out
