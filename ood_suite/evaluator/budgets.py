"""Budgets as data: how long each phase runs and how the runner trains.

A budget is a dict of the fields below. ``smoke`` makes a full grid job run in about a
minute on 2 CPU cores (CI), ``cpu`` runs a job in at most 2 hours on one core and learns, ``paper`` is
supplementary Table 7. Any field can be overridden on the command line
(``--set pretrain_steps=5000``); an agent's ``default_config`` may override the training
fields (not the protocol fields: every agent gets the same interaction budget).

``python -m ood_suite.evaluator.budgets`` prints the Markdown table of BENCHMARK.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping


@dataclass(frozen=True)
class Field:
    type: type
    doc: str
    kind: str               # "protocol" (fixed per budget), "train", "agent", "runtime"
    minimum: float | None = None
    optional: bool = False  # None allowed


# kind: "protocol" — phase lengths and evaluation: agents cannot override;
#       "train"    — runner mechanics an agent may tune through default_config;
#       "agent"    — generic hyperparameters the evaluator hands to the agent;
#       "runtime"  — do not change results (not part of the config hash).
FIELDS: dict[str, Field] = {
    "pretrain_steps": Field(int, "reward-free pretraining env steps (Train env)", "protocol", 0),
    "adapt_steps": Field(int, "adaptation env steps with the extrinsic reward", "protocol", 0),
    "scratch_steps": Field(int, "oracle: from-scratch env steps on the target env",
                           "protocol", 0),
    "eval_episodes": Field(int, "evaluation episodes (ood_suite.eval_seeds)", "protocol", 1),
    "episode_steps": Field(int, "episode length cap in agent steps (null: the env's own)",
                           "protocol", 1, optional=True),
    "num_envs": Field(int, "parallel envs (vector env)", "train", 1),
    "batch_size": Field(int, "replay batch B (sequences per update)", "train", 1),
    "seq_len": Field(int, "replay sequence length T", "train", 1),
    "train_ratio": Field(float, "replayed steps (B*T per update) per env step", "train", 0),
    "prefill": Field(int, "env steps of a phase before its first update", "train", 0),
    "replay_capacity": Field(int, "replay size in steps (FIFO)", "train", 1),
    "lr_world_model": Field(float, "world-model learning rate", "agent", 0),
    "lr_actor_critic": Field(float, "actor and critic learning rate", "agent", 0),
    "lr_dynamics_finetune": Field(float, "adapt mode B: dynamics fine-tuning learning rate",
                                  "agent", 0),
    "grad_clip": Field(float, "gradient clip norm", "agent", 0),
    "checkpoint_every": Field(int, "env steps between checkpoints (taken at the next "
                              "episode boundary of all envs)", "runtime", 1),
    "log_every": Field(int, "env steps between metric records (JSONL, TensorBoard)",
                       "runtime", 1),
    "replay_chunk": Field(int, "replay rows per immutable checkpoint file", "runtime", 1),
}
PROTOCOL_FIELDS = tuple(k for k, f in FIELDS.items() if f.kind == "protocol")
RUNTIME_FIELDS = tuple(k for k, f in FIELDS.items() if f.kind == "runtime")
AGENT_FIELDS = tuple(k for k, f in FIELDS.items() if f.kind == "agent")
#: fields only a learning phase reads: an evaluation reads the protocol fields and
#: num_envs (how many episodes run at once, which orders the agent's draws)
LEARNING_FIELDS = tuple(k for k, f in FIELDS.items()
                        if f.kind in ("train", "agent") and k != "num_envs")

# The budgets side by side, one row per field (FIELDS' order), one column per budget:
# - smoke: CI, a whole pretrain -> adapt -> evaluate job in about a minute on 2 cores with
#   64x64 pixels (rendering is ~22 ms a step); episodes capped at 100 steps.
# - cpu: one job in at most 2 h on one core with one torch thread (measured: BENCHMARK.md,
#   "Budgets"): 2e4 env steps of interaction, 1e4 reward-free + 1e4 adaptation, the
#   oracle's equal to both; batch and train ratio of the agents' `small` preset (16 x 32,
#   64: ~940 updates a phase; at 32, DreamerV3+RND's zero-shot Train score was 46.4 against
#   97.5 at 64, measured side by side, BENCHMARK.md). Its ~2e3 updates are ~1/200 of the
#   paper's, so it takes DreamerV2's DMC learning rates (world model 3e-4,
#   actor-critic 8e-5): at Table 7's, the same job learned too little (BENCHMARK.md).
# - paper: supplementary Table 7: 2e6 pretraining + 5e5 adaptation steps, batch 50,
#   sequence 64, lr 1e-4 (world model) / 3e-5 (actor-critic), clip 100; 1e-5 dynamics
#   fine-tuning in mode B (Algorithm 1). Not in Table 7 and chosen here: train ratio 512,
#   replay 1e6 and prefill 2500 (DreamerV3 defaults), 10 evaluation episodes, the
#   oracle's 2.5e6 steps (the same interaction as pretraining + adaptation).
# The clip is Table 7's in every budget, the learning rates in all but cpu.
_NAMES = ("smoke", "cpu", "paper")
_TABLE: dict[str, tuple[Any, ...]] = {
    #                        smoke    cpu      paper
    "pretrain_steps":       (1000,    10_000,  2_000_000),
    "adapt_steps":          (500,     10_000,  500_000),
    "scratch_steps":        (1500,    20_000,  2_500_000),
    "eval_episodes":        (2,       10,      10),
    "episode_steps":        (100,     None,    None),
    "num_envs":             (1,       2,       4),
    "batch_size":           (4,       16,      50),
    "seq_len":              (16,      32,      64),
    "train_ratio":          (8.0,     64.0,    512.0),
    "prefill":              (200,     2500,    2500),
    "replay_capacity":      (5000,    50_000,  1_000_000),
    "lr_world_model":       (1e-4,    3e-4,    1e-4),
    "lr_actor_critic":      (3e-5,    8e-5,    3e-5),
    "lr_dynamics_finetune": (1e-5,    1e-5,    1e-5),
    "grad_clip":            (100.0,   100.0,   100.0),
    "checkpoint_every":     (500,     5_000,   50_000),
    "log_every":            (250,     1_000,   10_000),
    "replay_chunk":         (1024,    1024,    1024),
}
BUDGETS: dict[str, dict[str, Any]] = {
    name: {key: row[i] for key, row in _TABLE.items()} for i, name in enumerate(_NAMES)}


class BudgetError(ValueError):
    """A bad budget name, field or value (the CLI turns it into exit code 2)."""


def check_name(name: str) -> str:
    """``name`` if it names a budget; BudgetError listing the budgets otherwise."""
    if name not in BUDGETS:
        raise BudgetError(f"unknown budget {name!r}; available: {', '.join(BUDGETS)}")
    return name


def budget(name: str) -> dict[str, Any]:
    """A copy of budget ``name``."""
    return dict(BUDGETS[check_name(name)])


def coerce(key: str, value: Any) -> Any:
    """Check and convert one budget value (e.g. from ``--set``); BudgetError if bad."""
    f = FIELDS[key]
    if value is None:
        if f.optional:
            return None
        raise BudgetError(f"{key} may not be null")
    if isinstance(value, bool):
        raise BudgetError(f"{key}={value!r}: expected a number")
    if f.type is int:
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, int):
            raise BudgetError(f"{key}={value!r}: expected an integer")
    else:
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise BudgetError(f"{key}={value!r}: expected a finite number")
        value = float(value)
    if f.minimum is not None and value < f.minimum:
        raise BudgetError(f"{key}={value!r}: must be >= {f.minimum:g}")
    return value


def validate(values: Mapping[str, Any]) -> dict[str, Any]:
    """Coerce every budget field of ``values`` (other keys pass through unchanged)."""
    out = dict(values)
    for key in FIELDS:
        if key in out:
            out[key] = coerce(key, out[key])
    return out


def markdown_table() -> str:
    """The budgets as a Markdown table (BENCHMARK.md embeds it; a test checks it)."""
    names = list(BUDGETS)
    lines = ["| field | " + " | ".join(f"`{n}`" for n in names) + " | meaning |",
             "| --- | " + " | ".join("---:" for _ in names) + " | --- |"]
    for key, f in FIELDS.items():
        cells = []
        for n in names:
            v = BUDGETS[n][key]
            if v is None:
                cells.append("env's")
            elif isinstance(v, float) and f.type is float and (v < 1e-2):
                cells.append(f"{v:.0e}".replace("e-0", "e-"))
            elif isinstance(v, float):
                cells.append(f"{v:g}")
            else:
                cells.append(f"{v:,}".replace(",", " "))
        lines.append(f"| `{key}` | " + " | ".join(cells) + f" | {f.doc} ({f.kind}) |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown_table())
