"""How much of DreamSAC's world-model gradient each loss term carries (issue 17).

L_vr (the viewpoint InfoNCE, γ = 1) logged at chance, log(2K − 1), through whole
pretraining runs. This measures why: the gradient each term of the world-model loss puts
on the encoder (the ResNet trunk, which every term reaches through the posterior)
and on the whole world model, one term at a time, on the same batch — 16 random-policy
sequences of 32 frames of WalkerWalk Train — from the same initialisation (or from a
saved agent, ``--checkpoint``), and whether the posterior carries the frame at all
(:func:`posterior_summary`). Each term is isolated by zeroing the others' scales in a
fresh agent of the same seed, so every agent draws the same posterior samples.

    MUJOCO_GL=egl python bench/dreamsac_loss_share.py [--checkpoint agent.pt]
      -> bench/results/dreamsac_loss_share.json
"""
from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

HERE = os.path.dirname(os.path.abspath(__file__))
#: each term and the config scales that isolate it
TERMS = {"image": "image_scale", "cont": "cont_scale", "dyn": "beta_dyn",
         "rep": "beta_rep", "vr": "vr_scale"}


def random_batch(env_id: str, batch: int, length: int, seed: int) -> dict:
    """``batch`` random-policy sequences of ``length`` frames from their episodes' start,
    in the agent contract's layout (``action[t]`` taken at ``obs[t]``)."""
    from world_model_learning import held_out_batch, random_episodes
    return held_out_batch(random_episodes(env_id, batch, length, seed), length, 0)


def make_agent(config: dict, env, args):
    from agents.dreamsac.agent import DreamSAC
    agent = DreamSAC(env.observation_space, env.action_space, config, seed=args.seed)
    if args.checkpoint:
        agent.load(args.checkpoint)
    return agent


def posterior_summary(agent, data) -> dict:
    """Whether the posterior carries the frame: its spread over the batch's sequences, its
    move per frame, how much of it sits at the bound, its and the prior's std, and the
    cosine similarity of single frames' embeddings (L_vr's input; 1 = indistinguishable);
    and the KL per step of the prior computed from the previous posterior's sample and
    from its mean (what of the KL is the sample's noise carried by the prior)."""
    import torch
    import torch.nn.functional as F
    from agents.dreamsac.world_model import gaussian_kl
    dyn = agent.wm.dynamics
    with torch.no_grad():
        post, prior, _ = agent.wm.observe(data)
        single = dyn.encode_frames(agent.wm.embed(data["image"][:, -1])).flatten(1)
        act = data["prev_action"][:, 1:]
        kl_from = {src: float(gaussian_kl(post["mean"][:, 1:], post["std"][:, 1:],
                                          *dyn.prior_from(post[key][:, :-1], act)).mean())
                   for src, key in (("sample", "z"), ("mean", "mean"))}
    mean = post["mean"]
    unit = F.normalize(single, dim=-1)
    cos = (unit @ unit.T)[~torch.eye(len(unit), dtype=torch.bool)]
    bound = dyn.post_bound
    return {"spread_over_batch": float(mean.std(0).mean()),
            "move_per_frame": float((mean[:, 1:] - mean[:, :-1]).flatten(2).norm(dim=-1).mean()),
            "norm": float(mean.flatten(2).norm(dim=-1).mean()),
            "at_bound": float((mean.abs() > 0.98 * bound).float().mean()) if bound else 0.0,
            "posterior_std": float(post["std"].mean()),
            "prior_std": float(prior["std"][:, 1:].mean()),
            "single_frame_cos": float(cos.mean()),
            "kl_prior_from_sample": kl_from["sample"], "kl_prior_from_mean": kl_from["mean"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="OOD/WalkerWalk-Train-v0")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="agent settings (JSON values), e.g. post_bound=null")
    ap.add_argument("--checkpoint", default=None, help="an agent saved by DreamSAC.save")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--length", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=os.path.join(HERE, "results", "dreamsac_loss_share.json"))
    args = ap.parse_args()

    import gymnasium as gym
    import torch

    import ood_suite  # noqa: F401  (registers the envs)
    from agents.dreamer.world_model import preprocess
    from agents.dreamsac.agent import DreamSAC
    from ood_suite.evaluator.protocols import parse_overrides
    torch.set_num_threads(1)

    try:                                            # before the rollout: a bad --set fails fast
        base = {"preset": args.preset, **dict(parse_overrides(args.set))}
        scale_of = DreamSAC.resolve_config(base)   # each term's own scale, kept when isolated
    except ValueError as e:                         # ConfigError is one: a one-line error
        ap.error(str(e))
    env = gym.make(args.env)
    data = preprocess(random_batch(args.env, args.batch, args.length, args.seed))

    def norms(scales: dict) -> tuple[dict, dict]:
        wm = make_agent({**base, **scales}, env, args).wm
        loss, _, metrics = wm.loss(data, None)
        groups = {"encoder": list(wm.encoder.parameters()), "world_model": list(wm.parameters())}
        grads = torch.autograd.grad(loss, groups["world_model"], allow_unused=True)
        by_param = {id(p): g for p, g in zip(groups["world_model"], grads)}
        out = {name: float(torch.sqrt(sum((by_param[id(p)] ** 2).sum() for p in ps
                                          if by_param[id(p)] is not None)))
               for name, ps in groups.items()}
        return out, {k: float(v) for k, v in metrics.items()}

    rows, logged = {}, None
    posterior = posterior_summary(make_agent(base, env, args), data)
    print("posterior: " + ", ".join(f"{k} {v:.4g}" for k, v in posterior.items()))
    for term, key in TERMS.items():
        zeroed = {other: 0.0 for other in TERMS.values() if other != key}
        zeroed[key] = scale_of[key]
        rows[term], metrics = norms(zeroed)
        logged = logged or metrics
        print(f"{term:6s} encoder grad norm {rows[term]['encoder']:10.4g}   "
              f"world model {rows[term]['world_model']:10.4g}", flush=True)
    total, logged = norms({})
    rows["total"] = total
    print(f"total  encoder grad norm {total['encoder']:10.4g}   world model "
          f"{total['world_model']:10.4g}")
    print("losses: " + ", ".join(f"{k} {logged[k]:.4g}" for k in
                                 ("image_loss", "kl", "vr_loss", "model_loss") if k in logged))
    share = rows["vr"]["encoder"] / max(total["encoder"], 1e-30)
    print(f"L_vr's encoder gradient / the total's: {share:.4f}")
    os.makedirs(os.path.dirname(args.json), exist_ok=True)
    with open(args.json, "w") as f:
        # no paths of this machine in the record: the checkpoint by its file name only
        shown = {k: v for k, v in vars(args).items() if k != "json"}
        shown["checkpoint"] = args.checkpoint and os.path.basename(args.checkpoint)
        json.dump({"args": shown, "grad_norms": rows, "losses": logged, "posterior": posterior,
                   "vr_share_encoder": share}, f, indent=1)


if __name__ == "__main__":
    main()
