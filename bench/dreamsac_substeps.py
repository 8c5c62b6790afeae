"""Is H_phi's jump at the first imagined step the integrator's error or the learned energy?

Loads a pretrained DreamSAC checkpoint (default: the Table 10 cpu job under runs/cpu),
encodes the first frame of one AcrobotSwingup episode, and takes zero-action imagined
steps from its posterior mean:

- 5 steps per integrator, recording H_phi and the step length |z_{t+1} - z_t|;
- the first step alone as n leapfrog sub-steps of dt/n (n = 1, 10, 100): if H_phi(z_1)
  approaches H_phi(z_0) as n grows, the continuous flow conserves the learned energy and
  the jump is discretisation error at the model's dt.

    python bench/dreamsac_substeps.py              # -> bench/results/dreamsac_substeps.json
"""
from __future__ import annotations

import argparse
import glob
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_JOBS = os.path.join(os.path.dirname(HERE), "runs", "cpu", "jobs", "dreamsac",
                            "OOD_AcrobotSwingup-Train-v0", "zeroshot-a-cpu-s0-*")


def main(argv=None) -> int:
    import gymnasium as gym
    import numpy as np
    import torch
    import ood_suite  # noqa: F401
    from ood_suite.evaluator import EVALUATE, protocols as P
    from ood_suite.evaluator.checkpoint import Checkpoints
    from agents.dreamer.world_model import model_image
    from ood_suite.evaluator.registry import load

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--job-dir", default=None, help=f"default: the newest of {DEFAULT_JOBS}")
    ap.add_argument("--seed", type=int, default=1, help="the episode's reset seed")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "dreamsac_substeps.json"))
    a = ap.parse_args(argv)
    job_dir = a.job_dir or max(glob.glob(DEFAULT_JOBS), key=os.path.getmtime, default=None)
    if job_dir is None:
        raise SystemExit(f"no job dir matches {DEFAULT_JOBS}; run Table 10 first (bench/README)")
    with open(os.path.join(job_dir, "job.json")) as f:
        job = P.Job.from_dict(json.load(f))
    found = Checkpoints(os.path.join(job_dir, "ckpt"), job_dir).latest_good()
    if found is None:
        raise SystemExit(f"no good checkpoint in {job_dir}")
    env = gym.make(job.request.env_id)
    agent = load(job.request.agent)(env.observation_space, env.action_space, dict(job.config), 0)
    agent.load(os.path.join(found[0], "agent"))
    agent.begin_phase(EVALUATE, episodes=1, env_id=job.request.env_id, num_envs=1)
    wm, dyn = agent.wm, agent.wm.dynamics
    obs, _ = env.reset(seed=a.seed)
    env.close()
    act = torch.zeros(1, env.action_space.shape[0])
    tensors = lambda s: {k: v for k, v in s.items() if isinstance(v, torch.Tensor)}  # noqa: E731
    with torch.no_grad():
        img = model_image(torch.as_tensor(obs[None]))
        start = tensors(dyn.obs_step(dyn.initial(1), act, wm.embed(img),
                                     torch.ones(1, dtype=torch.bool), sample=False))
        out = {"checkpoint": os.path.relpath(found[0], os.path.dirname(HERE)),
               "reset_seed": a.seed, "dt": dyn.ham.dt,
               "H0": dyn.energy(start).item(), "z0_norm": float(start["z"].norm())}
        for integ in ("euler", "leapfrog"):
            s, hs, steps = dict(start), [], []
            for _ in range(5):
                nxt = tensors(dyn.img_step(s, act, integ))
                hs.append(dyn.energy(nxt).item())
                steps.append(float((nxt["z"] - s["z"]).norm()))
                s = nxt
            out[integ] = {"H": hs, "step_norm": steps}
        ham, dt = dyn.ham, dyn.ham.dt
        q0, p0 = dyn.qp(start)
        sub = {}
        try:
            for n in (1, 10, 100):
                ham.dt, q, p = dt / n, q0, p0
                for _ in range(n):
                    q, p = ham.step(q, p, act, integrator="leapfrog", create_graph=False)
                sub[n] = ham.energy(q, p).item()
        finally:
            ham.dt = dt
        out["first_step_leapfrog_substeps_H"] = sub
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
