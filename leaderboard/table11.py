"""Table 11 (§10.1): training time per step and peak memory, DreamSAC relative to DreamerV3.

One measurement job measures every listed agent in the same run, alternating between the
agents for ``ROUNDS`` rounds (A B A B: a shared machine's drifting load reaches both), on
the same synthetic replay batch shape (the budget's ``batch_size`` x ``seq_len`` of
64x64x3 pixels, a 6-d action — WalkerWalk's): each agent is built with its own
``default_config(budget)`` in a fresh ``spawn`` process, trained ``warmup`` updates
untimed, then ``updates`` timed updates in the ``scratch`` phase (extrinsic reward, the
same phase for both). Peak memory: CUDA ``max_memory_allocated`` where the agent runs on
a GPU, else the process's peak resident set (VmHWM) minus its resident set before the
agent was built (CPU RAM, not the paper's GPU memory: the header says which). The paper
measured on one A100 at its paper budget; ours runs on the machine that makes the table.

If ``dreamsac`` is not installed the job measures DreamerV3 alone and the ratio rows say
missing; once it is installed the agent list — hence the config hash — changes, and the
next run measures both together.
"""
from __future__ import annotations

import os
import time
from typing import Any, Mapping

from leaderboard import render as R
from leaderboard.common import Context, no_cells, paper_lookup
from leaderboard.grid import Measurement, agent_unavailable, run_in_fresh_process

NAME = "table11"
TITLE = "Table 11 — training time per step and peak memory relative to DreamerV3"
REFERENCE = "dreamerv3"
AGENTS = ("dreamerv3", "dreamsac")
LABELS = {"dreamerv3": "DreamerV3", "dreamsac": "DreamSAC"}
UPDATES = {"smoke": 10, "cpu": 5, "paper": 20}
#: each agent is measured this many times, alternating (A B A B): drift of a shared
#: machine's load then reaches every agent alike
ROUNDS = 2


def _vm(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return float(line.split()[1]) / 1024.0  # kB -> MiB
    return float("nan")


def measure_one(config: Mapping[str, Any]) -> dict[str, Any]:
    """Step time and peak memory of one agent (run in a fresh process)."""
    import gymnasium as gym
    import numpy as np
    from ood_suite.evaluator import SCRATCH, registry
    from ood_suite.evaluator import protocols as P
    cls = registry.load(config["agent"])
    cfg = P.resolve_config(cls, config["budget"])
    if config.get("device", "auto") == "auto":    # measure on the GPU of the machine, if any
        import torch
        cfg = {**cfg, "device": "cuda" if torch.cuda.is_available() else "cpu"}
    b, t = int(cfg["batch_size"]), int(cfg["seq_len"])
    obs_space = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    act_space = gym.spaces.Box(-1.0, 1.0, (int(config["action_dim"]),), np.float32)
    rng = np.random.default_rng(int(config["seed"]))
    batch = {"obs": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
             "action": rng.uniform(-1, 1, (b, t, act_space.shape[0])).astype(np.float32),
             "reward": rng.uniform(0, 1, (b, t)).astype(np.float32),
             "is_first": np.zeros((b, t), bool), "is_terminal": np.zeros((b, t), bool),
             "is_last": np.zeros((b, t), bool)}
    batch["is_first"][:, 0] = True
    rss0 = _vm("VmRSS")
    agent = cls(obs_space, act_space, cfg, int(config["seed"]))
    agent.begin_phase(SCRATCH, total_steps=10**6, env_id="synthetic", num_envs=1, stage=0,
                      rewarded=True)
    import torch   # the measured agents are torch agents (AGENTS: the measurement requires them)
    cuda = torch.cuda.is_available() and str(getattr(agent, "device", "cpu")).startswith("cuda")
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    for _ in range(int(config["warmup"])):
        agent.train(batch)
    times = []
    for _ in range(int(config["updates"])):
        if cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        agent.train(batch)
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    out = {"agent": config["agent"], "s_per_update": float(np.median(times)),
           "s_per_update_all": times, "batch": [b, t], "threads": os.cpu_count()}
    if cuda:
        out.update(memory_kind="cuda max_memory_allocated",
                   peak_mib=torch.cuda.max_memory_allocated() / 2**20)
    else:
        out.update(memory_kind="CPU peak RSS above the pre-build RSS",
                   peak_mib=_vm("VmHWM") - rss0)
    return out


def measure(config: Mapping[str, Any]) -> dict[str, Any]:
    """Every agent of ``config['agents']`` measured in one run: ``rounds`` children each,
    alternating between agents; times pooled (median), memory the largest peak."""
    runs: dict[str, list] = {a: [] for a in config["agents"]}
    for _ in range(int(config.get("rounds", 1))):
        for a in config["agents"]:
            runs[a].append(run_in_fresh_process("leaderboard.table11:measure_one",
                                                {**config, "agent": a}))
    import numpy as np
    per = {}
    for a, rs in runs.items():
        times = [t for r in rs for t in r["s_per_update_all"]]
        if len({(r["memory_kind"], tuple(r["batch"])) for r in rs}) != 1:
            raise RuntimeError(f"{a}: rounds measured unlike each other: {rs}")
        per[a] = {**rs[0], "s_per_update_all": times, "s_per_update": float(np.median(times)),
                  "peak_mib": max(r["peak_mib"] for r in rs), "rounds": len(rs)}
    import platform
    machine = f"{platform.machine()}, {os.cpu_count()} CPUs"
    import torch
    if torch.cuda.is_available():
        machine += f", {torch.cuda.get_device_name(0)}"
    return {"agents": per, "machine": machine,
            "updates": config["updates"]}


cells = no_cells     # measurements only: no evaluator job


def measurements(ctx: Context, resolved) -> list[Measurement]:
    agents = [a for a in AGENTS if agent_unavailable(a) is None]
    if REFERENCE not in agents:
        agents = [REFERENCE]   # unavailable: the job is reported as such, never run
    cfg = {"budget": ctx.budget, "agents": agents, "action_dim": 6, "seed": 0,
           "warmup": 2, "updates": UPDATES.get(ctx.budget, 5), "device": "auto",
           "rounds": ROUNDS}
    return [Measurement(NAME, "step_time_memory", "leaderboard.table11:measure", ctx.budget,
                        0, cfg, tuple(agents))]


def _incomparable(d: Mapping[str, Any], ref: Mapping[str, Any]) -> str | None:
    """Why an agent's figures cannot be divided by the reference's (None: they can)."""
    if d.get("memory_kind") != ref.get("memory_kind") or d.get("batch") != ref.get("batch"):
        return (f"measured unlike {REFERENCE} ({d.get('memory_kind')}, batch {d.get('batch')}"
                f" vs {ref.get('memory_kind')}, batch {ref.get('batch')})")
    if not ref.get("peak_mib", 0) > 0 or not ref.get("s_per_update", 0) > 0:
        return f"{REFERENCE}'s peak memory or step time measured as 0"
    return None


def render(ctx: Context, resolved, measurements_: list[Measurement]) -> R.TableOutput:
    m = measurements_[0]
    why = m.unavailable()
    row = None if why else ctx.mstore.get(m.key)
    res = (row or {}).get("result") if row and row["status"] == "done" else None
    if why:
        reason = why
    elif row is None:
        reason = "not measured yet"
    elif row["status"] != "done":
        reason = f"measurement {row['status']}: {str(row.get('error') or '').strip()[-160:]}"
    else:
        reason = None
    per = (res or {}).get("agents", {})
    ref = per.get(REFERENCE)
    headers = ["method", "training time / step (ours, ratio)", "paper: Table 11 (§10.1)",
               "peak memory (ours, ratio)", "paper: Table 11 (§10.1)", "ours, absolute"]
    body, ratios = [], {}
    for a in AGENTS:
        lab = LABELS[a]
        d = per.get(a)
        bad = None if d is None or ref is None else _incomparable(d, ref)
        if d is None or ref is None or bad:
            miss = reason or agent_unavailable(a) or bad or "not in the measured run"
            t_txt = m_txt = R.MISSING + f" ({miss})"
            abs_txt = R.MISSING
        else:
            rt = d["s_per_update"] / ref["s_per_update"]
            rm = d["peak_mib"] / ref["peak_mib"]
            ratios[lab] = (rt, rm)
            t_txt, m_txt = f"{rt:.2f}×", f"{rm:.2f}×"
            abs_txt = (f"{d['s_per_update'] * 1000:.0f} ms/update (median of "
                       f"{len(d['s_per_update_all'])}), {d['peak_mib']:.0f} MiB "
                       f"({d['memory_kind']})")
        pt = paper_lookup(NAME, row=lab, col="Training time / step")
        pm = paper_lookup(NAME, row=lab, col="Peak memory")
        body.append([lab, t_txt, R.fmt_paper(pt, 2, "×"), m_txt,
                     R.fmt_paper(pm, 2, "×"), abs_txt])
    machine = (res or {}).get("machine", "—")
    notes = [f"One measurement job (not seeds): every agent measured in the same run on "
             f"{machine}, batch = the budget's; the paper used one NVIDIA A100 and its paper "
             f"budget, so only the ratios are comparable, and loosely. Memory here is CPU "
             f"RSS unless the agents ran on a GPU (see 'ours, absolute')."]
    if ctx.overrides:
        notes.append(f"The --set overrides ({R.fmt_overrides(ctx.overrides)}) do not reach "
                     f"this measurement: each agent runs its own default_config(budget).")
    what = ("one side-by-side measurement, not a mean over seeds — one run (seed "
            f"{m.seed}) measures every agent in fresh processes, alternating between agents "
            f"({ROUNDS} rounds); a ratio is the agent's median time per update (its largest "
            "peak memory) over DreamerV3's in that same run, with no interval.")
    md = (R.header(TITLE, ctx.budget, [m.seed], notes, ours=what) + "\n"
          + R.markdown_table(headers, body))
    labels, ours, paper = [], [], []
    from leaderboard.stats import Estimate
    for a in AGENTS:
        lab = LABELS[a]
        for j, col in enumerate(("Training time / step", "Peak memory")):
            labels.append(f"{lab} {col}")
            r = ratios.get(lab)
            ours.append(Estimate(r[j], None, None, 1) if r else None)
            e = paper_lookup(NAME, row=lab, col=col)
            paper.append(e["value"] if e else None)
    fig = R.bar_figure(ctx.fig(f"{NAME}.png"), f"{TITLE} (budget {ctx.budget})", labels,
                       ours, paper, ylabel="ratio to DreamerV3", paper_label="paper: Table 11",
                       ours_label="ours (one run, no interval)")
    return R.TableOutput(NAME, md + "\n", [fig], {"ratios": ratios, "reason": reason})
