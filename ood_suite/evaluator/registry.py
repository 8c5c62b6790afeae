"""Finding agents: the ``ood_suite.agents`` entry-point group, or ``module:Class``.

ood_suite never imports the top-level ``agents`` package by name; the reference agents
are found through the entry points that pyproject.toml declares, exactly like a
third-party agent.
"""
from __future__ import annotations

import importlib
import importlib.metadata as md
import sys
from dataclasses import dataclass

from ood_suite.evaluator.agent import Agent

GROUP = "ood_suite.agents"


class AgentNotFound(LookupError):
    """An unknown or broken agent name (the CLI turns it into exit code 2)."""


@dataclass(frozen=True)
class AgentInfo:
    name: str
    target: str        # "module:Class"
    summary: str       # first docstring line, or the load error
    default_protocol: str | None
    ok: bool


def _entry_points() -> dict[str, md.EntryPoint]:
    eps: dict[str, md.EntryPoint] = {}
    for ep in md.entry_points(group=GROUP):
        eps.setdefault(ep.name, ep)
    return eps


def available() -> list[str]:
    """Names registered under the entry-point group, sorted."""
    return sorted(_entry_points())


def _shadow_hint(module: str, err: BaseException) -> str:
    """Explain a top-level package shadowed by another installed one (e.g. ``agents``)."""
    top = module.split(".")[0]
    mod = sys.modules.get(top)
    if mod is None:
        try:
            mod = importlib.import_module(top)
        except Exception:
            return ""
    where = getattr(mod, "__file__", None) or list(getattr(mod, "__path__", []) or ["?"])[0]
    return (f" (the top-level package {top!r} resolves to {where}; if that is not the "
            f"ood-suite checkout, another installed package named {top!r} shadows it)")


def _import_target(target: str) -> type:
    module, _, qual = target.partition(":")
    if not module or not qual:
        raise AgentNotFound(f"bad agent target {target!r}; expected module:Class")
    try:
        obj = importlib.import_module(module)
    except ModuleNotFoundError as e:
        hint = _shadow_hint(module, e) if e.name and e.name != module.split(".")[0] else ""
        raise AgentNotFound(f"cannot import {module!r} for agent {target!r}: {e}{hint}") from None
    except Exception as e:  # an agent module that raises on import
        raise AgentNotFound(f"importing {module!r} for agent {target!r} failed: "
                            f"{type(e).__name__}: {e}") from None
    for part in qual.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise AgentNotFound(f"{module!r} has no attribute {qual!r} (agent {target!r})"
                                ) from None
    if not (isinstance(obj, type) and issubclass(obj, Agent)):
        raise AgentNotFound(f"{target!r} is not a subclass of ood_suite.evaluator.Agent")
    return obj


def target_of(name: str) -> str:
    """``module:Class`` of an agent name (a ``module:Class`` string is returned as is)."""
    if ":" in name:
        return name
    eps = _entry_points()
    if name not in eps:
        have = ", ".join(sorted(eps)) or "none installed"
        raise AgentNotFound(f"unknown agent {name!r}; available: {have} "
                            f"(or give module:Class)")
    return eps[name].value


def load(name: str) -> type:
    """The agent class for a registry name or a ``module:Class`` string."""
    return _import_target(target_of(name))


def describe() -> list[AgentInfo]:
    """Every installed agent, loaded (a broken one is listed with its error)."""
    out = []
    for name, ep in sorted(_entry_points().items()):
        try:
            cls = _import_target(ep.value)
            doc = (cls.__doc__ or "").strip().splitlines()
            out.append(AgentInfo(name, ep.value, doc[0] if doc else "",
                                 getattr(cls, "default_protocol", None), True))
        except AgentNotFound as e:
            out.append(AgentInfo(name, ep.value, f"broken: {e}", None, False))
    return out
