"""One prepared check of the GPU path, end to end (issue 14): ``python bench/gpu_check.py``.

On a CUDA machine (≈ 8 minutes on one H100), each row of one table is a check:

- ``update <agent>`` — each agent at the ``paper`` preset (batch 50 × 64), a whole
  ``scratch`` update (world model, imagination, actor, critic): 1 warm-up and
  5 timed updates; s/update and peak ``torch.cuda.max_memory_allocated``. The warm-up runs
  under :class:`agents.dreamer.discipline.DeviceDiscipline`: any host sync, CPU-made tensor
  or cross-device generator inside the update fails the row.
- ``checkpoint <agent>`` — save → load into a fresh agent → one more update on the GPU;
  the generator's state and the parameters must come back exactly.
- ``ood-eval smoke`` — one DreamerV3 smoke job with the default ``device`` (``auto``);
  its log must say it ran on CUDA.
- ``ray 2 jobs`` — ``--backend ray --gpus-per-job 0.5``: two jobs share the GPU.

It exits non-zero if any check fails. Without CUDA it says so in one line and exits 0.
``--device cpu --dry`` runs the same checks at the tiny preset on the CPU (the tests use
it, so the script is known to work before a GPU is at hand).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import traceback

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

ENV = "OOD/CheetahRun-Train-v0"
AGENTS = ("dreamerv3", "dreamsac")


def _agent(name: str, preset: str, device: str, seed: int = 0, **over):
    import gymnasium as gym
    from ood_suite.evaluator import registry
    cls = registry.load(name)
    obs = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    act = gym.spaces.Box(-1.0, 1.0, (6,), np.float32)
    return cls(obs, act, {"preset": preset, "device": device, **over}, seed=seed)


def _batch(b: int, t: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    batch = {"obs": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
             "action": rng.uniform(-1, 1, (b, t, 6)).astype(np.float32),
             "reward": rng.normal(size=(b, t)).astype(np.float32),
             "is_first": np.zeros((b, t), bool), "is_terminal": np.zeros((b, t), bool)}
    batch["is_first"][:, 0] = True
    batch["is_first"][0, t // 2] = True
    return batch


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def check_updates(name: str, preset: str, device: str, updates: int, tmp: str) -> list[dict]:
    from agents.dreamer.discipline import DeviceDiscipline
    from ood_suite.evaluator.agent import SCRATCH
    agent = _agent(name, preset, device)
    dev = agent.device
    agent.begin_phase(SCRATCH)          # the whole update: world model, actor, critic
    batch = _batch(agent.cfg["batch_size"], agent.cfg["seq_len"])
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    from agents.dreamer.agent import host_metrics
    with DeviceDiscipline(dev) as watch:          # warm-up: the update itself, watched
        warm = agent._update(batch, SCRATCH)
    host_metrics(warm)                            # train()'s one sync, after the update
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(updates):
        metrics = agent.train(batch)
    _sync(dev)
    per = (time.perf_counter() - t0) / updates
    peak = (f"{torch.cuda.max_memory_allocated(dev) / 2**30:.2f} GiB"
            if dev.type == "cuda" else "-")
    finite = all(np.isfinite(v) for v in metrics.values())
    problems = watch.problems[:3] + ([] if finite else ["non-finite metrics"])
    rows = [{"check": f"update {name}", "ok": not problems,
             "detail": (f"{preset}, batch {agent.cfg['batch_size']}x{agent.cfg['seq_len']} "
                        f"on {dev}: {per:.3f} s/update, peak {peak}"
                        + ("" if not problems else "; " + "; ".join(problems)))}]
    # save -> load into a fresh agent -> resume on the device
    path = os.path.join(tmp, f"{name}.ckpt")
    agent.save(path)
    fresh = _agent(name, preset, device, seed=7)
    fresh.load(path)
    fresh.resume_phase(SCRATCH)
    same_gen = torch.equal(fresh.generator.get_state(), agent.generator.get_state())
    same_params = all(torch.equal(a, b) for a, b in zip(agent.wm.state_dict().values(),
                                                       fresh.wm.state_dict().values()))
    on_device = all(p.device.type == dev.type for p in fresh.wm.parameters())
    fresh.train(batch)
    ok = same_gen and same_params and on_device
    rows.append({"check": f"checkpoint {name}", "ok": ok,
                 "detail": f"save/load/resume on {dev}: generator {'=' if same_gen else '≠'}, "
                           f"parameters {'=' if same_params else '≠'}, "
                           f"on {dev.type}: {on_device}"})
    return rows


def _ood_eval(args: list[str], tmp: str, timeout: int) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
               PYTHONPATH=os.pathsep.join(p for p in (ROOT, os.environ.get("PYTHONPATH")) if p))
    cmd = [sys.executable, "-m", "ood_suite.evaluator.cli", "run", *args,
           "--results", os.path.join(tmp, "results.sqlite"), "--runs-dir",
           os.path.join(tmp, "runs"), "--no-progress", "--no-tensorboard"]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout,
                          cwd=ROOT)


def _short(settings: dict) -> list[str]:
    return ["--set"] + [f"{k}={json.dumps(v)}" for k, v in settings.items()]


def check_eval(device_type: str, dry: bool, tmp: str) -> dict:
    settings = {"pretrain_steps": 200, "adapt_steps": 200, "eval_episodes": 1,
                "episode_steps": 100}
    if dry:
        settings.update(pretrain_steps=40, adapt_steps=40, episode_steps=20, prefill=10)
    p = _ood_eval(["--agent", "dreamerv3", "--env", ENV, "--protocol", "zeroshot",
                   "--budget", "smoke", "--seeds", "0", *_short(settings)],
                  os.path.join(tmp, "eval"), 600)
    where = [line.split("agent on ", 1)[1] for line in p.stderr.splitlines()
             if "agent on " in line]
    ok = p.returncode == 0 and bool(where) and where[0].startswith(device_type)
    tail = "" if ok else " | " + " ".join(p.stderr.strip().splitlines()[-2:])[-300:]
    return {"check": "ood-eval smoke", "ok": ok,
            "detail": f"dreamerv3 zeroshot, default device: rc {p.returncode}, agent on "
                      f"{where[0] if where else '?'}{tail}"}


def check_ray(device_type: str, dry: bool, tmp: str) -> dict:
    try:
        import ray  # noqa: F401
    except ImportError:
        return {"check": "ray 2 jobs", "ok": False, "detail": "ray is not installed"}
    settings = {"pretrain_steps": 200, "adapt_steps": 200, "eval_episodes": 1,
                "episode_steps": 100}
    if dry:
        settings.update(pretrain_steps=40, adapt_steps=40, episode_steps=20, prefill=10)
    gpus = [] if device_type != "cuda" else ["--gpus-per-job", "0.5"]
    p = _ood_eval(["--agent", "dreamerv3", "--env", ENV, "--protocol", "zeroshot",
                   "--budget", "smoke", "--seeds", "0", "1", "--backend", "ray",
                   "--workers", "2", *gpus, *_short(settings)], os.path.join(tmp, "ray"), 600)
    where = sorted(line.split("agent on ", 1)[1] for line in p.stderr.splitlines()
                   if "agent on " in line)
    ok = (p.returncode == 0 and "2 done" in p.stderr and len(where) == 2
          and all(w.startswith(device_type) for w in where))
    tail = "" if ok else " | " + " ".join(p.stderr.strip().splitlines()[-2:])[-300:]
    return {"check": "ray 2 jobs", "ok": ok,
            "detail": f"--gpus-per-job {'0.5' if gpus else '-'}: rc {p.returncode}; "
                      + "; ".join(where) + tail}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default=None, help="default: cuda if available")
    ap.add_argument("--dry", action="store_true",
                    help="tiny preset, short jobs (a check of the script itself)")
    ap.add_argument("--updates", type=int, default=5)
    ap.add_argument("--agents", nargs="+", default=list(AGENTS))
    ap.add_argument("--skip-eval", action="store_true")
    ap.add_argument("--skip-ray", action="store_true")
    a = ap.parse_args(argv)
    if a.device is None:
        if not torch.cuda.is_available():
            print(f"gpu_check: CUDA is not available (torch {torch.__version__}); "
                  "nothing to check here")
            return 0
        a.device = "cuda"
    preset = "tiny" if a.dry else "paper"
    device_type = torch.device(a.device).type
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="gpu_check-") as tmp:
        for name in a.agents:
            try:
                rows += check_updates(name, preset, a.device, a.updates, tmp)
            except Exception as e:
                rows.append({"check": f"update {name}", "ok": False,
                             "detail": f"{type(e).__name__}: {e}"[:400]})
                traceback.print_exc()
            if device_type == "cuda":
                torch.cuda.empty_cache()
        for skip, fn in ((a.skip_eval, check_eval), (a.skip_ray, check_ray)):
            if not skip:
                try:
                    rows.append(fn(device_type, a.dry, tmp))
                except Exception as e:
                    rows.append({"check": fn.__name__, "ok": False,
                                 "detail": f"{type(e).__name__}: {e}"[:400]})
    machine = torch.cuda.get_device_name(0) if device_type == "cuda" else "cpu"
    print(f"\ngpu_check on {machine} (torch {torch.__version__}, preset {preset})\n")
    print("| check | ok | detail |\n|---|---|---|")
    for r in rows:
        print(f"| {r['check']} | {'yes' if r['ok'] else 'FAIL'} | {r['detail']} |")
    failed = [r["check"] for r in rows if not r["ok"]]
    print(f"\n{len(rows) - len(failed)} of {len(rows)} checks passed"
          + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
