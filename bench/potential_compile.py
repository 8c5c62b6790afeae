"""V's derivative three ways: autograd's double backward, torch.func, torch.compile (issue 16).

A leapfrog step of the separable H_phi needs ∂V/∂q with its graph (the actor's update
backpropagates through it; the world model's loss reaches V's parameters through it). With
``torch.autograd.grad(create_graph=True)`` that is a double backward: many small eager
ops, and torch.compile cannot take it. ``SeparableHamiltonian.potential_and_grad`` writes
V and ∂V/∂q as one first-order graph (``torch.func.grad``), which torch.compile can.

This times, in one process and round-robin, the forward of (V, ∂V/∂q) followed by the
backward of a loss on both (what one imagined step costs the actor's update), at the
preset's V and its imagination batch, for:

- ``autograd``: the integrators' eager path (``torch.autograd.grad``, ``create_graph``);
- ``func``: ``potential_and_grad`` eager (``compile_potential=false``);
- ``compiled``: ``potential_and_grad`` under torch.compile (the `small` preset's default).

and checks that the three give the same V, ∂V/∂q and gradients (with respect to q and
to V's parameters). The first call of ``compiled`` includes its compile time; run the
bench twice to see what the on-disk cache leaves of it.

``--updates N`` times whole pretraining updates instead (and imagination alone, the
preset's starts × 15 steps with the actor's backward), round-robin over DreamSAC with
``compile_potential`` off, DreamSAC with it on, and DreamerV3+RND, on
bench/dreamsac_speed.py's synthetic batch; and compares the two DreamSAC agents' losses
(same seed, same batches: the same numbers to float rounding).

    OMP_NUM_THREADS=1 python bench/potential_compile.py --preset small \\
        --out bench/results/potential_compile_small.json
    OMP_NUM_THREADS=1 python bench/potential_compile.py --preset small --updates 3 \\
        --out bench/results/potential_compile_small_update.json
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)                   # dreamsac_speed, for --updates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--starts", type=int, default=None,
                    help="batch of q (default: the preset's imagination starts)")
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "potential_compile.json"))
    ap.add_argument("--updates", type=int, default=0,
                    help="time N whole pretraining updates per agent instead")
    args = ap.parse_args()
    if args.updates:
        return updates(args)

    import torch
    from agents.dreamsac import integrators
    from agents.dreamsac.config import resolve_config
    from agents.dreamsac.hamiltonian import SeparableHamiltonian
    torch.set_num_threads(args.threads)
    cfg = resolve_config({"preset": args.preset})
    starts = args.starts or cfg["imag_starts"] or cfg["batch_size"] * cfg["seq_len"]
    torch.manual_seed(args.seed)
    kw = dict(width=cfg["ham_width"], layers=cfg["ham_layers"], heads=cfg["ham_heads"],
              n_rbf=cfg["ham_rbf"])
    d = cfg["slot_dim"] // 2
    eager = SeparableHamiltonian(d, cfg["spatial_dim"], compile=False, **kw)
    compiled = SeparableHamiltonian(d, cfg["spatial_dim"], compile=True, **kw)
    compiled.load_state_dict(eager.state_dict())
    # the integrators' create_graph path of an H without compile_potential: autograd's
    plain = integrators.Separable(eager.kinetic, eager.potential, eager.kinetic_grad)
    q0 = torch.randn(starts, cfg["num_slots"], d, generator=torch.Generator().manual_seed(1))
    w = torch.randn(q0.shape, generator=torch.Generator().manual_seed(2))
    variants = {
        "autograd": (plain, list(eager.V.parameters())),
        "func": (eager, list(eager.V.parameters())),
        "compiled": (compiled, list(compiled.V.parameters())),
    }

    def run(name):
        H, params = variants[name]
        q = q0.clone().requires_grad_(True)
        if name == "autograd":
            d_q, v = integrators._dH_dq_and_value(H, q, None, True)
        else:
            v, d_q = H.potential_and_grad(q)
        loss = (d_q * w).sum() + v.sum()
        grads = torch.autograd.grad(loss, [q] + params, allow_unused=True)
        return v, d_q, grads

    names = ["V", "dV/dq", "grad q"] + [f"grad {n}" for n, _ in eager.V.named_parameters()]

    def flat(result):
        v, d_q, grads = result
        return {k: t.detach() for k, t in zip(names, [v, d_q, *grads]) if t is not None}

    first = {}
    for name in variants:
        t = time.perf_counter()
        run(name)
        first[name] = time.perf_counter() - t
        print(f"{name:9s} first call {first[name]:7.2f} s", flush=True)
    ref = flat(run("autograd"))
    # a gradient that is zero in exact arithmetic (pair_logit's bias: softmax ignores
    # a constant shift of its logits) is rounding noise in both; it is not compared
    scale = max(float(t.abs().max()) for t in ref.values())
    compared = [k for k, t in ref.items() if float(t.abs().max()) > 1e-6 * scale]
    error = {}
    for name in ("func", "compiled"):
        out = flat(run(name))
        error[name] = max(float((ref[k] - out[k]).abs().max() / ref[k].abs().max())
                          for k in compared)
        print(f"{name:9s} max relative difference to autograd over {len(compared)} of "
              f"{len(ref)} tensors: {error[name]:.2e}")
    times = {n: [] for n in variants}
    for _ in range(args.reps):
        for name in variants:                      # round-robin: the noise hits all alike
            t = time.perf_counter()
            run(name)
            times[name].append(time.perf_counter() - t)
    med = {n: statistics.median(v) for n, v in times.items()}
    for name in variants:
        print(f"{name:9s} median {1e3 * med[name]:7.1f} ms  "
              f"({med['autograd'] / med[name]:.2f}x autograd)")
    out = {"args": vars(args), "torch": torch.__version__, "starts": starts,
           "first_call_s": first, "median_s": med, "times_s": times,
           "max_rel_diff_to_autograd": error}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print("wrote", args.out)


def updates(args) -> None:
    import torch
    import dreamsac_speed as sp
    from ood_suite.evaluator.agent import PRETRAIN
    torch.set_num_threads(args.threads)
    kinds = {"dreamsac eager": ("dreamsac", {"compile_potential": False}),
             "dreamsac compiled": ("dreamsac", {"compile_potential": True}),
             "dreamerv3-rnd": ("dreamerv3-rnd", {})}
    agents = {}
    for name, (kind, over) in kinds.items():
        agent = sp.make(kind, args.preset, **over)
        agent.begin_phase(PRETRAIN)
        if kind == "dreamsac":
            agent.t_anneal, agent.env_steps = 100, 50        # w = 0.5: both terms computed
        agents[name] = agent
    batches = [sp.batch_for(agents["dreamerv3-rnd"].cfg, seed=i, reward=False)
               for i in range(args.updates + 1)]
    first, losses = {}, {n: [] for n in agents}
    for name, agent in agents.items():                 # warm-up (and the compile)
        t = time.perf_counter()
        losses[name].append(agent.train(batches[0]))
        first[name] = time.perf_counter() - t
        print(f"{name:18s} first update {first[name]:7.2f} s", flush=True)
    times = {n: [] for n in agents}
    for i in range(1, args.updates + 1):
        for name, agent in agents.items():
            cpu, _ = sp.timed(lambda: losses[name].append(agent.train(batches[i])))
            times[name].append(cpu)
        print(f"update {i}: " + ", ".join(f"{n} {times[n][-1]:.2f} s" for n in agents),
              flush=True)
    keys = [k for k in losses["dreamsac eager"][0] if k.endswith("loss")]
    diff = max(abs(a[k] - b[k]) / max(abs(a[k]), 1e-8) for a, b in
               zip(losses["dreamsac eager"], losses["dreamsac compiled"]) for k in keys)
    fns = {n: sp.imagine_fn(a, "leapfrog" if n.startswith("dreamsac") else None)
           for n, a in agents.items()}
    for f in fns.values():
        f()
    it = {n: [] for n in fns}
    for _ in range(max(3, args.updates)):
        for n, f in fns.items():
            it[n].append(sp.timed(f)[0])
    imag = {n: statistics.median(v) for n, v in it.items()}
    med = {n: statistics.median(v) for n, v in times.items()}
    for n in agents:
        print(f"{n:18s} update {med[n]:6.2f} s ({med[n] / med['dreamerv3-rnd']:.2f}x "
              f"DreamerV3+RND), imagination {imag[n]:6.3f} s "
              f"({imag[n] / imag['dreamerv3-rnd']:.2f}x the RSSM's)")
    print(f"largest relative difference of a loss, eager vs compiled: {diff:.1e}")
    out = {"args": vars(args), "torch": torch.__version__, "first_update_s": first,
           "update_cpu_s": times, "update_median_cpu_s": med, "imagination_cpu_s": it,
           "imagination_median_cpu_s": imag, "loss_max_rel_diff": diff,
           "loadavg": os.getloadavg()}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
