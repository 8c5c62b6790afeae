"""Speed of the DreamerV3 agents: updates/s, env steps/s, cost ratios and a profile.

All four agents are built at one preset (default ``small``, the cpu budget's) and timed
in one process, round-robin (agent A update, agent B update, ...), so machine load
drifts hit them alike; ratios are medians over the same rounds.

- updates/s: one ``train`` call on a synthetic replay batch (the preset's B × T, uint8
  64×64 pixels). DreamerV3 in ``scratch`` (extrinsic stream); the exploration agents in
  ``pretrain`` (their intrinsic stream). Each thus trains a world model and one critic;
  the difference is the plug (its own update + its reward in imagination) against the
  reward head.
- env steps/s: ``policy`` alone (one env, the acting cost), and ``policy`` + a real
  ``OOD/<task>-Train-v0`` env step with 64×64 EGL rendering.
- profile: torch.profiler over one update per agent; the agent's scopes
  (``dreamer/world_model``, ``dreamer/stream_*``, ``behavior/imagine|returns|backward``)
  and the top operators.

    python bench/dreamer_speed.py                     # small preset, 2 threads
    python bench/dreamer_speed.py --preset paper --rounds 2 --agents dreamerv3
    python bench/dreamer_speed.py --anchor            # + DreamerV3 dmc_vision size, 16 x 64

Writes bench/results/dreamer_speed.json and bench/results/dreamer_speed_profile.txt.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.profiler import ProfilerActivity, profile  # noqa: E402

from agents.dreamer.agent import (DreamerV3, DreamerV3ICM, DreamerV3P2E,  # noqa: E402
                                  DreamerV3RND)
from ood_suite.evaluator.agent import PRETRAIN, SCRATCH  # noqa: E402

AGENTS = {"dreamerv3": (DreamerV3, SCRATCH), "dreamerv3-rnd": (DreamerV3RND, PRETRAIN),
          "dreamerv3-icm": (DreamerV3ICM, PRETRAIN), "dreamerv3-p2e": (DreamerV3P2E, PRETRAIN)}
HERE = os.path.dirname(os.path.abspath(__file__))


def batch_for(cfg: dict, action_dim: int, seed: int = 0) -> dict:
    b, t = cfg["batch_size"], cfg["seq_len"]
    rng = np.random.default_rng(seed)
    batch = {"obs": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
             "action": rng.uniform(-1, 1, (b, t, action_dim)).astype(np.float32),
             "is_first": np.zeros((b, t), bool), "is_terminal": np.zeros((b, t), bool),
             "reward": rng.normal(size=(b, t)).astype(np.float32)}
    batch["is_first"][:, 0] = True
    return batch


def n_params(agent) -> dict[str, int]:
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    out = {"world_model": count(agent.wm), "actor": count(agent.behavior.actor),
           "critic": count(agent.behavior.critics["extr"].net)}
    for s in agent.streams:
        out[s.name] = count(s)
    return out


def time_policy(agent, steps: int) -> float:
    obs = np.random.default_rng(0).integers(0, 256, (1, 64, 64, 3), dtype=np.uint8)
    state = None
    first = np.array([True])
    agent.policy(obs, first, state, "explore")
    t0 = time.perf_counter()
    for i in range(steps):
        _, state = agent.policy(obs, np.array([i == 0]), state, "explore")
    return steps / (time.perf_counter() - t0)


def time_env_loop(agent, env_id: str, steps: int) -> dict:
    import ood_suite  # noqa: F401  (registers the IDs)
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    t_env = t_pol = 0.0
    state, first = None, True
    for _ in range(steps):
        t0 = time.perf_counter()
        action, state = agent.policy(obs[None], np.array([first]), state, "explore")
        t1 = time.perf_counter()
        obs, _, term, trunc, _ = env.step(action[0])
        t2 = time.perf_counter()
        t_pol += t1 - t0
        t_env += t2 - t1
        first = False
        if term or trunc:
            obs, _ = env.reset()
            first = True
    env.close()
    return {"env_steps_per_s": steps / (t_env + t_pol), "env_ms": 1e3 * t_env / steps,
            "policy_ms": 1e3 * t_pol / steps}


def profile_update(agent, batch) -> tuple[dict, str]:
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        agent.train(batch)
    ka = prof.key_averages()
    scopes = {e.key: round(e.cpu_time_total / 1e3, 1) for e in ka
              if e.key.startswith(("dreamer/", "behavior/"))}
    table = ka.table(sort_by="self_cpu_time_total", row_limit=15)
    return scopes, table


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="small")
    p.add_argument("--agents", nargs="+", default=list(AGENTS), choices=list(AGENTS))
    p.add_argument("--rounds", type=int, default=5, help="timed updates per agent")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--env", default="OOD/WalkerWalk-Train-v0")
    p.add_argument("--env-steps", type=int, default=200)
    p.add_argument("--anchor", action="store_true",
                   help="also time DreamerV3 at the dmc_vision size (deter 512, depth 32, "
                        "16 x 64), the DESIGN.md anchor's setting")
    p.add_argument("--out", default=os.path.join(HERE, "results", "dreamer_speed.json"))
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    act = gym.spaces.Box(-1.0, 1.0, (6,), np.float32)      # walker's action size
    obs = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)

    agents, batches = {}, {}
    for name in a.agents:
        cls, phase = AGENTS[name]
        agent = cls(obs, act, {"preset": a.preset}, seed=0)
        agent.begin_phase(phase)
        agents[name] = agent
        batches[name] = batch_for(agent.cfg, 6)
    cfg = next(iter(agents.values())).cfg
    print(f"preset {a.preset}: batch {cfg['batch_size']} x {cfg['seq_len']}, "
          f"imagination starts {cfg['imag_starts'] or 'all'} x horizon {cfg['imag_horizon']}, "
          f"threads {a.threads}", flush=True)
    for _ in range(a.warmup):
        for name, agent in agents.items():
            agent.train(batches[name])
    times: dict[str, list[float]] = {n: [] for n in agents}
    cpu: dict[str, list[float]] = {n: [] for n in agents}
    load_before = os.getloadavg()
    for r in range(a.rounds):
        for name, agent in agents.items():
            c0, t0 = time.process_time(), time.perf_counter()
            agent.train(batches[name])
            times[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
        print(f"round {r + 1}/{a.rounds}: " + ", ".join(
            f"{n} {times[n][-1]:.2f}s" for n in agents), flush=True)
    load_after = os.getloadavg()

    results = {"preset": a.preset, "threads": a.threads,
               "batch": [cfg["batch_size"], cfg["seq_len"]], "imag_starts": cfg["imag_starts"],
               "horizon": cfg["imag_horizon"], "rounds": a.rounds,
               "loadavg_1min": [load_before[0], load_after[0]],
               "machine": f"{platform.processor() or platform.machine()}, "
                          f"{os.cpu_count()} cores, torch {torch.__version__}",
               "agents": {}}
    base = statistics.median(times[a.agents[0]])
    for name, agent in agents.items():
        med = statistics.median(times[name])
        results["agents"][name] = {
            "s_per_update": round(med, 3), "updates_per_s": round(1 / med, 3),
            "cpu_s_per_update": round(statistics.median(cpu[name]), 3),
            "replayed_steps_per_s": round(cfg["batch_size"] * cfg["seq_len"] / med, 1),
            "ratio_to_first": round(med / base, 3), "params": n_params(agent),
            "policy_steps_per_s": round(time_policy(agent, 50), 1)}
    first = next(iter(agents.values()))
    if a.env_steps:
        results["env_loop"] = {"env": a.env, "steps": a.env_steps,
                               **{k: round(v, 2) for k, v in
                                  time_env_loop(first, a.env, a.env_steps).items()}}
    profiles = []
    for name, agent in agents.items():
        scopes, table = profile_update(agent, batches[name])
        results["agents"][name]["profile_ms"] = scopes
        profiles.append(f"== {name} ({a.preset}) ==\nscopes (ms, CPU total): "
                        f"{json.dumps(scopes)}\n{table}\n")
    if a.anchor:
        anchor = DreamerV3(obs, act, {"preset": "paper", "batch_size": 16, "seq_len": 64},
                           seed=0)
        anchor.begin_phase(SCRATCH)
        batch = batch_for(anchor.cfg, 6)
        anchor.train(batch)
        ts = []
        for _ in range(2):
            t0 = time.perf_counter()
            anchor.train(batch)
            ts.append(time.perf_counter() - t0)
        scopes, table = profile_update(anchor, batch)
        results["anchor_dmc_vision_16x64"] = {"s_per_update": round(min(ts), 2),
                                              "params": n_params(anchor), "profile_ms": scopes}
        profiles.append(f"== dreamerv3 anchor (paper size, 16 x 64) ==\n"
                        f"scopes (ms): {json.dumps(scopes)}\n{table}\n")
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(results, f, indent=1)
    with open(a.out.replace(".json", "_profile.txt"), "w") as f:
        f.write("\n".join(profiles))
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
