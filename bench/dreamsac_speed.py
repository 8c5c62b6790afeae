"""DreamSAC vs DreamerV3 on this CPU: train step, imagination, peak memory, profile.

Side by side in one process, round-robin (A, B, A, B, ...), same preset batch B × T and
the same imagination starts and horizon; process CPU time and wall time, medians.

- train step: ``train`` on a synthetic uint8 batch. Pretraining: DreamSAC (RND annealed
  into |ΔH|, at w = 0.5 so both terms are computed) against DreamerV3+RND (its only
  intrinsic stream); from-scratch phase (extrinsic stream only): DreamSAC against
  DreamerV3.
- imagination: ``wm.imagine`` of the preset's starts over 15 steps, with gradients on (as in
  the actor update): DreamSAC's leapfrog (and Euler, for reference) against the RSSM.
- peak memory: each agent in its own spawned process; peak RSS (ru_maxrss) after two
  pretraining updates, and its rise over the RSS after construction.
- profile: torch.profiler over one DreamSAC pretraining update, the top operators and the
  backbone's scopes.

    python bench/dreamsac_speed.py [--preset small] [--rounds 3] [--threads 2] [--set KEY=VALUE ...]

``--set`` overrides a config key of every agent (``--set batch_size=4``: the `paper` preset's
widths at a batch this CPU runs in minutes), ``--sac-set`` one of DreamSAC alone
(``--sac-set ham_separable=true``). Writes ``--out`` (default
bench/results/dreamsac_speed.json) and its profile beside it (``<out>_profile.txt``).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import statistics
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
OBS = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
ACT = gym.spaces.Box(-1.0, 1.0, (6,), np.float32)   # walker-sized action


#: config overrides of every agent made (``--set``), and of DreamSAC alone (``--sac-set``)
OVERRIDES: dict = {}
SAC_OVERRIDES: dict = {}


def make(kind: str, preset: str, **over):
    from ood_suite.evaluator import registry
    own = SAC_OVERRIDES if kind == "dreamsac" else {}
    return registry.load(kind)(OBS, ACT, {"preset": preset, **OVERRIDES, **own, **over},
                               seed=0)


def parse_set(items) -> dict:
    """``--set`` items as ``ood-eval --set`` reads them (protocols.parse_overrides); the
    agent's config check then rejects a value of the wrong kind."""
    from ood_suite.evaluator.protocols import ConfigError, parse_overrides
    try:
        return dict(parse_overrides(items))
    except ConfigError as e:
        raise SystemExit(str(e)) from None


def batch_for(cfg: dict, seed: int = 0, reward: bool = True) -> dict:
    rng = np.random.default_rng(seed)
    b, t = cfg["batch_size"], cfg["seq_len"]
    out = {"obs": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
           "action": rng.uniform(-1, 1, (b, t, ACT.shape[0])).astype(np.float32),
           "is_first": np.zeros((b, t), bool), "is_terminal": np.zeros((b, t), bool)}
    out["is_first"][:, 0] = True
    if reward:
        out["reward"] = rng.normal(size=(b, t)).astype(np.float32)
    return out


def timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - c0, time.perf_counter() - w0


def setup(kind, preset, phase):
    from ood_suite.evaluator.agent import PRETRAIN
    agent = make(kind, preset)
    agent.begin_phase(phase)
    if kind == "dreamsac" and phase == PRETRAIN:
        agent.t_anneal, agent.env_steps = 100, 50        # w = 0.5: both terms computed
    return agent


def imagine_fn(agent, integrator=None):
    from agents.dreamer.rssm import flatten_state
    from agents.dreamer.world_model import preprocess
    data = preprocess(batch_for(agent.cfg, reward=False), agent.device)
    with torch.no_grad():
        post, _, _ = agent.wm.observe(data)
    start = flatten_state(post)
    k = agent.cfg["imag_starts"] or start["deter"].shape[0]
    start = {key: v[:k] for key, v in start.items()}
    dyn = agent.wm.dynamics
    if integrator is not None:
        dyn.imag_integrator = integrator

    def policy(feat):
        dist = agent.behavior.actor(feat)
        return dist.sample(agent.generator), dist.entropy()

    def run():
        traj = agent.wm.imagine(policy, start, agent.cfg["imag_horizon"])
        traj["feat"].sum().backward()       # the actor's backward through the rollout
        agent.behavior.actor.zero_grad(set_to_none=True)
    return run


def _hwm_mb() -> float:
    """Peak RSS of this process (VmHWM: reset at exec, unlike ru_maxrss, which a spawned
    child inherits from its parent's peak)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _mem_child(kind, preset, threads, q, overrides, sac_overrides):
    torch.set_num_threads(threads)
    OVERRIDES.update(overrides)
    SAC_OVERRIDES.update(sac_overrides)
    from ood_suite.evaluator.agent import PRETRAIN
    import agents.dreamsac.agent  # noqa: F401 - libraries loaded before the baseline
    base = _hwm_mb()
    agent = setup(kind, preset, PRETRAIN)
    b = batch_for(agent.cfg, reward=False)
    for _ in range(2):
        agent.train(b)
    peak = _hwm_mb()
    # rise: model, optimiser state and the peak of two updates, over the imported libraries
    q.put({"peak_rss_mb": round(peak, 1), "rise_mb": round(peak - base, 1)})


def peak_memory(kind, preset, threads):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_mem_child, args=(kind, preset, threads, q, OVERRIDES,
                                                 SAC_OVERRIDES))
    p.start()
    out = q.get()
    p.join()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides of every agent, e.g. batch_size=4")
    ap.add_argument("--sac-set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides of DreamSAC alone, e.g. ham_separable=true")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--memory-only", action="store_true",
                    help="measure peak memory only and merge it into an existing --out")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "dreamsac_speed.json"))
    args = ap.parse_args(argv)
    OVERRIDES.update(parse_set(args.set))
    SAC_OVERRIDES.update(parse_set(args.sac_set))
    torch.set_num_threads(args.threads)
    from ood_suite.evaluator.agent import PRETRAIN, SCRATCH
    if args.memory_only:
        with open(args.out) as f:
            res = json.load(f)
        res["peak_memory"] = {k: peak_memory(k, args.preset, args.threads)
                              for k in ("dreamsac", "dreamerv3-rnd")}
        pm = res["peak_memory"]
        res["memory_ratio"] = {m: round(pm["dreamsac"][m] / max(pm["dreamerv3-rnd"][m], 1e-9), 3)
                               for m in ("peak_rss_mb", "rise_mb")}
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)
        print(pm, res["memory_ratio"])
        return 0

    pairs = {"pretrain": [("dreamsac", PRETRAIN), ("dreamerv3-rnd", PRETRAIN)],
             "scratch": [("dreamsac", SCRATCH), ("dreamerv3", SCRATCH)]}
    res: dict = {"preset": args.preset, "overrides": OVERRIDES,
                 "dreamsac_overrides": SAC_OVERRIDES, "threads": args.threads,
                 "rounds": args.rounds,
                 "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}",
                 "loadavg_start": os.getloadavg()[0]}
    agents = {f"{k}/{ph}": setup(k, args.preset, ph) for group in pairs.values() for k, ph in group}
    any_agent = next(iter(agents.values()))
    res["batch"] = [any_agent.cfg["batch_size"], any_agent.cfg["seq_len"]]
    res["imag_starts"], res["horizon"] = any_agent.cfg["imag_starts"], any_agent.cfg["imag_horizon"]
    res["params"] = {k: {"world_model": sum(p.numel() for p in a.wm.parameters()),
                         "behavior": sum(p.numel() for p in a.behavior.parameters())}
                     for k, a in agents.items()}
    batches = {k: batch_for(a.cfg, reward=not k.endswith("pretrain")) for k, a in agents.items()}
    for k, a in agents.items():                                   # warm-up
        a.train(batches[k])
    times = {k: [] for k in agents}
    for r in range(args.rounds):
        for k, a in agents.items():
            times[k].append(timed(lambda: a.train(batches[k])))
        print(f"round {r}: " + ", ".join(f"{k} {times[k][-1][0]:.2f}s" for k in agents), flush=True)
    med = {k: {"cpu_s": round(statistics.median(c for c, _ in v), 3),
               "wall_s": round(statistics.median(w for _, w in v), 3)} for k, v in times.items()}
    res["train_step"] = med
    res["train_ratio"] = {
        "pretrain (dreamsac / dreamerv3-rnd)": {
            m: round(med["dreamsac/pretrain"][m] / med["dreamerv3-rnd/pretrain"][m], 3)
            for m in ("cpu_s", "wall_s")},
        "scratch (dreamsac / dreamerv3)": {
            m: round(med["dreamsac/scratch"][m] / med["dreamerv3/scratch"][m], 3)
            for m in ("cpu_s", "wall_s")}}
    # imagination
    ds, dv = agents["dreamsac/scratch"], agents["dreamerv3/scratch"]
    fns = {"dreamsac leapfrog": imagine_fn(ds, "leapfrog"),
           "rssm": imagine_fn(dv)}
    ds_e = make("dreamsac", args.preset)
    fns["dreamsac euler"] = imagine_fn(ds_e, "euler")
    for f in fns.values():
        f()
    it = {k: [] for k in fns}
    for _ in range(max(3, args.rounds)):
        for k, f in fns.items():
            it[k].append(timed(f))
    imed = {k: {"cpu_s": round(statistics.median(c for c, _ in v), 4),
                "wall_s": round(statistics.median(w for _, w in v), 4)} for k, v in it.items()}
    res["imagination"] = imed
    res["imagination_ratio"] = {k: round(imed[k]["cpu_s"] / imed["rssm"]["cpu_s"], 3)
                                for k in imed}
    # profile one DreamSAC pretraining update
    from torch.profiler import ProfilerActivity, profile
    a = agents["dreamsac/pretrain"]
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        a.train(batches["dreamsac/pretrain"])
    table = prof.key_averages().table(sort_by="cpu_time_total", row_limit=40)
    with open(os.path.splitext(args.out)[0] + "_profile.txt", "w") as f:
        f.write(f"# DreamSAC pretraining update, preset {args.preset} "
                f"{ {**OVERRIDES, **SAC_OVERRIDES} or ''}, "
                f"{args.threads} threads\n")
        f.write(table)
    scopes = {e.key: round(e.cpu_time_total / 1000, 1) for e in prof.key_averages()
              if e.key.startswith(("dreamer/", "behavior/", "dreamsac/"))}
    res["profile_ms"] = scopes
    if not args.no_memory:
        res["peak_memory"] = {k: peak_memory(k, args.preset, args.threads)
                              for k in ("dreamsac", "dreamerv3-rnd")}
        pm = res["peak_memory"]
        res["memory_ratio"] = {m: round(pm["dreamsac"][m] / max(pm["dreamerv3-rnd"][m], 1e-9), 3)
                               for m in ("peak_rss_mb", "rise_mb")}
    res["loadavg_end"] = os.getloadavg()[0]
    with open(args.out, "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps({k: res[k] for k in ("train_step", "train_ratio", "imagination",
                                          "imagination_ratio", "profile_ms")}, indent=1))
    if "memory_ratio" in res:
        print(res["peak_memory"], res["memory_ratio"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
