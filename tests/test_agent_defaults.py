"""A changed default needs a version bump: the job key hashes only the settings that depart
from an agent's defaults (BENCHMARK.md, "Results"), so the defaults are pinned here per
agent version. Adding a setting is allowed (its default must keep the behaviour); changing
the value of a pinned one without bumping the agent's ``version`` fails.

After a deliberate change (and its version bump): ``python tests/test_agent_defaults.py``
re-pins tests/agent_defaults.json.
"""
from __future__ import annotations

import json
import os
import sys

import pytest

from ood_suite.evaluator import budgets, registry
from ood_suite.evaluator.protocols import resolve_config

PINS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "agent_defaults.json")
AGENTS = ("random", "dreamerv3", "oracle", "dreamerv3-rnd", "dreamerv3-icm", "dreamerv3-p2e",
          "dreamsac")


def current() -> dict:
    out = {}
    for name in AGENTS:
        cls = registry.load(name)
        out[name] = {"version": str(getattr(cls, "version", "0")),
                     "defaults": {b: json.loads(json.dumps(resolve_config(cls, b), default=str))
                                  for b in budgets.BUDGETS}}
    return out


@pytest.mark.parametrize("agent", AGENTS)
def test_defaults_change_only_with_a_version_bump(agent):
    pinned = json.load(open(PINS))[agent]
    now = current()[agent]
    assert now["version"] == pinned["version"], (
        f"{agent} is version {now['version']}, pinned {pinned['version']}: re-pin with "
        f"`python tests/test_agent_defaults.py`")
    for budget, cfg in pinned["defaults"].items():
        # a budget's own fields are not the agent's: every job key holds them, so a budget
        # that changes makes new keys by itself (BENCHMARK.md, "Budgets")
        changed = {k: (v, now["defaults"][budget].get(k, "<removed>"))
                   for k, v in cfg.items() if k not in budgets.FIELDS
                   and now["defaults"][budget].get(k, "<removed>") != v}
        assert not changed, (f"{agent} ({budget}): defaults changed without a version bump "
                             f"(old, new): {changed} — bump {agent}'s version, then re-pin")


if __name__ == "__main__":
    with open(PINS, "w") as f:
        json.dump(current(), f, indent=1, sort_keys=True)
        f.write("\n")
    print(f"pinned the defaults of {len(AGENTS)} agents in {PINS}", file=sys.stderr)
