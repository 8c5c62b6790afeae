"""Where DreamSAC's intrinsic reward comes from: Algorithm 1's reading against issue 6's.

One short reward-free pretraining run per ``intr_source`` on a real env (tiny preset,
smoke-sized: a wiring-scale run, not a learning result), same seed, same schedule:

- ``real`` (the default, Algorithm 1 lines 6–8): r_int of Eq. 17 on replayed real
  transitions, learned by a latent head that imagination reads;
- ``imagined``: RND's latent head plus |ΔH| along the imagined leapfrog rollout.

Per update it records w_t, the two terms of r_int ((1 − w) r_RND/σ_RND and w |ΔH|/σ_sym,
batch means) and the raw |ΔH| the normaliser sees (the EMA mean of ``sym_rms``), and — for
both readings, measured on the replayed real batch — the raw |ΔH| between consecutive
posteriors. In the imagined reading the ratio of the two says how far the rollout's energy
drift (what the actor is paid for) is from the real transitions' (what Algorithm 1 pays).

    MUJOCO_GL=egl python bench/dreamsac_intr_source.py
      -> bench/results/dreamsac_intr_source.json, bench/results/dreamsac_intr_source.png
"""
from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

HERE = os.path.dirname(os.path.abspath(__file__))


def run(source: str, args) -> dict:
    import gymnasium as gym
    import numpy as np
    import torch

    import ood_suite  # noqa: F401  (registers the envs)
    from agents.dreamer.world_model import preprocess
    from agents.dreamsac.agent import DreamSAC
    from agents.dreamsac.exploration import real_symmetry_reward
    from ood_suite.evaluator.agent import EXPLORE, PRETRAIN
    from ood_suite.evaluator.replay import SequenceReplay

    torch.manual_seed(args.seed)
    env = gym.make(args.env, obs_mode="pixels", max_episode_steps=args.episode_steps)
    agent = DreamSAC(env.observation_space, env.action_space,
                     {"preset": "tiny", "intr_source": source, "t_anneal": args.t_anneal,
                      "threads": 1}, seed=args.seed)
    agent.begin_phase(PRETRAIN, env_id=args.env, total_steps=args.steps)
    cfg = agent.cfg
    replay = SequenceReplay(1, args.steps, cfg["seq_len"])
    rng = np.random.default_rng(args.seed)
    obs, _ = env.reset(seed=args.seed)
    first, state = True, None
    bt = cfg["batch_size"] * cfg["seq_len"]
    rows, updates, t0 = [], 0, time.monotonic()
    for step in range(1, args.steps + 1):
        action, state = agent.policy(obs[None], np.array([first]), state, EXPLORE)
        nxt, _, term, trunc, _ = env.step(action[0])
        replay.add(obs[None], action, np.zeros(1, np.float32), np.array([first]),
                   np.array([False]), np.array([term or trunc]))
        first, obs = False, nxt
        if term or trunc:
            obs, _ = env.reset()
            first = True
        due = int(max(0, step - args.prefill) * args.train_ratio // bt)
        while updates < due and replay.can_sample():
            batch = replay.sample(cfg["batch_size"], rng)
            m = agent.train(batch)
            updates += 1
            stream = agent.streams[0]
            with torch.no_grad():
                data = preprocess(batch, agent.device)
                post, _, _ = agent.wm.observe(data)
                dh, valid = real_symmetry_reward(agent.wm.dynamics, post, data["is_first"])
                real_dh = float((dh * valid).sum() / valid.sum().clamp(min=1.0))
            rows.append({"env_steps": step, "update": updates, "w": float(m["anneal_w"]),
                         "rnd_term": float(m.get("intr_rnd_term", 0.0)),
                         "sym_term": float(m.get("intr_sym_term", 0.0)),
                         "rnd_share": float(m["intr_rnd_share"]) if "intr_rnd_share" in m
                         else None,
                         "sym_raw_normaliser_mean": float(stream.sym_rms.mean),
                         "real_dh": real_dh,
                         "intr_reward_imagined": float(m.get("intr_reward", float("nan")))})
    env.close()
    return {"source": source, "updates": updates, "wall_s": time.monotonic() - t0,
            "rows": rows}


def plot(results: list[dict], path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    fig, axes = plt.subplots(1, 4, figsize=(20, 4))
    for res, ls in zip(results, ("-", "--")):
        r = res["rows"]
        x = [row["env_steps"] for row in r]
        tot = np.array([row["rnd_term"] + row["sym_term"] for row in r])
        rnd = np.array([row["rnd_term"] for row in r]) / np.maximum(tot, 1e-8)
        axes[0].plot(x, rnd, ls, color="C0", label=f"RND share ({res['source']})")
        axes[0].plot(x, 1 - rnd, ls, color="C1", label=f"|ΔH| share ({res['source']})")
        axes[0].plot(x, [row["w"] for row in r], ls, color="k", lw=0.8,
                     label=f"w_t ({res['source']})")
        axes[1].plot(x, [row["rnd_term"] for row in r], ls, color="C0",
                     label=f"(1−w) r_RND/σ ({res['source']})")
        axes[1].plot(x, [row["sym_term"] for row in r], ls, color="C1",
                     label=f"w |ΔH|/σ ({res['source']})")
        axes[2].plot(x, [row["sym_raw_normaliser_mean"] for row in r], ls, color="C2",
                     label=f"raw |ΔH| paid ({res['source']})")
        axes[2].plot(x, [row["real_dh"] for row in r], ls, color="C3",
                     label=f"raw |ΔH| on real transitions ({res['source']})")
        axes[3].plot(x, [row["intr_reward_imagined"] for row in r], ls, color="C4",
                     label=f"r_int the actor sees in imagination ({res['source']})")
    axes[0].set_title("shares of r_int and w_t")
    axes[1].set_title("terms of r_int (batch means)")
    axes[2].set_title("raw |ΔH|: what the actor is paid vs real")
    axes[2].set_yscale("log")
    axes[3].set_title("imagined r_int (batch mean; real: the head's output)")
    for ax in axes:
        ax.set_xlabel("reward-free env steps")
        ax.legend(fontsize=7)
    fig.suptitle("DreamSAC intr_source, tiny preset, smoke-sized pretraining (wiring scale)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="OOD/AcrobotSwingup-Train-v0")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--t-anneal", type=int, default=1200)
    p.add_argument("--prefill", type=int, default=200)
    p.add_argument("--train-ratio", type=float, default=8.0)
    p.add_argument("--episode-steps", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=os.path.join(HERE, "results", "dreamsac_intr_source"))
    p.add_argument("--replot", action="store_true", help="redraw the figure from the JSON")
    args = p.parse_args(argv)
    if args.replot:
        with open(args.out + ".json") as f:
            results = json.load(f)["results"]
    else:
        results = [run(s, args) for s in ("real", "imagined")]
        with open(args.out + ".json", "w") as f:
            json.dump({"args": vars(args), "results": results}, f, indent=1)
    plot(results, args.out + ".png")
    for res in results:
        r = res["rows"]
        tail = r[len(r) // 2:]
        pre = [x for x in r if x["w"] < 1.0 and x["rnd_share"] is not None]
        print(f"{res['source']}: {res['updates']} updates in {res['wall_s']:.0f} s; while w < 1: "
              f"RND share {np.mean([x['rnd_share'] for x in pre]):.3g} (mean w "
              f"{np.mean([x['w'] for x in pre]):.3g}); last half: paid raw |ΔH| "
              f"{np.mean([x['sym_raw_normaliser_mean'] for x in tail]):.4g}, real raw |ΔH| "
              f"{np.mean([x['real_dh'] for x in tail]):.4g}, imagined r_int "
              f"{np.mean([x['intr_reward_imagined'] for x in tail]):.4g}")
    return 0


if __name__ == "__main__":
    import numpy as np
    raise SystemExit(main())
