"""Where and at which precision a torch agent runs: ``device`` and ``precision`` config keys.

- ``device``: ``"auto"`` (the default) is CUDA when torch sees a GPU, else the CPU;
  ``"cpu"``, ``"cuda"`` or ``"cuda:N"`` force one. A worker that the evaluator's backends
  pinned to one GPU (``CUDA_VISIBLE_DEVICES``) sees it as ``cuda:0``.
- ``precision``: ``"fp32"`` (the default) or ``"bf16"``: :func:`autocast` runs the
  networks' matmuls and convolutions in bfloat16 (torch's autocast op lists keep
  reductions, softmax and losses in fp32); code that must stay fp32 (the Hamiltonian, ΔH)
  opens :func:`full_precision`. On CUDA, fp32 matmuls may use TF32 either way.
"""
from __future__ import annotations

import contextlib

import torch

__all__ = ["PRECISIONS", "resolve_device", "autocast", "full_precision"]

PRECISIONS = ("fp32", "bf16")


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``"auto"``/None → cuda if available else cpu; anything else is checked, not guessed."""
    if device is None or str(device) == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError(f"device={device!r} but torch sees no CUDA device "
                               "(use device=auto or device=cpu)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise RuntimeError(f"device={device!r} but only {torch.cuda.device_count()} CUDA "
                               "device(s) are visible")
        torch.set_float32_matmul_precision("high")   # TF32 matmuls (Ampere and later)
        torch.backends.cudnn.allow_tf32 = True
    return dev


def autocast(device: torch.device, precision: str):
    """The context the agent's update runs in: bf16 autocast, or nothing for fp32."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r}; expected one of {PRECISIONS}")
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def full_precision(device_type: str):
    """A region that autocast does not reach (cast its inputs with ``.float()``)."""
    return torch.autocast(device_type=device_type, enabled=False)
