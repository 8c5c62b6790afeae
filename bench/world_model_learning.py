"""Does a world model learn the frames in the `cpu` budget's number of updates? (issue 17)

DreamSAC's zero-shot agent scores below random on WalkerWalk while DreamerV3+RND, with
the same budget, data pipeline and backbone, scores 2.6× random. This separates the
world model from everything else: both agents' world models alone (no actor, no
exploration stream) are trained, update by update in turn, on the *same* batches drawn
from one fixed set of random-policy episodes, and measured every ``--eval-every``
updates on held-out episodes:

- ``recon``: the image loss (squared error summed over pixels, the training loss's
  term) of the decoder on the posterior, beside ``mean_image``: the loss of predicting
  every frame as the held-out set's mean frame. A model that carries the frame is far
  below it;
- ``open_loop``: the image loss of frames predicted open loop ``1 … --horizon`` steps
  ahead from a posterior with the real actions (the dynamics' imagination step, what the
  actor learns in; DreamSAC's leapfrog), beside ``hold``: the start state's own
  reconstruction used for every later frame ("nothing moves"). A prior that predicts is
  below ``hold``. For DreamSAC also ``open_loop_train_integrator``: the same with the
  integrator its prior is trained with (Euler);
- DreamSAC's prior one step ahead in latent space (:func:`latent_prediction`): how much
  of the posterior mean's change per frame its prior predicts; and over the whole
  held-out episodes (:func:`momentum_check`) whether p carries q's velocity at all.

An agent may be a variant, ``NAME:KEY=VALUE,...`` (its config overrides, ``--set``'s
values), e.g. ``--agents dreamsac dreamsac:max_std=0.3``: variants of one agent are
trained on the same batches side by side. ``--load AGENT=PATH`` starts an agent from a
saved one; ``--updates 0`` then only measures it (a job's pretrained world model, e.g.
from its stage cache).

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python bench/world_model_learning.py --updates 300 \\
        --eval-every 50 --episodes 6 --episode-length 400 --held-out 2 \\
        --out bench/results/world_model_learning.json
    MUJOCO_GL=egl OMP_NUM_THREADS=1 python bench/world_model_learning.py --updates 0 \\
        --agents dreamerv3-rnd --load dreamerv3-rnd=runs/…/cache/<key>/agent --out …

Writes the JSON (every evaluation of every agent) and, beside it, a PNG of the curves.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

HERE = os.path.dirname(os.path.abspath(__file__))
AGENTS = ("dreamsac", "dreamerv3-rnd")


def random_episodes(env_id: str, episodes: int, length: int, seed: int) -> list[dict]:
    """``episodes`` random-policy episodes of ``length`` frames in the agent contract's
    layout: ``action[t]`` is the action taken at ``obs[t]`` (evaluator/agent.py)."""
    import gymnasium as gym
    import numpy as np
    import ood_suite  # noqa: F401  (registers the envs)
    env = gym.make(env_id)
    env.action_space.seed(seed)
    out = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        frames, actions = [obs], []
        for _ in range(length - 1):
            actions.append(env.action_space.sample())
            obs, *_ = env.step(actions[-1])
            frames.append(obs)
        actions.append(np.zeros_like(actions[-1]))        # the last frame's: never read
        out.append({"obs": np.stack(frames), "action": np.stack(actions).astype(np.float32)})
    env.close()
    return out


def sample_batch(episodes: list[dict], batch: int, length: int, rng) -> dict:
    """``batch`` chunks of ``length`` frames at random offsets (``is_first`` at an
    episode's start only, as the replay gives them)."""
    import numpy as np
    rows = {"obs": [], "action": [], "is_first": []}
    for _ in range(batch):
        ep = episodes[rng.integers(len(episodes))]
        start = int(rng.integers(len(ep["obs"]) - length + 1))
        rows["obs"].append(ep["obs"][start:start + length])
        rows["action"].append(ep["action"][start:start + length])
        first = np.zeros(length, bool)
        first[0] = start == 0
        rows["is_first"].append(first)
    out = {k: np.stack(v) for k, v in rows.items()}
    out["is_terminal"] = np.zeros(out["is_first"].shape, bool)
    return out


def held_out_batch(episodes: list[dict], length: int, start: int) -> dict:
    import numpy as np
    out = {"obs": np.stack([ep["obs"][start:start + length] for ep in episodes]),
           "action": np.stack([ep["action"][start:start + length] for ep in episodes])}
    out["is_first"] = np.zeros(out["obs"].shape[:2], bool)
    out["is_first"][:, 0] = start == 0
    out["is_terminal"] = np.zeros(out["is_first"].shape, bool)
    return out


def evaluate(agent, data: dict, context: int, horizon: int) -> dict:
    """``recon``, ``mean_image``, and per step ahead ``open_loop`` and ``hold``."""
    import torch
    wm, dyn = agent.wm, agent.wm.dynamics
    image = data["image"]

    def loss(feat, target):
        recon = wm.decoder(feat.reshape(-1, feat.shape[-1])).reshape(target.shape)
        return ((recon - target) ** 2).sum((-1, -2, -3)).mean()

    with torch.no_grad():
        post, _, _ = wm.observe(data)
        mean_frame = image.mean((0, 1), keepdim=True)
        row = {"recon": float(loss(dyn.feat(post), image)),
               "mean_image": float(((mean_frame - image) ** 2).sum((-1, -2, -3)).mean())}
        # the state imagination starts at (DreamSAC: the posterior's mean); "nothing
        # moves" holds it
        begin = getattr(dyn, "imagine_start", lambda s: s)(
            {k: v[:, context - 1] for k, v in post.items()})
        hold_feat = dyn.feat(begin)
        steps = {"open_loop": getattr(dyn, "imagine_step", dyn.img_step)}
        if hasattr(dyn, "train_integrator"):       # DreamSAC: also the integrator it trains
            steps["open_loop_train_integrator"] = (
                lambda s, a: dyn.img_step(s, a, dyn.train_integrator))
        for key, step in steps.items():
            state = begin
            row[key] = []
            for k in range(1, horizon + 1):
                # action[t] is taken at frame t: frame context-1+k follows action context-2+k
                state = step(state, data["action"][:, context - 2 + k])
                row[key].append(float(loss(dyn.feat(state), image[:, context - 1 + k])))
        row["hold"] = [float(loss(hold_feat, image[:, context - 1 + k]))
                       for k in range(1, horizon + 1)]
        if hasattr(dyn, "prior_from"):
            row.update(latent_prediction(dyn, post, data["prev_action"]))
    return row


def latent_prediction(dyn, post: dict, prev_action) -> dict:
    """DreamSAC's prior one step ahead in latent space, from the previous posterior mean
    (what L_dyn trains): ``move``, the posterior mean's change per frame (RMS per
    coordinate); ``explained``, the share of that change the prior's mean predicts
    (1 − ‖m_t − Φ(m_{t−1})‖² / ‖m_t − m_{t−1}‖²; 0: no better than "nothing moves");
    ``kl_prior`` and ``kl_hold``, the KL of the posterior from the prior and from the
    prior's std around the previous mean. ``explained_q`` and ``explained_p`` split
    ``explained`` over the two halves of Z: whether the prior's drift (q's change, from
    p through ∂H/∂p) and its kick (p's change, from the force) each predict the
    posterior's — the first says whether the encoder lays p out as q's momentum."""
    from agents.dreamsac.world_model import gaussian_kl
    m, s = post["mean"], post["std"]
    pm, ps = dyn.prior_from(m[:, :-1], prev_action[:, 1:])
    now, before = m[:, 1:], m[:, :-1]
    moved, missed = (now - before) ** 2, (now - pm) ** 2
    halves = {"q": slice(None, dyn.d), "p": slice(dyn.d, None)}
    return {"move": float(moved.mean().sqrt()),
            "explained": float(1 - missed.sum() / moved.sum()),
            **{f"move_{k}": float(moved[..., h].mean().sqrt()) for k, h in halves.items()},
            **{f"explained_{k}": float(1 - missed[..., h].sum() / moved[..., h].sum())
               for k, h in halves.items()},
            "kl_prior": float(gaussian_kl(now, s[:, 1:], pm, ps).mean()),
            "kl_hold": float(gaussian_kl(now, s[:, 1:], before, ps).mean())}


def momentum_check(agent, data: dict, skip: int) -> dict:
    """Does DreamSAC's posterior carry q's velocity in p, as a Hamiltonian state must?
    Over whole held-out episodes (their first ``skip`` frames left out: the filter's
    start), the held-out R² of q's change per frame (of the posterior mean) read
    linearly from the previous p (``velocity_in_p``), from the previous q
    (``velocity_in_q``) and from the previous change of q (``velocity_in_last_change``:
    how much of it any state could carry — a finite difference has it)."""
    import torch
    dyn = agent.wm.dynamics
    with torch.no_grad():
        post, _, _ = agent.wm.observe(data)
    m = post["mean"][:, skip:]
    q, p = m[..., :dyn.d], m[..., dyn.d:]
    dq = q[:, 1:] - q[:, :-1]
    return {"velocity_in_p": linear_r2(p[:, :-1], dq),
            "velocity_in_q": linear_r2(q[:, :-1], dq),
            "velocity_in_last_change": linear_r2(dq[:, :-1], dq[:, 1:])}


def linear_r2(x, y) -> float:
    """R² of y ``[B, T, N, d]`` from x by least squares (with a bias), fitted on the
    first half of the B sequences and scored on the rest (an in-sample fit of d + 1
    coefficients per output would show a share that is not there)."""
    import torch
    half = x.shape[0] // 2
    if half == 0:
        return float("nan")
    def rows(t):
        return t.reshape(-1, t.shape[-1]).double()
    x_fit, y_fit = rows(x[:half]), rows(y[:half])
    x_test, y_test = rows(x[half:]), rows(y[half:])
    ones = lambda t: torch.cat([t, torch.ones_like(t[:, :1])], 1)
    w = torch.linalg.lstsq(ones(x_fit), y_fit).solution
    missed = (y_test - ones(x_test) @ w).square().sum()
    return float(1 - missed / (y_test - y_test.mean(0)).square().sum())


def generators(agent) -> list:
    """The agent's random generators (its device one, DreamSAC's host one)."""
    return [g for g in (getattr(agent, "generator", None), getattr(agent, "host_generator", None))
            if g is not None]


def parse_agent(label: str) -> tuple[str, dict]:
    """``NAME`` or ``NAME:KEY=VALUE,KEY=VALUE`` (a variant: ``--set``'s JSON values,
    without commas of their own)."""
    from ood_suite.evaluator.protocols import parse_overrides
    name, _, sets = label.partition(":")
    if name not in AGENTS:
        raise ValueError(f"unknown agent {name!r} in {label!r}; expected one of {AGENTS}")
    return name, dict(parse_overrides(sets.split(",") if sets else []))


def build(cls, config: dict, space, action_space, seed: int):
    from ood_suite.evaluator.agent import PRETRAIN
    agent = cls(space, action_space, config, seed=seed)
    agent.begin_phase(PRETRAIN)
    return agent


def plot(rows: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, evals in rows.items():
        ups = [e["updates"] for e in evals]
        line, = axes[0].plot(ups, [e["recon"] for e in evals], marker="o", label=name)
        gain = [sum(h - o for o, h in zip(e["open_loop"], e["hold"])) / len(e["hold"])
                for e in evals]
        axes[1].plot(ups, gain, marker="o", color=line.get_color(), label=name)
    axes[0].plot(ups, [e["mean_image"] for e in evals], "k--", label="mean frame")
    axes[0].set(xlabel="world-model updates", ylabel="held-out image loss (sum sq.)",
                title="reconstruction from the posterior", yscale="log")
    axes[1].axhline(0, color="k", ls="--", lw=1)
    axes[1].set(xlabel="world-model updates", ylabel="hold − open loop (mean over steps)",
                title="open-loop prediction beyond 'nothing moves'")
    for ax in axes:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="OOD/WalkerWalk-Train-v0")
    ap.add_argument("--agents", nargs="+", default=list(AGENTS), metavar="NAME[:KEY=VALUE,...]",
                    help=f"{' or '.join(AGENTS)}, each optionally with config overrides "
                         "(a variant, e.g. dreamsac:dyn_to_encoder=0.2)")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--updates", type=int, default=300)
    ap.add_argument("--eval-every", type=int, default=50)
    ap.add_argument("--episodes", type=int, default=8, help="training episodes")
    ap.add_argument("--episode-length", type=int, default=500)
    ap.add_argument("--held-out", type=int, default=4, help="held-out episodes")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--length", type=int, default=32)
    ap.add_argument("--context", type=int, default=16, help="frames observed before open loop")
    ap.add_argument("--horizon", type=int, default=15, help="imagination's horizon")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--load", nargs="+", default=[], metavar="AGENT=PATH",
                    help="start an agent from a saved one (a job's checkpoint or stage-cache "
                         "'agent' file); with --updates 0, only measure it")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "world_model_learning.json"))
    args = ap.parse_args()
    if len(set(args.agents)) < len(args.agents):
        ap.error("--agents lists an agent twice")
    loads = {}
    for item in args.load:          # AGENT=PATH, AGENT a label of --agents (it may hold '=')
        label = max((a for a in args.agents if item.startswith(a + "=")), key=len, default=None)
        if label is None:
            ap.error(f"--load {item!r} names no agent of --agents")
        loads[label] = item[len(label) + 1:]
    variants = {}                    # label -> (agent class, config)
    try:                             # before the rollouts: a bad variant fails fast
        from ood_suite.evaluator import registry
        for label in args.agents:
            name, overrides = parse_agent(label)
            cls, config = registry.load(name), {"preset": args.preset, **overrides}
            cls.resolve_config(config)
            variants[label] = cls, config
    except ValueError as e:          # ConfigError is one: a one-line error
        ap.error(str(e))
    # the held-out chunks start at the episode's start and at its middle
    if args.context < 2 or args.context + args.horizon > args.episode_length - args.episode_length // 2:
        ap.error("need 2 <= --context and --context + --horizon <= half the --episode-length")

    import gymnasium as gym
    import numpy as np
    import torch
    import ood_suite  # noqa: F401
    from agents.dreamer.runtime import autocast
    from agents.dreamer.world_model import preprocess
    from ood_suite.evaluator.agent import PRETRAIN
    torch.set_num_threads(1)

    t0 = time.time()
    train = (random_episodes(args.env, args.episodes, args.episode_length, args.seed)
             if args.updates else [])
    held = random_episodes(args.env, args.held_out, args.episode_length, args.seed + 10_000)
    print(f"{len(train)} + {len(held)} random episodes in {time.time() - t0:.0f} s", flush=True)
    env = gym.make(args.env)
    agents = {n: build(cls, config, env.observation_space, env.action_space, args.seed)
              for n, (cls, config) in variants.items()}
    for n, path in loads.items():
        agents[n].load(path)
        agents[n].begin_phase(PRETRAIN)
    # held-out chunks: from the episode start (the walker upright) and from the middle
    checks = [held_out_batch(held, args.context + args.horizon, s)
              for s in (0, args.episode_length // 2)]
    whole = held_out_batch(held, args.episode_length, 0)     # whole episodes
    rng = np.random.default_rng(args.seed)
    rows: dict[str, list] = {n: [] for n in agents}
    seconds = {n: 0.0 for n in agents}

    def measure(updates: int) -> None:
        for n, agent in agents.items():
            # the posterior's samples draw from the agent's generator: restored after, so
            # how often a run evaluates does not change what it trains on
            before = [g.get_state() for g in generators(agent)]
            evals = [evaluate(agent, preprocess(b, agent.device), args.context, args.horizon)
                     for b in checks]
            for g, state in zip(generators(agent), before):
                g.set_state(state)
            row = {k: (float(np.mean([e[k] for e in evals])) if k in ("recon", "mean_image")
                       else np.mean([e[k] for e in evals], 0).tolist()) for k in evals[0]}
            row.update(updates=updates, seconds_per_update=seconds[n] / max(updates, 1))
            if "move" in row:       # DreamSAC: over the whole held-out episodes
                row.update(momentum_check(agent, preprocess(whole, agent.device), args.context))
            rows[n].append(row)
            gain = np.mean(np.array(row["hold"]) - np.array(row["open_loop"]))
            print(f"{n:14s} {updates:5d} updates: recon {row['recon']:7.1f} (mean frame "
                  f"{row['mean_image']:6.1f}), open loop {np.mean(row['open_loop']):7.1f} "
                  f"vs hold {np.mean(row['hold']):7.1f} (gain {gain:+.1f}); "
                  f"{row['seconds_per_update']:.2f} s/update"
                  + (f"; latent move {row['move']:.3f}, explained by the prior "
                     f"{row['explained']:+.3f} (q {row['explained_q']:+.3f}, p "
                     f"{row['explained_p']:+.3f}), KL {row['kl_prior']:.1f} (hold "
                     f"{row['kl_hold']:.1f}); q's change read linearly from p: R² "
                     f"{row['velocity_in_p']:+.3f} (from q {row['velocity_in_q']:+.3f}, "
                     f"from its last change {row['velocity_in_last_change']:+.3f})"
                     if "move" in row else "")
                  + (f"; open loop with the training integrator "
                     f"{np.mean(row['open_loop_train_integrator']):7.1f}"
                     if "open_loop_train_integrator" in row else ""), flush=True)

    measure(agents[next(iter(loads))].updates if loads and not args.updates else 0)
    for u in range(1, args.updates + 1):
        batch = sample_batch(train, args.batch, args.length, rng)
        for n, agent in agents.items():        # the same batch for each, in turn
            start = time.perf_counter()
            with autocast(agent.device, agent.precision):
                agent._train_world_model(preprocess(batch, agent.device), PRETRAIN, {})
            seconds[n] += time.perf_counter() - start
        if u % args.eval_every == 0 or u == args.updates:
            measure(u)
    shown = dict(vars(args))        # no paths of this machine in the record: the last two parts
    shown["load"] = [f"{n}={os.path.join(*Path(p).parts[-2:])}" for n, p in loads.items()]
    shown["out"] = os.path.basename(args.out)
    out = {"args": shown, "torch": torch.__version__, "agents": rows}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    plot(rows, os.path.splitext(args.out)[0] + ".png")
    print("wrote", args.out)


if __name__ == "__main__":
    main()
