"""Device discipline of an update, checkable on a machine without a GPU.

:class:`DeviceDiscipline` is a torch function mode that watches every torch call made
directly by the agents' own code (``agents/``; calls from torch's internals or other
libraries, e.g. kornia, are not ours to judge) and records:

- **host synchronisations**: ``.item()``, ``.tolist()``, ``.cpu()``, ``.numpy()`` and
  ``bool``/``float``/``int`` of a tensor. On a GPU each one waits for the device to
  drain its queue; inside an update they serialise the host and the device.
- **factories that do not name the device** (``torch.zeros``, ``randn``, ``randint``,
  ``arange``, ``tensor``, ...): without ``device=`` they make a CPU tensor whatever the
  agent's device, a bug that a CPU-only run never shows.
- **random draws whose generator lives on another device** than the tensor they make
  (``torch.randint(..., generator=g)`` with a CUDA ``g`` raises on a GPU only).

A factory given the literal ``device="cpu"`` makes a host tensor on purpose (e.g. seeds
for a library that draws on the host); reading it back is not a synchronisation.

The same mode runs on a GPU (``bench/gpu_check.py``), where it checks the real device.
"""
from __future__ import annotations

import os
import sys
import weakref
from typing import Any

import torch
from torch.overrides import TorchFunctionMode

__all__ = ["DeviceDiscipline"]

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))     # .../agents
_TORCH = os.path.dirname(os.path.abspath(torch.__file__))
_HERE = os.path.abspath(__file__)
#: torch's own files that only forward a call to the mode (skipped to find the caller)
_FORWARDERS = tuple(os.path.join(_TORCH, p) for p in (
    "overrides.py", "_tensor.py", "functional.py", os.path.join("nn", "functional.py"),
    os.path.join("utils", "_device.py"), "_jit_internal.py"))

_SYNCS = {torch.Tensor.item: "item()", torch.Tensor.tolist: "tolist()",
          torch.Tensor.cpu: "cpu()", torch.Tensor.numpy: "numpy()",
          torch.Tensor.__bool__: "bool()", torch.Tensor.__float__: "float()",
          torch.Tensor.__int__: "int()", torch.Tensor.__index__: "index()"}
_FACTORIES = {torch.zeros, torch.ones, torch.empty, torch.full, torch.rand, torch.randn,
              torch.randint, torch.randperm, torch.arange, torch.linspace, torch.eye,
              torch.tensor, torch.as_tensor, torch.scalar_tensor, torch.normal}


def _same(a: torch.device, b: torch.device) -> bool:
    return a.type == b.type and (a.index is None or b.index is None or a.index == b.index)


class DeviceDiscipline(TorchFunctionMode):
    """``with DeviceDiscipline(device) as d: agent._update(...)``; then ``d.problems``."""

    def __init__(self, device: torch.device | str, root: str = _ROOT):
        super().__init__()
        self.device = torch.device(device)
        self.root = os.path.abspath(root) + os.sep
        self.syncs: list[str] = []
        self.misplaced: list[str] = []
        self._host: set[int] = set()      # ids of live tensors made on the host on purpose

    @property
    def problems(self) -> list[str]:
        return self.syncs + self.misplaced

    def _caller(self) -> str | None:
        """``file:line`` of the agents' code that made this call, or None if not ours."""
        frame = sys._getframe(2)
        while frame is not None:
            path = os.path.abspath(frame.f_code.co_filename)
            if path.startswith(_FORWARDERS) or path == _HERE:
                frame = frame.f_back
                continue
            if path.startswith(self.root):
                return f"{os.path.relpath(path, os.path.dirname(self.root))}:{frame.f_lineno}"
            return None
        return None

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        where = self._caller() if (func in _SYNCS or func in _FACTORIES
                                   or "generator" in kwargs) else None
        if where is not None and func in _SYNCS:
            if not (args and isinstance(args[0], torch.Tensor) and id(args[0]) in self._host):
                self.syncs.append(f"{where}: host sync {_SYNCS[func]}")
            return func(*args, **kwargs)
        out = func(*args, **kwargs)
        if where is not None:
            if kwargs.get("device") == "cpu" and isinstance(out, torch.Tensor):
                # a literal "cpu": made on the host on purpose
                self._host.add(id(out))
                weakref.finalize(out, self._host.discard, id(out))
            else:
                self._check(func, args, kwargs, where)
        return out

    def _check(self, func, args: tuple, kwargs: dict[str, Any], where: str) -> None:
        name = getattr(func, "__name__", str(func))
        device = kwargs.get("device")
        if func in _FACTORIES:
            inherits = func is torch.as_tensor and args and isinstance(args[0], torch.Tensor)
            if device is None and not inherits:
                self.misplaced.append(f"{where}: torch.{name} without device=")
            elif device is not None and not _same(torch.device(device), self.device):
                self.misplaced.append(f"{where}: torch.{name} on {device}, "
                                      f"not the agent's {self.device}")
        gen = kwargs.get("generator")
        if gen is not None:
            target = (torch.device(device) if device is not None else
                      next((a.device for a in args if isinstance(a, torch.Tensor)),
                           torch.device("cpu")))
            if not _same(gen.device, target):
                self.misplaced.append(f"{where}: torch.{name} draws on {target} from a "
                                      f"{gen.device} generator")
