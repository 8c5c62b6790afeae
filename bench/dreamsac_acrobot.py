"""DreamSAC on AcrobotSwingup: a cpu-budget reward-free pretraining run, then Table 10's
quantities and the paper's Figure 3b.

1. Pretraining (``--steps``, default the cpu budget's 100 000 env steps; hours on 2 cores):
   DreamSAC's ``small`` preset (the cpu budget's), ``OOD/AcrobotSwingup-Train-v0``, the cpu
   budget's prefill (2 500 random steps) and train ratio (the agent's default config),
   its own exploration (RND annealed into |ΔH| with Table 6's T_anneal scaled to the run
   length). A simple episodic replay (uniform chunks inside episodes). The agent is saved
   every ``--ckpt-every`` steps; ``--resume`` continues from the last save.
2. Evaluation on held-out episodes (seeds 10 000+): the posterior filters ``--context``
   frames, then the prior runs open loop for 100 steps under the recorded actions, once
   with Euler and once with leapfrog (the same trained H_phi):
   - prediction MSE: mean squared error of the decoded frames against the true frames
     (pixel scale [0, 1]), over the 100 predicted steps, for zero-action and
     random-action episodes;
   - σ_H: the standard deviation over the 100 steps of H_phi along the zero-action
     rollout, averaged over episodes (Table 10's energy drift), also relative to the
     spread of H_phi over the replayed posterior states;
   - Figure 3b: H_phi along one zero-action and one random-action leapfrog rollout, PNG.

    python bench/dreamsac_acrobot.py                        # the full cpu-budget run
    python bench/dreamsac_acrobot.py --steps 400 --prefill 200 --episodes 2 --tag shakedown

Writes bench/results/dreamsac_acrobot[_TAG].json and .png, and the agent checkpoint to
runs/dreamsac_acrobot[_TAG]/agent.pt.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import ood_suite  # noqa: E402,F401
from agents.dreamsac.agent import DreamSAC  # noqa: E402
from ood_suite.evaluator.agent import PRETRAIN  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ENV = "OOD/AcrobotSwingup-Train-v0"


class EpisodeReplay:
    def __init__(self, seq_len: int, rng: np.random.Generator):
        self.eps: list[dict] = []
        self.cur: dict[str, list] = {"obs": [], "action": []}
        self.T, self.rng = seq_len, rng

    def add(self, obs, action, last: bool):
        self.cur["obs"].append(obs)
        self.cur["action"].append(action)
        if last:
            if len(self.cur["obs"]) >= self.T:
                self.eps.append({k: np.stack(v) for k, v in self.cur.items()})
            self.cur = {"obs": [], "action": []}

    def ready(self) -> bool:
        return bool(self.eps) or len(self.cur["obs"]) >= self.T

    def sample(self, b: int) -> dict:
        obs, act = [], []
        pool = list(self.eps)
        if len(self.cur["obs"]) >= self.T:        # the episode still running counts too
            pool.append({k: np.stack(v) for k, v in self.cur.items()})
        for _ in range(b):
            ep = pool[self.rng.integers(len(pool))]
            s = self.rng.integers(len(ep["obs"]) - self.T + 1)
            obs.append(ep["obs"][s:s + self.T])
            act.append(ep["action"][s:s + self.T])
        first = np.zeros((b, self.T), bool)
        return {"obs": np.stack(obs), "action": np.stack(act).astype(np.float32),
                "is_first": first, "is_terminal": np.zeros((b, self.T), bool)}


def pretrain(agent: DreamSAC, env, args, ckpt: str) -> dict:
    cfg = agent.cfg
    rng = np.random.default_rng(0)
    replay = EpisodeReplay(cfg["seq_len"], rng)
    per_update = cfg["batch_size"] * cfg["seq_len"] / cfg["train_ratio"]
    agent.begin_phase(PRETRAIN, env_id=ENV, total_steps=args.steps)
    step, updates, t0, ep = 0, 0, time.time(), 0
    log = []
    obs, _ = env.reset(seed=ep)
    first, state, owed = True, None, 0.0
    while step < args.steps:
        if step < args.prefill:
            action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            agent.env_steps += 1
        else:
            a, state = agent.policy(obs[None], np.array([first]), state, "explore")
            action = a[0]
        nxt, _, term, trunc, _ = env.step(action)
        last = term or trunc
        replay.add(obs, action, last)
        obs, first, step = nxt, False, step + 1
        if last:
            ep += 1
            obs, _ = env.reset(seed=ep)
            first, state = True, None
        if step >= args.prefill and replay.ready():
            owed += 1.0 / per_update
            while owed >= 1.0:
                m = agent.train(replay.sample(cfg["batch_size"]))
                updates, owed = updates + 1, owed - 1.0
                if updates % 20 == 0:
                    log.append({"step": step, "updates": updates,
                                **{k: m[k] for k in ("image_loss", "dyn_loss", "vr_loss",
                                                     "anneal_w") if k in m}})
                    print(json.dumps(log[-1]), f"{time.time() - t0:.0f}s", flush=True)
        if step % args.ckpt_every == 0:
            agent.save(ckpt)
    agent.save(ckpt)
    return {"env_steps": step, "updates": updates, "wall_s": round(time.time() - t0, 1),
            "log": log}


def episode(env, seed: int, kind: str, steps: int) -> dict:
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    frames, acts = [obs], []
    for _ in range(steps):
        a = np.zeros(env.action_space.shape, np.float32) if kind == "zero" else \
            rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs, *_ = env.step(a)
        frames.append(obs)
        acts.append(a)
    return {"obs": np.stack(frames), "action": np.stack(acts)}


@torch.no_grad()
def open_loop(agent: DreamSAC, ep: dict, context: int, horizon: int, integrator: str) -> dict:
    wm, dyn = agent.wm, agent.wm.dynamics
    img = torch.as_tensor(ep["obs"]).float() / 255.0 - 0.5
    act = torch.as_tensor(ep["action"])
    state = dyn.initial(1)
    prev = torch.zeros(1, act.shape[-1])
    for t in range(context):
        emb = wm.embed(img[t:t + 1])
        state = dyn.obs_step(state, prev, emb, torch.tensor([t == 0]), sample=False)
        prev = act[t:t + 1]
    states = [state]
    for t in range(context - 1, context - 1 + horizon):
        states.append(dyn.img_step(states[-1], act[t:t + 1], integrator))
    H = torch.stack([dyn.energy(s)[0] for s in states[1:]])
    feats = torch.cat([dyn.feat(s) for s in states[1:]])
    pred = wm.decoder(feats) + 0.5
    true = img[context:context + horizon] + 0.5
    mse = ((pred.clamp(0, 1) - true) ** 2).mean((1, 2, 3))
    return {"H": H.numpy(), "mse": float(mse.mean()), "mse_curve": mse.numpy()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--prefill", type=int, default=2_500)
    ap.add_argument("--episodes", type=int, default=8, help="held-out episodes per kind")
    ap.add_argument("--context", type=int, default=5)
    ap.add_argument("--horizon", type=int, default=100)
    ap.add_argument("--ckpt-every", type=int, default=5_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tag", default="")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--eval-only", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    suffix = f"_{args.tag}" if args.tag else ""
    run_dir = os.path.join(os.path.dirname(HERE), "runs", f"dreamsac_acrobot{suffix}")
    os.makedirs(run_dir, exist_ok=True)
    ckpt = os.path.join(run_dir, "agent.pt")
    env = gym.make(ENV)
    cfg = DreamSAC.default_config("cpu")
    agent = DreamSAC(env.observation_space, env.action_space, cfg, seed=0)
    out: dict = {"env": ENV, "preset": agent.cfg["preset"], "command": " ".join(sys.argv)}
    if args.resume or args.eval_only:
        agent.load(ckpt)
        agent.resume_phase(PRETRAIN)
    if not args.eval_only:
        out["pretrain"] = pretrain(agent, env, args, ckpt)
    out["t_anneal"] = agent.t_anneal
    steps = args.context + args.horizon
    table = {}
    curves = {}
    for integ in ("euler", "leapfrog"):
        row = {}
        for kind in ("zero", "random"):
            res = [open_loop(agent, episode(env, 10_000 + i, kind, steps), args.context,
                             args.horizon, integ) for i in range(args.episodes)]
            row[f"mse_{kind}"] = float(np.mean([r["mse"] for r in res]))
            row[f"sigma_H_{kind}"] = float(np.mean([r["H"].std() for r in res]))
            curves[(integ, kind)] = res[0]["H"]
        table[integ] = row
    out["table10"] = table
    with open(os.path.join(HERE, "results", f"dreamsac_acrobot{suffix}.json"), "w") as f:
        json.dump(out, f, indent=1)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(curves[("leapfrog", "zero")], "r--", label="zero action (leapfrog)")
    ax.plot(curves[("leapfrog", "random")], "b-", label="random action (leapfrog)")
    ax.plot(curves[("euler", "zero")], color="gray", lw=0.8, label="zero action (Euler)")
    ax.set_xlabel("open-loop step")
    ax.set_ylabel(r"$H_\phi(z_t)$")
    ax.set_title(f"DreamSAC on AcrobotSwingup ({out.get('pretrain', {}).get('env_steps', '?')} "
                 "pretraining steps)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(HERE, "results", f"dreamsac_acrobot{suffix}.png"), dpi=120)
    print(json.dumps(table, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
