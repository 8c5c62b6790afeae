"""How much arithmetic DreamSAC's update does against DreamerV3+RND's: FLOPs by part.

The speed issue asks for DreamSAC's pretraining update within 1.3x of DreamerV3+RND's at
the `small` and at the `paper` preset, and for its imagination within 1.5x of the RSSM's.
An exact rewrite changes how the arithmetic runs, not how much there is; so where the
FLOP ratio alone exceeds a target, no rewrite of the same model meets it on hardware
that is busy doing arithmetic (this CPU's matmuls already run near its peak:
bench/update_floor.py). This script counts, with ``torch.utils.flop_counter``, the
matmul and convolution FLOPs (forward, backward and the double backward of the
Hamiltonian's derivatives) of:

- one pretraining update of each agent (world model, intrinsic stream and behaviour);
- imagination alone (the preset's starts over the horizon, forward and backward, as in
  bench/dreamsac_speed.py): DreamSAC's leapfrog against the RSSM;

with the number of ops dispatched (each a kernel launch in eager mode: where the FLOP
ratio is small and the time ratio large, the difference is op count, not arithmetic),
and times the same block once more in process CPU time, without the counter; and the
same for the parts of one imagined step of DreamSAC at the preset's starts (H_ϕ's
forward, its derivative, the derivative with ``create_graph`` and the backward through
it, g_ϕ), timed as medians of 7.

    OMP_NUM_THREADS=1 python bench/dreamsac_flops.py --preset small
    OMP_NUM_THREADS=1 python bench/dreamsac_flops.py --preset paper --set batch_size=4
    OMP_NUM_THREADS=1 python bench/dreamsac_flops.py --preset paper --set batch_size=4 \
        --sac-set ham_separable=true

Writes bench/results/dreamsac_flops_<preset>[_<overrides>].json (``--out`` to change).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import dreamsac_speed as speed  # noqa: E402  (bench/ is this script's folder)

HERE = os.path.dirname(os.path.abspath(__file__))
MM_OPS = ("mm", "addmm", "bmm", "baddbmm")
CONV_OPS = ("convolution", "_convolution", "convolution_backward")


class FlopCount(TorchDispatchMode):
    """Matmul and convolution FLOPs of the ops run inside the block, by op family.

    ``torch.utils.flop_counter``'s formulas, without FlopCounterMode's module hooks,
    which break ``autograd.grad`` (the Hamiltonian's derivatives): every op that reaches
    the dispatcher is counted, the double backward's included."""

    def __init__(self) -> None:
        super().__init__()
        self.flops = {"matmul": 0, "conv": 0, "other": 0}
        self.calls = 0          # every op dispatched: what eager mode pays a launch for

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        self.calls += 1
        packet = func._overloadpacket
        if packet in flop_registry:
            n = flop_registry[packet](*args, **kwargs, out_val=out)
            name = packet.__name__
            family = "matmul" if name in MM_OPS else "conv" if name in CONV_OPS else "other"
            self.flops[family] += int(n)
        return out

    def gflops(self) -> dict[str, float]:
        total = sum(self.flops.values())
        return {"total": round(total / 1e9, 3),
                **{k: round(v / 1e9, 3) for k, v in self.flops.items()}, "ops": self.calls}


def counted(fn) -> tuple[dict[str, float], float]:
    """(GFLOPs of ``fn()``, its process seconds without the counter, measured after)."""
    with FlopCount() as counter:
        fn()
    t0 = time.process_time()
    fn()
    return counter.gflops(), time.process_time() - t0


def step_parts(agent) -> dict[str, dict]:
    """Ops, GFLOPs and median process ms of the pieces of one imagined DreamSAC step."""
    dyn = agent.wm.dynamics
    H, g = dyn.ham.H, dyn.ham.g
    n = agent.cfg["imag_starts"] or agent.cfg["batch_size"] * agent.cfg["seq_len"]
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(n, dyn.n, dyn.d, generator=gen).requires_grad_(True)
    p = torch.randn(n, dyn.n, dyn.d, generator=gen).requires_grad_(True)
    energy = (lambda: H.potential(q)) if dyn.ham.separable else (lambda: H(q, p))

    def forward():
        with torch.no_grad():
            energy()

    def derivative():
        torch.autograd.grad(energy().sum(), q)

    def derivative_and_backward():
        (d,) = torch.autograd.grad(energy().sum(), q, create_graph=True)
        d.square().sum().backward()

    def input_matrix():
        g(q).sum().backward()

    out = {}
    for name, fn in (("energy forward", forward), ("dE/dq (first order)", derivative),
                     ("dE/dq with create_graph + backward", derivative_and_backward),
                     ("g forward + backward", input_matrix)):
        fn()
        with FlopCount() as c:
            fn()
        ts = []
        for _ in range(7):
            t0 = time.process_time()
            fn()
            ts.append(time.process_time() - t0)
        out[name] = {**c.gflops(), "ms": round(1000 * sorted(ts)[3], 2)}
    return {"starts": n, "separable": dyn.ham.separable, **out}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides of every agent, e.g. batch_size=4")
    ap.add_argument("--sac-set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides of DreamSAC alone, e.g. ham_separable=true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    speed.OVERRIDES.update(speed.parse_set(args.set))
    speed.SAC_OVERRIDES.update(speed.parse_set(args.sac_set))
    from ood_suite.evaluator.agent import PRETRAIN, SCRATCH
    tag = args.preset + "".join(f"_{k}{v}" for k, v in
                                {**speed.OVERRIDES, **speed.SAC_OVERRIDES}.items())
    out_path = args.out or os.path.join(HERE, "results", f"dreamsac_flops_{tag}.json")
    res: dict = {"preset": args.preset, "overrides": dict(speed.OVERRIDES),
                 "dreamsac_overrides": dict(speed.SAC_OVERRIDES),
                 "torch": torch.__version__, "update": {}, "imagination": {}}
    for kind in ("dreamsac", "dreamerv3-rnd"):
        agent = speed.setup(kind, args.preset, PRETRAIN)
        batch = speed.batch_for(agent.cfg, reward=False)
        agent.train(batch)                                   # warm-up: lazy state, caches
        flops, secs = counted(lambda: agent.train(batch))
        res["update"][kind] = {**flops, "cpu_s": round(secs, 3)}
        res["batch"] = [agent.cfg["batch_size"], agent.cfg["seq_len"]]
        print(kind, "update", res["update"][kind], flush=True)
    for kind, label in (("dreamsac", "dreamsac leapfrog"), ("dreamerv3", "rssm")):
        agent = speed.setup(kind, args.preset, SCRATCH)
        run = speed.imagine_fn(agent, "leapfrog" if kind == "dreamsac" else None)
        run()
        flops, secs = counted(run)
        res["imagination"][label] = {**flops, "cpu_s": round(secs, 3)}
        print(label, "imagination", res["imagination"][label], flush=True)
    res["imagined_step_parts"] = step_parts(speed.setup("dreamsac", args.preset, SCRATCH))
    print("parts", res["imagined_step_parts"], flush=True)
    u, im = res["update"], res["imagination"]
    res["ratio"] = {
        "update flops (dreamsac / dreamerv3-rnd)": round(u["dreamsac"]["total"] / u["dreamerv3-rnd"]["total"], 3),
        "update cpu time": round(u["dreamsac"]["cpu_s"] / u["dreamerv3-rnd"]["cpu_s"], 3),
        "imagination flops (leapfrog / rssm)": round(im["dreamsac leapfrog"]["total"] / im["rssm"]["total"], 3),
        "imagination cpu time": round(im["dreamsac leapfrog"]["cpu_s"] / im["rssm"]["cpu_s"], 3),
        "update ops": round(u["dreamsac"]["ops"] / u["dreamerv3-rnd"]["ops"], 3),
        "imagination ops": round(im["dreamsac leapfrog"]["ops"] / im["rssm"]["ops"], 3)}
    # the rate each ran at: GFLOP per process second (overhead shows as a low rate)
    res["gflop_per_s"] = {f"{part} {k}": round(v["total"] / max(v["cpu_s"], 1e-9), 1)
                          for part, d in (("update", u), ("imagination", im)) for k, v in d.items()}
    os.makedirs(os.path.dirname(out_path), exist_ok=True)
    with open(out_path, "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps({k: res[k] for k in ("batch", "ratio", "gflop_per_s")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
