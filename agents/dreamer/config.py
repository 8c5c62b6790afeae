"""Hyperparameters of the DreamerV3 backbone and its baselines, as data.

DreamerV3 here is the 2023 version (Hafner et al., arXiv:2301.04104 v1): β_dyn 0.5,
β_rep 0.1, free bits 1.0, unimix 1 %, 255 two-hot bins, horizon 15, γ 0.997, λ 0.95,
actor entropy 3e-4, slow critic 0.02, return scale from the 5th–95th percentiles.
Learning rates and gradient clipping follow the DreamSAC paper's Table 7 (world model
1e-4, actor–critic 3e-5, clip 100; the ``cpu`` budget's rates are higher, see
ood_suite/evaluator/budgets.py); Adam eps follow DreamerV3 (1e-8 model, 1e-5
actor–critic). Table 7 names AdamW without a decay value: with weight decay 0, AdamW is
Adam, which is what we run.

Presets (model size and batch):

- ``tiny``  — CI: ~56k world-model parameters, batch 4 × 16 (the smoke budget's);
  checks wiring, not learning.
- ``small`` — this 2-core CPU: chosen so a cpu-budget run learns in hours (measured in
  bench/README.md, "DreamerV3 backbone (issue 4)").
- ``paper`` — DreamerV3's DMC-vision model (deter 512, hidden 512, CNN depth 32, 2 × 512
  MLPs, 32 × 32 latents) with Table 7's batch 50 × 64 and train ratio 512.

Budgets map to presets: ``smoke`` → tiny, ``cpu`` → small, ``paper`` → paper. The data
keys (``batch_size``, ``seq_len``, ``train_ratio``) are what the agent asks of the
evaluator's replay; the evaluator owns the loop.
"""
from __future__ import annotations

from typing import Any, Mapping

from ood_suite.evaluator.agent import job_config_keys

__all__ = ["DEFAULTS", "PRESETS", "BUDGETS", "resolve_config"]

DEFAULTS: dict[str, Any] = {
    "preset": "small",
    "defaults_preset": None,   # the preset default_config filled the size keys from
    # --- model size (overridden by the preset) ---
    "depth": 16, "deter": 256, "hidden": 256, "stoch": 32, "classes": 32,
    "units": 256, "layers": 2, "bins": 255, "unimix": 0.01,
    # --- world-model loss (DreamerV3 2023) ---
    "image_scale": 1.0, "reward_scale": 1.0, "cont_scale": 1.0,
    "beta_dyn": 0.5, "beta_rep": 0.1, "free_bits": 1.0,
    # --- behaviour (DreamerV3 2023) ---
    "imag_horizon": 15, "gamma": 1.0 - 1.0 / 333.0, "lam": 0.95, "actent": 3e-4,
    "actor_min_std": 0.1, "actor_max_std": 1.0,
    "slow_critic_fraction": 0.02, "slowreg": 1.0,
    "retnorm_decay": 0.99, "retnorm_floor": 1.0,
    # imagination starts: all B*T posterior states (None) or a random subset of that size
    "imag_starts": None,
    # --- optimisation (Table 7 learning rates and clip; DreamerV3 eps) ---
    # (names shared with the evaluator's budget fields, so ``--set`` reaches them)
    "lr_world_model": 1e-4, "lr_actor_critic": 3e-5,
    "eps_model": 1e-8, "eps_ac": 1e-5, "grad_clip": 100.0,
    # Opt B fine-tunes the dynamics at 1e-5 (Algorithm 1); the reward head, untrained
    # after reward-free pretraining, learns at lr_world_model in both adaptation options.
    "lr_dynamics_finetune": 1e-5,
    "reinit_behavior_on_adapt": True,
    # --- data the agent asks the evaluator's replay for ---
    # (the evaluator's field names; default_config overrides the budget's values)
    "batch_size": 16, "seq_len": 64, "train_ratio": 512,
    # --- reward streams ---
    # intrinsic streams to plug in (None: the agent class's own, e.g. ["rnd"])
    "streams": None,
    # per-stream weight overrides, e.g. {"rnd": 0.5}; others take intr_weight
    "stream_weights": {},
    # weight of each stream per kind of phase
    "extr_weight": 1.0,          # extrinsic stream in adapt / scratch phases
    "intr_weight": 1.0,          # each intrinsic stream in reward-free pretraining
    "scratch_intr_weight": 0.0,  # intrinsic streams while training from scratch
    # --- RND (pixels), reward / running std (supplementary §6.4) ---
    "rnd_depth": 8, "rnd_dim": 64, "rnd_lr": 1e-4, "rnd_obs_clip": 5.0,
    # --- ICM on latent features, MSE inverse loss (continuous actions) ---
    "icm_dim": 64, "icm_beta": 0.2, "icm_lr": 1e-4, "icm_scale": 1.0,
    # --- Plan2Explore: batched ensemble predicting the next stochastic state ---
    "p2e_members": 5, "p2e_units": 256, "p2e_layers": 2, "p2e_lr": 1e-4, "p2e_scale": 1.0,
    # --- runtime ---
    # "auto": CUDA when torch sees a GPU, else the CPU; or "cpu", "cuda", "cuda:N".
    # Not part of a job's key (ood_suite.evaluator.protocols.hashed_config).
    "device": "auto", "threads": None,
    # "fp32", or "bf16": autocast of the networks' matmuls and convolutions to bfloat16
    # (losses, distributions, normalisers, optimisers stay fp32). TF32 matmuls on CUDA
    # either way.
    "precision": "fp32",
}

PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {
        "depth": 4, "deter": 16, "hidden": 16, "stoch": 4, "classes": 4,
        "units": 16, "layers": 1, "batch_size": 4, "seq_len": 16, "train_ratio": 8,
        "rnd_depth": 4, "rnd_dim": 8, "icm_dim": 8, "p2e_members": 3, "p2e_units": 16,
        "p2e_layers": 1, "imag_starts": None,
    },
    "small": {
        "depth": 16, "deter": 256, "hidden": 256, "stoch": 32, "classes": 32,
        "units": 256, "layers": 2, "batch_size": 16, "seq_len": 32, "train_ratio": 64,
        "rnd_depth": 8, "rnd_dim": 64, "icm_dim": 64, "p2e_members": 5, "p2e_units": 256,
        "p2e_layers": 2, "imag_starts": 256,
    },
    "paper": {
        "depth": 32, "deter": 512, "hidden": 512, "stoch": 32, "classes": 32,
        "units": 512, "layers": 2, "batch_size": 50, "seq_len": 64, "train_ratio": 512,
        "rnd_depth": 32, "rnd_dim": 128, "icm_dim": 128, "p2e_members": 8, "p2e_units": 512,
        "p2e_layers": 2, "imag_starts": None,
    },
}

BUDGETS: dict[str, str] = {"smoke": "tiny", "cpu": "small", "paper": "paper"}

#: what the evaluator's replay reads (kept as given, whatever the preset)
DATA_KEYS = ("batch_size", "seq_len", "train_ratio")


def _kind(value: Any) -> str | None:
    """The JSON kind an override must keep: a number's may not be a bool or a string."""
    if value is None:
        return None
    if isinstance(value, bool):
        return "true or false"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (list, tuple)):
        return "a list"
    if isinstance(value, Mapping):
        return "an object"
    return None


def _check_types(config: Mapping[str, Any], base: Mapping[str, Any], label: str) -> None:
    """An override keeps its default's kind (``--set`` values are JSON: ``"5"`` is a
    string, ``5`` and ``5.0`` numbers, ``true`` a bool); ``null`` is left to the key's own
    checks, and a key whose default is ``null`` takes any value."""
    for key, value in config.items():
        want, got = _kind(base.get(key)), _kind(value)
        if want is None or got is None or want == got:
            continue
        raise ValueError(f"{label} config {key!r} must be {want} (its default is "
                         f"{base[key]!r}), got {value!r}")


def resolve_config(config: Mapping[str, Any] | None = None, budget: str | None = None, *,
                   defaults: Mapping[str, Any] | None = None,
                   presets: Mapping[str, Mapping[str, Any]] | None = None,
                   budgets: Mapping[str, str] | None = None,
                   label: str = "DreamerV3") -> dict[str, Any]:
    """DEFAULTS ← preset (the config's, else the budget's) ← the config's own keys.

    The evaluator hands the agent the job's whole config (its budget fields merged with
    :meth:`default_config` and ``--set`` overrides): the fields we share by name
    (``batch_size``, ``seq_len``, ``train_ratio``, ``lr_world_model``,
    ``lr_actor_critic``, ``lr_dynamics_finetune``, ``grad_clip``) are read, its other
    fields are kept but unused. Any other unknown key raises, so a typo in an override
    is an error rather than a silent no-op.

    ``--set preset=tiny`` on a budget whose defaults are another preset: the config then
    holds that other preset's size values (from ``default_config``, marked by
    ``defaults_preset``); a size value still equal to the marked preset's is taken from
    the requested preset instead, one that differs was set on purpose and is kept.
    """
    defaults = DEFAULTS if defaults is None else defaults
    presets = PRESETS if presets is None else presets
    budgets = BUDGETS if budgets is None else budgets
    config = dict(config or {})
    unknown = sorted(set(config) - set(defaults) - job_config_keys())
    if unknown:
        raise ValueError(f"unknown {label} config keys: {unknown}")
    if budget is not None and budget not in budgets:
        raise ValueError(f"unknown budget {budget!r}; expected one of {sorted(budgets)}")
    preset = config.get("preset") or budgets.get(budget or "", defaults["preset"])
    if preset not in presets:
        raise ValueError(f"unknown preset {preset!r}; expected one of {sorted(presets)}")
    origin = config.get("defaults_preset")
    if origin in presets and origin != preset:
        for key in presets[preset]:
            if key not in DATA_KEYS and key in config and config[key] == presets[origin][key]:
                del config[key]
    out = dict(defaults)
    out.update(presets[preset])
    _check_types(config, out, label)
    out.update(config)
    out["preset"] = preset
    out["defaults_preset"] = preset
    return out
