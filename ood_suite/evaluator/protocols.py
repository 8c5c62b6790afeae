"""The protocols of the benchmark (supplementary Algorithm 1 and §8.1) and job resolution.

A job is (agent, target env, protocol, budget, seed, overrides). Its protocol expands
into stages, each a phase run on one env:

==============  ===========================================================  ==========
protocol        stages                                                       reward
==============  ===========================================================  ==========
zeroshot-a      pretrain(Train) -> adapt_a(Train) -> evaluate(target)        adapt only
zeroshot-b      pretrain(Train) -> adapt_b(Train) -> evaluate(target)        adapt only
fewshot-a       pretrain(Train) -> adapt_a(target) -> evaluate(target)       adapt only
fewshot-b       pretrain(Train) -> adapt_b(target) -> evaluate(target)       adapt only
oracle          scratch(target) -> evaluate(target)                          scratch
evaluate        evaluate(target)                                             none
==============  ===========================================================  ==========

``evaluate`` runs no learning stage: it scores an agent as it comes (a pretrained policy,
``--agent pretrained``; the random floor).

"Train" is the target's training counterpart in the catalog (``DistTrain`` for both envs
of the Dist axis); an env outside the catalog is its own Train env. Aliases: ``zeroshot``
= ``zeroshot-a`` (adaptation on Train is in-distribution: mode A), ``fewshot`` =
``fewshot-b`` (adaptation on the shifted env: mode B), ``scratch`` = ``oracle``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from dataclasses import dataclass, field
from typing import Any, Mapping

from ood_suite import catalog
from ood_suite.evaluator import budgets as B
from ood_suite.evaluator.agent import (ADAPT_A, ADAPT_B, EVALUATE, PRETRAIN, SCRATCH)

#: bump when the evaluator changes what a job computes (part of the code version)
EVALUATOR_VERSION = "1"


@dataclass(frozen=True)
class Protocol:
    name: str
    stages: tuple[tuple[str, str], ...]   # (phase, "train" | "target")
    summary: str


PROTOCOLS: dict[str, Protocol] = {p.name: p for p in (
    Protocol("zeroshot-a", ((PRETRAIN, "train"), (ADAPT_A, "train"), (EVALUATE, "target")),
             "reward-free pretraining and mode-A adaptation on Train; evaluated on the "
             "target, never seen"),
    Protocol("zeroshot-b", ((PRETRAIN, "train"), (ADAPT_B, "train"), (EVALUATE, "target")),
             "reward-free pretraining and mode-B adaptation on Train; evaluated on the "
             "target, never seen"),
    Protocol("fewshot-a", ((PRETRAIN, "train"), (ADAPT_A, "target"), (EVALUATE, "target")),
             "reward-free pretraining on Train; mode-A adaptation on the target; "
             "evaluated on the target"),
    Protocol("fewshot-b", ((PRETRAIN, "train"), (ADAPT_B, "target"), (EVALUATE, "target")),
             "reward-free pretraining on Train; mode-B adaptation on the target; "
             "evaluated on the target"),
    Protocol("oracle", ((SCRATCH, "target"), (EVALUATE, "target")),
             "trained from scratch on the target with its reward (upper bound, §8.1)"),
    Protocol("evaluate", ((EVALUATE, "target"),),
             "no learning: the agent as it comes (e.g. pretrained weights) on the target"),
)}
ALIASES = {"zeroshot": "zeroshot-a", "fewshot": "fewshot-b", "scratch": "oracle"}

_STEPS_FIELD = {PRETRAIN: "pretrain_steps", ADAPT_A: "adapt_steps", ADAPT_B: "adapt_steps",
                SCRATCH: "scratch_steps", EVALUATE: "eval_episodes"}
#: budget fields a job uses only as the lengths of its stages (which its key holds): the
#: oracle's key does not move when the budget's pretraining is resized, nor random's
STAGE_FIELDS = tuple(dict.fromkeys(_STEPS_FIELD.values()))


class ConfigError(ValueError):
    """Bad protocol, override or env (the CLI turns it into exit code 2)."""


def canonical_protocol(name: str) -> str:
    name = ALIASES.get(name, name)
    if name not in PROTOCOLS:
        have = ", ".join(list(PROTOCOLS) + [f"{a} (={t})" for a, t in ALIASES.items()])
        raise ConfigError(f"unknown protocol {name!r}; available: {have}")
    return name


def train_env_of(env_id: str) -> str:
    """The env an agent trains on before facing ``env_id`` (itself outside the catalog)."""
    try:
        return catalog.entry(env_id).train_id
    except KeyError:
        return env_id


@dataclass(frozen=True)
class Stage:
    phase: str
    env_id: str
    steps: int      # env steps (agent steps summed over envs); episodes for EVALUATE
    rewarded: bool  # batches carry the extrinsic reward

    def as_dict(self) -> dict[str, Any]:
        return {"phase": self.phase, "env": self.env_id, "steps": self.steps,
                "rewarded": self.rewarded}


def plan(protocol: str, env_id: str, config: Mapping[str, Any]) -> list[Stage]:
    """The stages of ``protocol`` for target ``env_id`` (learning stages of 0 steps dropped)."""
    proto = PROTOCOLS[canonical_protocol(protocol)]
    train = train_env_of(env_id)
    out = []
    for phase, where in proto.stages:
        steps = int(config[_STEPS_FIELD[phase]])
        if steps == 0 and phase != EVALUATE:
            continue
        out.append(Stage(phase, train if where == "train" else env_id, steps,
                         rewarded=phase not in (PRETRAIN, EVALUATE)))
    return out


def parse_value(text: str) -> Any:
    """A ``--set`` value: a JSON literal (number, true/false, null, list, dict) or a string."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def parse_overrides(items: list[str] | None) -> tuple[tuple[str, Any], ...]:
    out = []
    for item in items or []:
        key, sep, val = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"bad --set {item!r}; expected KEY=VALUE")
        out.append((key.strip(), parse_value(val.strip())))
    return tuple(out)


def resolve_config(agent_cls: type, budget: str, overrides: tuple[tuple[str, Any], ...] = (),
                   *, prepare: bool = True) -> dict[str, Any]:
    """Budget < agent's ``default_config(budget)`` < command-line overrides (then the
    agent's ``prepare_config``, unless ``prepare`` is False: the bare defaults a job's key
    is measured against)."""
    cfg = B.budget(budget)
    agent_cfg = dict(agent_cls.default_config(budget) or {})
    bad = sorted(set(agent_cfg) & set(B.PROTOCOL_FIELDS))
    if bad:
        raise ConfigError(f"agent {agent_cls.__name__}.default_config may not set the "
                          f"protocol fields {', '.join(bad)}")
    cfg.update(agent_cfg)
    cfg.setdefault("obs_mode", getattr(agent_cls, "obs_mode", "pixels"))
    cfg.setdefault("env_kwargs", {})
    for key, value in overrides:
        # target_env_kwargs is only in a config that sets it (no default), so the config
        # hash of every job without it is what it was before the key existed
        if key not in cfg and key != "target_env_kwargs":
            raise ConfigError(f"unknown setting {key!r}; budget fields: "
                              f"{', '.join(B.FIELDS)}; also obs_mode, env_kwargs, "
                              f"target_env_kwargs and the agent's: "
                              f"{', '.join(sorted(set(agent_cfg))) or 'none'}")
        cfg[key] = value
    try:
        cfg = B.validate(cfg)
    except B.BudgetError as e:
        raise ConfigError(str(e)) from None
    hook = getattr(agent_cls, "prepare_config", None) if prepare else None
    if hook is not None:
        try:
            cfg = dict(hook(cfg))
        except ValueError as e:  # e.g. a missing weights file: a usage error, not a job's
            raise ConfigError(f"agent {agent_cls.__name__}: {e}") from None
    if cfg["obs_mode"] not in ("pixels", "state", "both"):
        raise ConfigError(f"obs_mode={cfg['obs_mode']!r}; valid: pixels, state, both")
    if not isinstance(cfg["env_kwargs"], dict):
        raise ConfigError("env_kwargs must be a JSON object, e.g. env_kwargs='{\"size\": 64}'")
    if not isinstance(cfg.get("target_env_kwargs", {}), dict):
        raise ConfigError("target_env_kwargs must be a JSON object, e.g. "
                          "target_env_kwargs='{\"gravity_scale\": 1.25}'")
    return cfg


#: agent settings that choose where a job is computed, not what: never part of its key
RUNTIME_AGENT_KEYS = ("device", "threads")


def hashed_config(config: Mapping[str, Any],
                  defaults: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The part of a config that identifies a job's results (beside its stages).

    Runtime fields are dropped, and the stage lengths (:data:`STAGE_FIELDS`: the key holds
    the stages the job runs, so a phase it does not run cannot move it). With
    ``defaults`` (the agent's resolved config for the budget, no overrides), agent
    settings equal to their default are dropped too: the defaults are the agent's code,
    which its ``version`` identifies, so a setting added with a behaviour-preserving
    default (or ``device="auto"``) keeps every stored result's key. The budget's other
    fields are always kept: a budget whose numbers change makes other results under the
    same name.
    """
    return {k: v for k, v in config.items()
            if k not in B.RUNTIME_FIELDS and k not in RUNTIME_AGENT_KEYS
            and k not in STAGE_FIELDS
            and (defaults is None or k in B.FIELDS or k not in defaults or defaults[k] != v)}


def config_hash(agent_cls: type, budget: str, config: Mapping[str, Any],
                stages: list[Mapping[str, Any]], target: str) -> str:
    """A job's key from what it computes: its config against the agent's defaults for the
    budget (without the learning fields where no stage learns), its stages and the
    agent's import path (archived rows are re-keyed with it, so a change of this rule
    never strands a committed result)."""
    defaults = resolve_config(agent_cls, budget, prepare=False)
    hashed = hashed_config(config, defaults)
    if all(s["phase"] == EVALUATE for s in stages):
        # no learning stage: the budget's learning fields cannot move the result, so a
        # new train ratio or learning rate does not re-key the random floor's scores
        hashed = {k: v for k, v in hashed.items() if k not in B.LEARNING_FIELDS}
    return digest({"config": hashed, "stages": list(stages), "agent_target": target})


def digest(obj: Any, n: int = 16) -> str:
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:n]


def code_version(agent_cls: type) -> str:
    import ood_suite
    return (f"ood_suite {ood_suite.__version__}; evaluator {EVALUATOR_VERSION}; "
            f"agent {getattr(agent_cls, 'version', '0')}")


@dataclass(frozen=True)
class JobRequest:
    """What the user asks for; :func:`resolve` turns it into a :class:`Job`."""
    agent: str
    env_id: str
    protocol: str
    budget: str
    seed: int
    overrides: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class Job:
    request: JobRequest
    agent_target: str
    protocol: str
    config: Mapping[str, Any]
    stages: tuple[Stage, ...]
    code_version: str
    config_hash: str

    @property
    def key(self) -> tuple:
        s = self.request
        return (s.agent, s.env_id, self.protocol, s.budget, s.seed, self.code_version,
                self.config_hash)

    @property
    def key_str(self) -> str:
        return digest(list(self.key), 20)

    @property
    def dirname(self) -> str:
        safe = lambda t: re.sub(r"[^A-Za-z0-9_.-]+", "_", t)  # noqa: E731
        s = self.request
        return (f"{safe(s.agent)}/{safe(s.env_id)}/"
                f"{self.protocol}-{s.budget}-s{s.seed}-{self.key_str[:12]}")

    def to_dict(self) -> dict[str, Any]:
        return {"agent": self.request.agent, "env": self.request.env_id, "protocol": self.protocol,
                "budget": self.request.budget, "seed": self.request.seed,
                "overrides": [list(kv) for kv in self.request.overrides],
                "agent_target": self.agent_target, "config": dict(self.config),
                "stages": [s.as_dict() for s in self.stages],
                "code_version": self.code_version, "config_hash": self.config_hash}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Job":
        request = JobRequest(d["agent"], d["env"], d["protocol"], d["budget"], int(d["seed"]),
                       tuple((k, v) for k, v in d["overrides"]))
        stages = tuple(Stage(s["phase"], s["env"], int(s["steps"]), bool(s["rewarded"]))
                       for s in d["stages"])
        return cls(request, d["agent_target"], d["protocol"], dict(d["config"]), stages,
                   d["code_version"], d["config_hash"])


def resolve(request: JobRequest, agent_cls: type | None = None) -> Job:
    """Resolve a request: agent class, config, stages, code version and config hash."""
    from ood_suite.evaluator import registry
    module, bare = catalog.split_module(request.env_id)
    if module == "ood_suite":   # the same env as the bare ID: the same job
        request = dataclasses.replace(request, env_id=bare)
    target = registry.target_of(request.agent)
    if agent_cls is None:
        agent_cls = registry.load(request.agent)
    protocol = canonical_protocol(request.protocol)
    if not isinstance(request.seed, int) or request.seed < 0:
        raise ConfigError(f"seed {request.seed!r}: expected an integer >= 0")
    config = resolve_config(agent_cls, request.budget, request.overrides)
    stages = tuple(plan(protocol, request.env_id, config))
    chash = config_hash(agent_cls, request.budget, config, [s.as_dict() for s in stages], target)
    return Job(request, target, protocol, config, stages, code_version(agent_cls), chash)
