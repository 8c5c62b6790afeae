"""DreamSAC's posterior pass, eager against compiled slot attention (issue 16).

The world model's ``observe`` runs the slot-attention posterior step by step over a
sequence (T steps × ``slot_iters`` rounds, each a few dozen small ops, forward and
backward): the candidate named in bench/README.md after V's derivative was compiled.
This times, in one process and round-robin, ``observe`` over the preset's B × T
sequence with the backward of a loss on the posterior and the prior, for

- ``eager``: the agent as it is;
- ``compiled``: the same agent object with its per-step modules (the SAVi predictor,
  slot attention, the posterior head) under ``torch.compile`` — first-order graphs, so
  inductor takes their backward too,

and reports how far apart their loss and gradients are (those with respect to the
embedding and to the posterior's parameters). Process CPU time, medians; the first
compiled call (its compile) is reported apart.

    OMP_NUM_THREADS=1 python bench/posterior_compile.py --preset small \\
        --out bench/results/posterior_compile_small.json
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)                   # dreamsac_speed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    import torch
    torch.set_num_threads(args.threads)
    from dreamsac_speed import make

    agent = make("dreamsac", args.preset)
    dyn = agent.wm.dynamics
    b, t = agent.cfg["batch_size"], agent.cfg["seq_len"]
    gen = torch.Generator().manual_seed(0)
    embed = torch.randn(b, t, dyn.locations * dyn.loc_dim, generator=gen)
    action = torch.rand(b, t, dyn.action_dim, generator=gen) * 2 - 1
    first = torch.zeros(b, t, dtype=torch.bool)
    first[:, 0] = True
    eager = {name: getattr(dyn, name) for name in ("predictor", "slot_attn", "post_net")}
    compiled = {name: torch.compile(m) for name, m in eager.items()}
    params = dyn.posterior_parameters()

    def run(modules):
        for name, m in modules.items():
            setattr(dyn, name, m)
        dyn.generator = torch.Generator().manual_seed(1)     # the same posterior samples
        e = embed.clone().requires_grad_(True)
        post, prior = dyn.observe(e, action, first)
        loss = (post["z"].square().mean() + post["std"].mean()
                + (prior["mean"] - post["mean"].detach()).square().mean())
        grads = torch.autograd.grad(loss, [e] + params, allow_unused=True)
        return loss.detach(), grads

    t0 = time.perf_counter()
    loss_c, grads_c = run(compiled)
    first_call = time.perf_counter() - t0
    loss_e, grads_e = run(eager)
    # each gradient against its own scale; a parameter whose gradient is zero up to
    # rounding in both (a LayerNorm bias before a softmax over slots, which ignores a
    # shift) has no scale of its own, so the embedding's sets it
    scale = grads_e[0].abs().max().item()
    names = ["embed"] + [n for p in params for n, q in dyn.named_parameters() if q is p]
    diffs = {n: ((ge - gc).abs().max() / max(ge.abs().max().item(), 1e-3 * scale)).item()
             for n, ge, gc in zip(names, grads_e, grads_c) if ge is not None}
    worst = max(diffs, key=diffs.get)
    times = {"eager": [], "compiled": []}
    for _ in range(args.reps):
        for name, modules in (("eager", eager), ("compiled", compiled)):
            c0 = time.process_time()
            run(modules)
            times[name].append(time.process_time() - c0)
    med = {k: statistics.median(v) for k, v in times.items()}
    out = {"preset": args.preset, "batch": [b, t], "threads": args.threads,
           "reps": args.reps, "first_compiled_call_wall_s": round(first_call, 1),
           "loss": {"eager": loss_e.item(), "compiled": loss_c.item()},
           "max_rel_grad_diff": {"tensor": worst, "value": diffs[worst],
                                 "embed": diffs["embed"]},
           "observe_fwd_bwd_process_s": {k: round(v, 4) for k, v in med.items()},
           "all_process_s": {k: [round(x, 4) for x in v] for k, v in times.items()},
           "compiled_over_eager": round(med["compiled"] / med["eager"], 3),
           "load_avg": os.getloadavg()}
    print(json.dumps(out, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
