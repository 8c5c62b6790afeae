"""Cost per step of each integrator with each H_phi form, as ratios measured in one run.

DreamSAC's configuration: N = 6 slots of 64 + 64, H_phi with 4 layers / 4 heads / width
128, g_phi 3 × 128 ELU, |A| = 6. Two regimes:
  imagine: a 15-step rollout under torch.no_grad() (create_graph=False), the actor-critic
           and acting path. The separable leapfrog carries ∂V/∂q between steps.
  train:   one step with create_graph=True, then backward of a loss on the next state into
           H_phi's parameters (the double backward of world-model training).
Time is the process's CPU time (one torch thread), which other load on a shared machine
disturbs far less than wall time. Configurations are interleaved across repeats, and the
median is kept, so the ratios share the machine's state.

    python bench/integrator_cost.py            # ~3 min on 1 core
    python bench/integrator_cost.py --quick
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from agents.dreamsac.hamiltonian import InputMatrixNet, InvariantHamiltonian, SeparableHamiltonian  # noqa: E402
from agents.dreamsac.integrators import count_grad_evals, get_integrator, rollout  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
N, D, A, HORIZON = 6, 64, 6, 15


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.batch, args.repeats = 32, 2
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    B = args.batch
    Hs = {"general": InvariantHamiltonian(D), "separable": SeparableHamiltonian(D)}
    g = InputMatrixNet(D, A)
    q, p = torch.randn(B, N, D), torch.randn(B, N, D)
    acts = torch.randn(HORIZON, B, A).clamp(-1, 1)

    def imagine(H, method):
        def run():
            with torch.no_grad():
                rollout(H, g, q, p, acts, method=method)
        return run, HORIZON

    def train(H, method):
        step = get_integrator(method)
        params = list(H.parameters())

        def run():
            q1, p1 = step(H, g, q, p, acts[0], create_graph=True)
            loss = q1.pow(2).mean() + p1.pow(2).mean()
            torch.autograd.grad(loss, params, allow_unused=True)
        return run, 1

    def h_eval(H):
        def run():
            with torch.no_grad():
                H(q, p)
        return run, 1

    configs = {}
    for form, H in Hs.items():
        configs[("H forward", form)] = h_eval(H)
        for m in ("euler", "symplectic_euler", "leapfrog"):
            configs[("imagine", form, m)] = imagine(H, m)
            configs[("train", form, m)] = train(H, m)

    grad_evals = {}
    for key, (fn, steps) in configs.items():
        with count_grad_evals() as c:
            fn()                                          # warm-up, and count
        grad_evals[key] = c.n / steps
    times = {k: [] for k in configs}
    for _ in range(args.repeats):
        for key, (fn, steps) in configs.items():
            t0 = time.process_time()
            fn()
            times[key].append((time.process_time() - t0) / steps)
    med = {k: statistics.median(v) for k, v in times.items()}

    rows = []
    base = {"imagine": med[("imagine", "general", "euler")], "train": med[("train", "general", "euler")]}
    for key, t in med.items():
        if key[0] == "H forward":
            rows.append({"regime": "H forward", "H": key[1], "integrator": "-", "ms_per_step": 1e3 * t,
                         "grad_evals_per_step": 0})
            continue
        regime, form, m = key
        rows.append({"regime": regime, "H": form, "integrator": m, "ms_per_step": 1e3 * t,
                     "grad_evals_per_step": grad_evals[key],
                     "ratio_to_general_euler": t / base[regime],
                     "ratio_to_euler_same_H": t / med[(regime, form, "euler")]})
    print(f"batch {B}, {N} slots × {D}, |A| = {A}, threads {args.threads}, median of {args.repeats}")
    print(f"{'regime':9s} {'H':9s} {'integrator':17s} {'ms/step':>8s} {'grads':>5s} {'÷gen.Euler':>10s} {'÷Euler':>7s}")
    for r in rows:
        print(f"{r['regime']:9s} {r['H']:9s} {r['integrator']:17s} {r['ms_per_step']:8.2f} "
              f"{r['grad_evals_per_step']:5.2f} {r.get('ratio_to_general_euler', float('nan')):10.2f} "
              f"{r.get('ratio_to_euler_same_H', float('nan')):7.2f}")
    if args.quick:
        return
    RESULTS.mkdir(exist_ok=True)
    out = {"batch": B, "slots": N, "slot_dim": D, "action_dim": A, "imagine_horizon": HORIZON,
           "threads": args.threads, "repeats": args.repeats, "clock": "process CPU time", "rows": rows,
           "machine": platform.processor() or platform.machine(), "torch": torch.__version__,
           "load_average_1min_at_end": os.getloadavg()[0]}
    (RESULTS / "hamiltonian_integrator_cost.json").write_text(json.dumps(out, indent=1))
    print("wrote", RESULTS / "hamiltonian_integrator_cost.json")


if __name__ == "__main__":
    main()
