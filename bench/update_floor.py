"""How close one DreamerV3 update is to what this CPU can do: FLOPs, kernel rates, floor.

The speed issue asks for an update at DreamerV3's DMC-vision size (deter 512, CNN depth
32, 2 x 512 MLPs, batch 16 x 64) in half of dreamerv3-torch's time. Both compute the same
network, so that is a question of how much of our time is not matmul and convolution
arithmetic. This script answers it on the machine it runs on:

1. the FLOPs of one update (world model + actor-critic, forward and backward), counted by
   ``torch.utils.flop_counter`` per operator family (matmuls, convolutions);
2. the single-thread rate of those kernels at the update's shapes: matmul (the imagination
   and head shapes), and each encoder / decoder convolution forward + backward in
   channels-last (what the model uses), NCHW, and two rewrites of a stride-2 4 x 4
   convolution (space-to-depth + a 2 x 2 convolution; unfold + matmul);
3. the cost of allocating instead of reusing memory (a 32 MiB elementwise op into a fresh
   tensor vs into a preallocated one);
4. the process time of one update, and the floor: FLOPs / kernel rate, i.e. the time the
   arithmetic takes at the measured rates with zero overhead around it.

    OMP_NUM_THREADS=1 python bench/update_floor.py [--anchor-ratio 1.24]

``--anchor-ratio`` (dreamerv3-torch's time over ours, from
../shared/anchors/anchor_dreamer_speed.py run beside it) adds the best ratio an exact
rewrite could reach: that ratio over the floor's fraction of our update (all overhead
gone). Writes bench/results/update_floor.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym  # noqa: E402

from agents.dreamer.agent import DreamerV3  # noqa: E402
from dreamer_speed import batch_for  # noqa: E402  (bench/ is this script's folder)
from ood_suite.evaluator.agent import SCRATCH  # noqa: E402

HERE = Path(__file__).resolve().parent
MM_OPS = ("mm", "addmm", "bmm", "baddbmm")
CONV_OPS = ("convolution", "_convolution", "convolution_backward")


def cpu_time(fn, reps: int) -> float:
    """Process seconds per call (one thread: the machine's other load barely moves it)."""
    fn()
    t0 = time.process_time()
    for _ in range(reps):
        fn()
    return (time.process_time() - t0) / reps


def make_agent(batch: int, length: int) -> tuple[DreamerV3, dict]:
    obs = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    act = gym.spaces.Box(-1, 1, (6,), np.float32)
    agent = DreamerV3(obs, act, {"preset": "paper", "batch_size": batch, "seq_len": length,
                                 "device": "cpu"})
    agent.begin_phase(SCRATCH)
    return agent, batch_for(agent.cfg, 6)


def update_flops(agent, data) -> dict[str, float]:
    counter = FlopCounterMode(display=False)
    with counter:
        agent.train(data)
    fam = {"matmul": 0.0, "conv": 0.0, "other": 0.0}
    for op, n in counter.get_flop_counts()["Global"].items():
        name = str(op).split(".")[-1] if "." in str(op) else str(op)
        name = name.replace("aten::", "")
        kind = ("matmul" if name in MM_OPS else "conv" if name in CONV_OPS else "other")
        fam[kind] += float(n)
    return fam


def matmul_rate(rows: int) -> dict[str, float]:
    """GFLOP/s of the update's matmul shapes: heads (1536 -> 512), GRU (1024 -> 1536),
    hidden (512 -> 512), and their backward products."""
    out = {}
    for name, (m, k, n) in {"feat->512": (rows, 1536, 512), "gru 1024->1536": (rows, 1024, 1536),
                            "512->512": (rows, 512, 512),
                            "weight grad 512x1536": (512, rows, 1536)}.items():
        a, b = torch.randn(m, k), torch.randn(k, n)
        out[name] = 2 * m * k * n / cpu_time(lambda: a @ b, 3) / 1e9
    return out


def conv_rates(n: int) -> dict[str, dict[str, float]]:
    """Forward + backward GFLOP/s of each encoder conv (and decoder transposed conv) at
    batch ``n`` in four formulations."""
    out: dict[str, dict[str, float]] = {}
    for cin, cout, res in [(3, 32, 64), (32, 64, 32), (64, 128, 16), (128, 256, 8)]:
        w = torch.randn(cout, cin, 4, 4, requires_grad=True)
        x = torch.randn(n, cin, res, res, requires_grad=cin != 3)
        g = torch.randn(n, cout, res // 2, res // 2)
        mults = 2 if cin == 3 else 3            # forward, weight grad (+ input grad)
        flops = mults * 2 * n * (res // 2) ** 2 * cout * cin * 16
        cl = x.detach().contiguous(memory_format=torch.channels_last).requires_grad_(cin != 3)
        gcl = g.contiguous(memory_format=torch.channels_last)

        def direct(xx=cl, gg=gcl):
            F.conv2d(xx, w, stride=2, padding=1).backward(gg)

        def nchw():
            F.conv2d(x, w, stride=2, padding=1).backward(g)

        def space_to_depth():
            # pad, fold each 2 x 2 block into channels, then a stride-1 2 x 2 conv with
            # the kernel rearranged: the same products, summed in another order
            xs = F.pixel_unshuffle(F.pad(cl, (1, 1, 1, 1)), 2)
            w2 = w.reshape(cout, cin, 2, 2, 2, 2).permute(0, 1, 3, 5, 2, 4)
            F.conv2d(xs.contiguous(memory_format=torch.channels_last),
                     w2.reshape(cout, cin * 4, 2, 2)).backward(gcl)

        def unfold_matmul():
            cols = F.unfold(x, 4, padding=1, stride=2)
            torch.matmul(w.reshape(cout, -1), cols).backward(g.reshape(n, cout, -1))

        out[f"conv {cin}->{cout} @{res}"] = {"gflop": flops / 1e9} | {
            name: flops / cpu_time(fn, 2) / 1e9 for name, fn in
            {"channels-last": direct, "nchw": nchw, "space-to-depth": space_to_depth,
             "unfold+matmul": unfold_matmul}.items()}
    for cin, cout, res in [(256, 128, 4), (128, 64, 8), (64, 32, 16), (32, 3, 32)]:
        w = torch.randn(cin, cout, 4, 4, requires_grad=True)
        x = torch.randn(n, cin, res, res)
        g = torch.randn(n, cout, res * 2, res * 2)
        flops = 3 * 2 * n * res * res * cout * cin * 16
        rates = {"gflop": flops / 1e9}
        for name, fmt in (("channels-last", torch.channels_last), ("nchw", torch.contiguous_format)):
            xx = x.contiguous(memory_format=fmt).requires_grad_()
            gg = g.contiguous(memory_format=fmt)
            rates[name] = flops / cpu_time(
                lambda: F.conv_transpose2d(xx, w, stride=2, padding=1).backward(gg), 2) / 1e9
        out[f"deconv {cin}->{cout} @{res}"] = rates
    return out


def allocation_cost() -> dict[str, float]:
    x = torch.randn(16384, 512)          # 32 MiB, one imagination-sized activation
    buf = torch.empty_like(x)
    fresh = cpu_time(lambda: x * 2.0, 10)
    reused = cpu_time(lambda: torch.mul(x, 2.0, out=buf), 10)
    return {"fresh_ms": fresh * 1e3, "preallocated_ms": reused * 1e3}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--length", type=int, default=64)
    ap.add_argument("--anchor-ratio", type=float, default=None,
                    help="dreamerv3-torch's time / ours, measured beside this run")
    ap.add_argument("--conv-batch", type=int, default=1024, help="images per conv timing")
    ap.add_argument("--json", default=str(HERE / "results" / "update_floor.json"))
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    agent, data = make_agent(args.batch, args.length)
    agent.train(data)                                        # warm-up
    update_s = cpu_time(lambda: agent.train(data), 2)
    flops = update_flops(agent, data)
    rows = args.batch * args.length
    mm = matmul_rate(rows * 16)      # imagination: 16 states of every start
    conv = conv_rates(min(rows, args.conv_batch))
    alloc = allocation_cost()
    mm_rate = float(np.median(list(mm.values())))
    # each layer's share of the update's conv FLOPs at its own channels-last rate
    scale = rows / min(rows, args.conv_batch)
    conv_s = sum(v["gflop"] * scale / v["channels-last"] for v in conv.values())
    conv_gflop = sum(v["gflop"] * scale for v in conv.values())
    floor = flops["matmul"] / (mm_rate * 1e9) + conv_s
    res = {"update_process_s": update_s, "flops": flops, "matmul_gflops": mm,
           "conv_layers_gflop": conv_gflop,
           "conv_gflops": conv, "allocation_32MiB": alloc,
           "floor_s": floor, "floor_fraction": floor / update_s,
           "anchor_ratio": args.anchor_ratio, "threads": torch.get_num_threads(),
           "torch": torch.__version__, "cpu": os.uname().machine}
    Path(args.json).write_text(json.dumps(res, indent=1))
    print(f"one update, process time: {update_s:.2f} s")
    print(f"FLOPs: matmul {flops['matmul'] / 1e9:.0f} G, conv {flops['conv'] / 1e9:.0f} G "
          f"(the layers timed below: {conv_gflop:.0f} G)")
    print("matmul GFLOP/s: " + ", ".join(f"{k} {v:.0f}" for k, v in mm.items()))
    for k, v in conv.items():
        print(f"{k} ({v['gflop'] * scale:.0f} GFLOP) GFLOP/s fwd+bwd: "
              + ", ".join(f"{n} {r:.0f}" for n, r in v.items() if n != "gflop"))
    print(f"32 MiB elementwise op: {alloc['fresh_ms']:.1f} ms into a fresh tensor, "
          f"{alloc['preallocated_ms']:.1f} ms into a preallocated one")
    print(f"floor (arithmetic at these rates, nothing else): {floor:.2f} s = "
          f"{100 * floor / update_s:.0f} % of the update")
    if args.anchor_ratio:
        print(f"dreamerv3-torch / ours now {args.anchor_ratio:.2f}x; with no overhead at all "
              f"at most {args.anchor_ratio * update_s / floor:.2f}x (the issue asks for 2x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
