"""The GPU path, checked on a CPU-only machine (issue 14).

- the DreamerV3 family computes exactly what it computed before (long runs stay valid);
- device discipline of one update: no host synchronisation, every factory names its
  device, every random draw uses a generator of its own device (a torch function mode,
  :class:`agents.dreamer.discipline.DeviceDiscipline`, watching the real update);
- checkpoints load on the CPU whatever the agent's device (a generator's state must stay
  a CPU byte tensor) and are data, never code (``weights_only``);
- ``device="auto"`` and job keys that do not depend on the device.
"""
from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest
import torch

from agents.dreamer.agent import (DreamerV3, DreamerV3ICM, DreamerV3P2E, DreamerV3RND,
                                  host_metrics)
from agents.dreamer.discipline import DeviceDiscipline
from agents.dreamer.runtime import resolve_device
from agents.dreamsac.agent import DreamSAC
from ood_suite.evaluator.agent import ADAPT_A, ADAPT_B, PRETRAIN, SCRATCH
from ood_suite.evaluator.protocols import JobRequest, resolve

from test_dreamer import ACT, OBS, synthetic_batch

REFERENCE = os.path.join(os.path.dirname(__file__), "data", "dreamer_family_reference.json")
FAMILY = [DreamerV3, DreamerV3RND, DreamerV3ICM, DreamerV3P2E]


def _reference() -> dict:
    with open(REFERENCE) as f:
        return json.load(f)


def _param_sum(agent) -> float:
    """The float64 sum of every floating-point tensor the update trains or keeps."""
    with torch.no_grad():
        return sum(float(v.double().sum()) for module in [agent.wm, agent.behavior,
                                                          *agent.streams]
                   for v in module.state_dict().values() if v.is_floating_point())


# --- the DreamerV3 family is unchanged ------------------------------------------------
@pytest.mark.parametrize("cls", FAMILY, ids=lambda c: c.name)
@pytest.mark.parametrize("phase", [PRETRAIN, SCRATCH, ADAPT_B])
def test_dreamer_family_updates_are_what_they_were(cls, phase):
    """Two fixed-seed updates (a mid-sequence episode start included) give the metrics and
    the parameters recorded from the code before this issue (commit 370a586): host-sync
    removal, tensor metrics and the device plumbing change nothing the running jobs
    compute. The metrics of both updates (the second one's depend on the first's
    parameters) and a float64 sum of the parameters are compared to float tolerance, not
    bit for bit: the same torch build rounds differently on another CPU (oneDNN picks its
    kernels by the CPU; the reference machine's losses against an AVX512 EPYC's: ≤ 1e-7
    relative), and CI runs on whatever machine it has. On one machine that commit's code
    and this one's give the same sums to the last bit."""
    ref = _reference()
    # the reference is the CPU's: on a GPU box auto would pick CUDA (TF32, other kernels)
    agent = cls(OBS, ACT, {"preset": "tiny", "imag_starts": 8, "device": "cpu"}, seed=3)
    agent.begin_phase(phase)
    for i in range(2):
        batch = synthetic_batch(2, 8, seed=i, reward=phase != PRETRAIN)
        batch["is_first"][1, 5] = True
        metrics = agent.train(batch)
    want = ref["updates"][f"{cls.name}/{phase}"]
    assert metrics.keys() == want["metrics"].keys()
    for k, v in want["metrics"].items():
        assert metrics[k] == pytest.approx(v, rel=1e-4, abs=1e-6), k
    assert _param_sum(agent) == pytest.approx(want["param_sum"], rel=1e-6)


def test_job_keys_do_not_depend_on_the_device_or_a_default_precision():
    for name in _reference()["config_hashes"]:
        agent, budget = name.split("/")
        protocol = "oracle" if agent == "oracle" else "zeroshot-b"
        base = resolve(JobRequest(agent, "CartpoleSwingup-v0", protocol, budget, 0)).config_hash
        for over in [(("device", "cuda:1"),), (("device", "cpu"),), (("precision", "fp32"),)]:
            job = resolve(JobRequest(agent, "CartpoleSwingup-v0", protocol, budget, 0, over))
            assert job.config_hash == base, (name, over)
    bf16 = resolve(JobRequest("dreamerv3", "CartpoleSwingup-v0", "zeroshot-b", "smoke", 0,
                           (("precision", "bf16"),)))
    plain = resolve(JobRequest("dreamerv3", "CartpoleSwingup-v0", "zeroshot-b", "smoke", 0))
    assert bf16.config_hash != plain.config_hash          # a precision changes results


# --- device ---------------------------------------------------------------------------
@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU fallback")
def test_auto_device_falls_back_to_cpu_and_cuda_fails_clearly():
    agent = DreamerV3(OBS, ACT, {"preset": "tiny"}, seed=0)
    assert DreamerV3.default_config("paper")["device"] == "auto"
    assert agent.device == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(RuntimeError, match="no CUDA device"):
        DreamerV3(OBS, ACT, {"preset": "tiny", "device": "cuda:1"}, seed=0)
    with pytest.raises(ValueError, match="precision"):
        DreamerV3(OBS, ACT, {"preset": "tiny", "precision": "fp16"}, seed=0)


@pytest.mark.parametrize("cls", [DreamerV3, DreamerV3P2E, DreamSAC], ids=lambda c: c.name)
@pytest.mark.parametrize("phase", [PRETRAIN, SCRATCH, ADAPT_A])
def test_an_update_never_syncs_and_keeps_every_tensor_on_the_device(cls, phase):
    """The update (everything in ``train`` but the final conversion of the metrics) makes
    no host synchronisation, names the device of every tensor it creates and draws every
    random number on its generator's device. The old code failed this: ``bool(is_first
    .any())`` at every step, ~20 ``.item()``, kornia's seed drawn with no ``device=`` from
    the agent's (on a GPU: CUDA) generator, InfoNCE's labels made on the CPU."""
    agent = cls(OBS, ACT, {"preset": "tiny"}, seed=0)
    agent.begin_phase(phase)
    batch = synthetic_batch(2, 8, reward=phase != PRETRAIN)
    batch["is_first"][0, 4] = True
    with DeviceDiscipline(agent.device) as watch:
        metrics = agent._update(batch, phase)
    assert watch.problems == []
    assert metrics and all(isinstance(v, (torch.Tensor, float)) for v in metrics.values())
    assert all(isinstance(v, float) for v in host_metrics(metrics).values())


def test_device_discipline_flags_what_it_is_meant_to(tmp_path):
    """The watcher itself, on calls made from this file (its root): each kind of fault is
    reported once, a deliberate host tensor is not."""
    x = torch.ones(3)
    gen = torch.Generator()
    with DeviceDiscipline("cuda", root=os.path.dirname(__file__)) as watch:
        x.sum().item()
        float(x.sum())
        bool(x.any())
        torch.zeros(2)                                     # no device=
        torch.ones(2, device=torch.device("cpu"))          # not the agent's device
        torch.randperm(4, generator=gen, device="cpu").tolist()   # host on purpose: fine
        x.new_zeros(2)                                     # inherits x's device: fine
    assert [s.split(": ", 1)[1] for s in watch.syncs] == [
        "host sync item()", "host sync float()", "host sync bool()"]
    assert [p.split(": ", 1)[1] for p in watch.misplaced] == [
        "torch.zeros without device=", "torch.ones on cpu, not the agent's cuda"]
    with DeviceDiscipline("cpu", root=os.path.dirname(__file__)) as watch:
        torch.randn(2, device="cpu", generator=gen)
        torch.randn(2, generator=gen, device=torch.device("cpu"))
    assert watch.problems == []


# --- checkpoints ----------------------------------------------------------------------
@pytest.mark.parametrize("cls", [DreamerV3RND, DreamSAC], ids=lambda c: c.name)
def test_load_reads_on_the_cpu_whatever_the_agents_device(cls, tmp_path):
    """The checkpoint is read onto the CPU and each tensor then goes where it belongs: the
    modules' to their device, the generator's state stays a CPU byte tensor. The agent's
    ``device`` is set to ``meta`` here, a second device type without values: the old
    ``torch.load(map_location=self.device)`` handed ``Generator.set_state`` a meta tensor
    (``TypeError: RNG state must be a torch.ByteTensor``, as a CUDA one on a GPU)."""
    agent = cls(OBS, ACT, {"preset": "tiny"}, seed=1)
    agent.begin_phase(PRETRAIN)
    agent.train(synthetic_batch(2, 8, reward=False))
    path = str(tmp_path / "agent")
    agent.save(path)
    fresh = cls(OBS, ACT, {"preset": "tiny"}, seed=5)
    fresh.device = torch.device("meta")
    fresh.load(path)
    assert torch.equal(fresh.generator.get_state(), agent.generator.get_state())
    for (k, a), (_, b) in zip(sorted(agent.wm.state_dict().items()),
                              sorted(fresh.wm.state_dict().items())):
        assert b.device.type == "cpu" and torch.equal(a, b), k


class _Payload:
    """Unpickling this runs code: what a foreign checkpoint can do to ``pickle.load``."""

    def __reduce__(self):
        return (os.makedirs, (os.environ["OOD_TEST_PWNED"],))


def test_a_checkpoint_is_data_never_code(tmp_path, monkeypatch):
    target = tmp_path / "pwned"
    monkeypatch.setenv("OOD_TEST_PWNED", str(target))
    agent = DreamerV3(OBS, ACT, {"preset": "tiny"}, seed=0)
    evil = tmp_path / "evil"
    state = agent.state_dict()
    state["extra"] = _Payload()
    torch.save(state, str(evil))
    with pytest.raises(ValueError) as err:
        agent.load(str(evil))
    assert not target.exists()                      # nothing of the file was run
    assert "not a loadable DreamerV3 checkpoint" in str(err.value)
    assert "\n" not in str(err.value)               # one line for the job's error
    corrupt = tmp_path / "corrupt"
    corrupt.write_bytes(b"\x80\x04not a checkpoint")
    with pytest.raises(ValueError, match="not a loadable"):
        agent.load(str(corrupt))
    torch.load(str(evil), weights_only=False)      # what the old load did: it runs
    assert target.exists()


# --- GPUs in the backends -------------------------------------------------------------
def _probe_jobs(seeds):
    from test_evaluator_helpers import ENV_A, tiny
    return [resolve(JobRequest("gpu_probe_agent:GpuProbeAgent", ENV_A, "zeroshot", "smoke", s,
                            tiny(pretrain_steps=40, adapt_steps=40, eval_episodes=1)))
            for s in seeds]


def _probes(path) -> dict[int, dict]:
    return {int(p.stem): json.loads(p.read_text()) for p in path.glob("*.json")}


def _run(jobs, backend, tmp_path):
    from ood_suite.evaluator import backends
    from ood_suite.evaluator.store import ResultsStore
    store = ResultsStore(str(tmp_path / "r.sqlite"))
    try:
        out = backends.run_grid(jobs, store, backend, runs_dir=str(tmp_path / "runs"))
    finally:
        store.close()
    assert len(out["done"]) == len(jobs), out


def test_local_workers_get_their_own_gpu_round_robin(tmp_path, monkeypatch):
    """Two GPUs visible to the driver (a machine without any: the ids are what matters),
    two workers: the concurrent jobs see one GPU each, different ones, as their only
    device; ``auto`` still resolves to the CPU where CUDA is absent."""
    from ood_suite.evaluator import backends
    probe = tmp_path / "probe"
    probe.mkdir()
    monkeypatch.setenv("OOD_GPU_PROBE_DIR", str(probe))
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "3,5")
    opts = {"runs_dir": str(tmp_path / "runs"), "tensorboard": False}
    backend = backends.LocalBackend(2, opts)
    assert backend.gpus == ["3", "5"]
    _run(_probe_jobs([0, 1]), backend, tmp_path)
    seen = _probes(probe)
    assert sorted(p["visible"] for p in seen.values()) == ["3", "5"]
    if not torch.cuda.is_available():
        assert {p["auto"] for p in seen.values()} == {"cpu"}
    # the driver's own environment is left as it was
    assert os.environ["CUDA_VISIBLE_DEVICES"] == "3,5"
    # least loaded first: a third job while two run goes to the first GPU again
    backend.procs = {"a": None, "b": None}
    backend.gpu_of = {"a": "3", "b": "5"}
    assert backend._next_gpu() == "3"
    backend.gpu_of = {"a": "3", "b": "3"}
    assert backend._next_gpu() == "5"
    # --gpus-per-job 0: CPU jobs, every GPU hidden
    hidden = backends.LocalBackend(1, opts, gpus_per_job=0)
    assert hidden._next_gpu() == ""


def test_the_job_log_says_which_device_the_agent_uses(tmp_path, monkeypatch):
    from ood_suite.evaluator import backends
    monkeypatch.setenv("OOD_GPU_PROBE_DIR", str(tmp_path))
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    lines: list[str] = []
    opts = {"runs_dir": str(tmp_path / "runs"), "tensorboard": False, "log": lines.append}
    _run(_probe_jobs([0]), backends.InlineBackend(opts), tmp_path)
    want = "agent on cpu, CUDA_VISIBLE_DEVICES=''"
    assert any(line.endswith(want) for line in lines), lines


def test_ray_tasks_ask_for_gpus_and_each_sees_its_own(tmp_path, monkeypatch):
    """A Ray node with two logical GPUs on a machine without any: with
    ``--gpus-per-job 1`` the two concurrent tasks get different GPUs (Ray's
    ``CUDA_VISIBLE_DEVICES``); with 0.5 each task sees one GPU and up to 4 run at once;
    asking for more than the cluster has is refused."""
    ray = pytest.importorskip("ray")
    from ood_suite.evaluator import backends
    probe = tmp_path / "probe"
    probe.mkdir()
    monkeypatch.setenv("OOD_GPU_PROBE_DIR", str(probe))
    monkeypatch.setenv("MUJOCO_GL", "egl")
    here = os.path.dirname(os.path.abspath(__file__))        # Ray's workers import the probe
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        p for p in (here, os.path.dirname(here), os.environ.get("PYTHONPATH")) if p))
    ray.init(num_cpus=2, num_gpus=2, include_dashboard=False, log_to_driver=False,
             address="local")
    try:
        opts = {"runs_dir": str(tmp_path / "runs"), "tensorboard": False}
        backend = backends.RayBackend(2, None, opts, gpus_per_job=1)
        assert backend.capacity == 2
        _run(_probe_jobs([0, 1]), backend, tmp_path)
        seen = _probes(probe)
        assert sorted(p["visible"] for p in seen.values()) == ["0", "1"]
        assert backends.RayBackend(8, None, opts, gpus_per_job=0.5).capacity == 4
        with pytest.raises(backends.BackendError, match="has 2 GPU"):
            backends.RayBackend(2, None, opts, gpus_per_job=3)
        cpu_only = backends.RayBackend(2, None, opts, gpus_per_job=0)
        assert cpu_only.gpus_per_job == 0 and cpu_only.capacity == 2
    finally:
        ray.shutdown()


# --- precision ------------------------------------------------------------------------
@pytest.mark.parametrize("cls", [DreamerV3, DreamSAC], ids=lambda c: c.name)
def test_bf16_autocast_trains_and_the_hamiltonian_stays_fp32(cls):
    agent = cls(OBS, ACT, {"preset": "tiny", "precision": "bf16"}, seed=0)
    agent.begin_phase(SCRATCH)
    seen: list[torch.dtype] = []
    if cls is DreamSAC:
        ham = agent.wm.dynamics.ham
        ham.H.register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    before = [p.detach().clone() for p in agent.behavior.actor.parameters()]
    metrics = agent.train(synthetic_batch(2, 8))
    assert all(np.isfinite(v) for v in metrics.values())
    assert any(not torch.equal(a, p) for a, p in zip(before, agent.behavior.actor.parameters()))
    assert all(p.dtype == torch.float32 for p in agent.wm.parameters())   # weights stay fp32
    if cls is DreamSAC:
        assert seen and set(seen) == {torch.float32}
    with agent_autocast(agent):                  # the networks do run in bf16 there
        embed = agent.wm.embed(torch.zeros(1, 64, 64, 3))
    assert embed.dtype == torch.bfloat16


def agent_autocast(agent):
    from agents.dreamer.runtime import autocast
    return autocast(agent.device, agent.precision)


# --- memory: chunked imagination, checkpointed encoder --------------------------------
@pytest.mark.parametrize("phase", [PRETRAIN, SCRATCH])
def test_chunked_imagination_is_the_one_pass_update(phase):
    """``imag_chunk`` computes the one-pass update in pieces: with the same seed, the
    actor's and critics' parameters after an update agree to float rounding (the no-graph
    pass and the graph pass differ by an ulp here and there), and so do the metrics."""
    def run(**over):
        agent = DreamSAC(OBS, ACT, {"preset": "tiny", "exploration": "symmetry_only",
                                    **over}, seed=0)
        agent.begin_phase(phase)
        metrics = agent.train(synthetic_batch(2, 8, reward=phase != PRETRAIN))
        return metrics, agent.behavior.state_dict()
    (m1, p1), (m5, p5), (me, pe) = run(), run(imag_chunk=5), run(imag_chunk=16)
    assert set(m5) == set(m1)
    for k in p1:
        assert torch.allclose(p5[k], p1[k], atol=1e-5, rtol=0), k
        assert torch.equal(pe[k], p1[k]), k              # one chunk of all 16: one pass
    for k in m1:
        assert m5[k] == pytest.approx(m1[k], rel=1e-3, abs=1e-5), k


def test_checkpointed_encoder_gives_the_same_gradients():
    agent = DreamSAC(OBS, ACT, {"preset": "tiny"}, seed=0)
    image = torch.rand(2, 3, 64, 64, 3, generator=torch.Generator().manual_seed(0)) - 0.5
    grads = []
    for flag in (False, True):
        agent.wm.cfg["checkpoint_encoder"] = flag
        agent.wm.zero_grad()
        agent.wm.embed(image).square().sum().backward()
        grads.append([p.grad.clone() for p in agent.wm.encoder.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*grads))


def test_gpu_check_runs_its_checks_on_the_cpu(capsys, load_bench):
    """bench/gpu_check.py's logic, tiny preset on the CPU (the GPU run differs only in
    the device and the preset); without CUDA and without --device it says so and exits 0."""
    gpu_check = load_bench("gpu_check")
    assert gpu_check.main(["--device", "cpu", "--dry", "--updates", "1",
                           "--skip-eval", "--skip-ray"]) == 0
    out = capsys.readouterr().out
    for row in ("update dreamerv3", "checkpoint dreamerv3", "update dreamsac",
                "checkpoint dreamsac"):
        assert f"| {row} | yes |" in out
    assert "4 of 4 checks passed" in out
    if not torch.cuda.is_available():
        assert gpu_check.main([]) == 0
        assert capsys.readouterr().out.strip().startswith("gpu_check: CUDA is not available")
