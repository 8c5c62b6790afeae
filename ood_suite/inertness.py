"""How much each OOD env's shift changes what an agent sees: the measurement behind the
catalog's inert labels (``catalog.PRACTICALLY_INERT``, ``Variant.inert``).

For an OOD env and its Train env (``catalog.train_id``), reset both with the same seeds and
play the same fixed action sequences: uniform random actions, and for Fetch also a
scripted reach (the gripper driven to the block, or to the goal in FetchReach, recorded on
Train and replayed on the shift, so the shifted block is actually touched). The effect is
the largest difference, over seeds and steps, of

* ``state``: the state vector (``obs_mode="state"``; inf-norm, its own units: m, rad, m/s),
* ``reward``: the per-step reward (DMC in [0, action_repeat], Fetch minus metres),
* ``frame``: the first frame (mean absolute difference in 0..255 per pixel channel).

An env is *inert* when all three stay below ``TOLERANCE``: the shift leaves states,
rewards and frames practically as they are in Train, so its score measures nothing OOD.

    python -m ood_suite.inertness [--seeds 3] [--json bench/results/inertness.json]
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

TOLERANCE = {"state": 1e-2, "reward": 1e-2, "frame": 0.5}
DMC_STEPS = 200     # agent steps (400 control steps): long enough to fall, touch and slide


def _fetch_script(env, steps: int) -> np.ndarray:
    """Actions of a proportional controller that drives the gripper onto the block (Push,
    Slide) or the goal (Reach), recorded while it runs on ``env``."""
    u = env.unwrapped
    acts = []
    for _ in range(steps):
        grip = u.data.site_xpos[u.model.site("robot0:grip").id]
        target = (u.data.xpos[u.model.body("object0").id] if u.base_env.has_object
                  else np.asarray(u.base_env.goal))
        a = np.zeros(4, np.float32)
        a[:3] = np.clip(10.0 * (target - grip), -1.0, 1.0)
        acts.append(a)
        env.step(a)
    return np.array(acts)


def _rollout(env, seed: int, acts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    obs, _ = env.reset(seed=seed)
    states, rewards = [obs], []
    for a in acts:
        obs, r, term, trunc, _ = env.step(a)
        states.append(obs)
        rewards.append(r)
        if term or trunc:
            break
    return np.array(states), np.array(rewards)


def measure(env_id: str, seeds: tuple[int, ...] = (0, 1, 2)) -> dict[str, float]:
    import gymnasium as gym
    import ood_suite  # noqa: F401
    from ood_suite import catalog
    e = catalog.entry(env_id)
    fetch = e.task_info.family == "fetch"
    steps = e.task_info.agent_steps() if fetch else DMC_STEPS   # Fetch: a whole episode
    out = {"state": 0.0, "reward": 0.0, "frame": 0.0}
    train = gym.make(e.train_id, obs_mode="state")
    shifted = gym.make(env_id, obs_mode="state")
    for seed in seeds:
        rng = np.random.default_rng(seed)
        sequences = [rng.uniform(-1, 1, (steps, *train.action_space.shape)).astype(np.float32)]
        if fetch:
            train.reset(seed=seed)
            sequences.append(_fetch_script(train, steps))
        for acts in sequences:
            (s0, r0), (s1, r1) = _rollout(train, seed, acts), _rollout(shifted, seed, acts)
            n = min(len(s0), len(s1))
            out["state"] = max(out["state"], float(np.abs(s1[:n] - s0[:n]).max()))
            out["reward"] = max(out["reward"], float(np.abs(r1[:n - 1] - r0[:n - 1]).max()))
    train.close()
    shifted.close()
    train, shifted = gym.make(e.train_id), gym.make(env_id)
    for seed in seeds:
        f0, _ = train.reset(seed=seed)
        f1, _ = shifted.reset(seed=seed)
        out["frame"] = max(out["frame"],
                           float(np.abs(f1.astype(np.int16) - f0.astype(np.int16)).mean()))
    train.close()
    shifted.close()
    return out


def is_inert(effect: dict[str, float]) -> bool:
    return all(effect[k] < tol for k, tol in TOLERANCE.items())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    from ood_suite import catalog
    rows = {}
    for e in catalog.ENTRIES:
        if e.train_id == e.env_id:      # a training env: nothing to compare it with
            continue
        eff = measure(e.env_id, tuple(range(args.seeds)))
        inert = is_inert(eff)
        rows[e.env_id] = {**eff, "inert": inert, "labelled": e.inert_kind}
        print(f"{e.env_id:42s} state {eff['state']:9.2e}  reward {eff['reward']:9.2e}  "
              f"frame {eff['frame']:7.3f}  {'INERT' if inert else ''}"
              f"{'' if inert == (e.inert_kind is not None) else '  <- label differs'}",
              flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"tolerance": TOLERANCE, "seeds": args.seeds, "dmc_steps": DMC_STEPS,
                       "envs": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
