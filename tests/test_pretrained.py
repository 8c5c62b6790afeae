"""Policy weights (agents.dreamer.weights), the ``pretrained`` agent and the ``evaluate``
protocol: export → load acts exactly as the full agent, the file stays under 10 MB, every
unusable file is one WeightsError, and a pretrained agent is scored without learning."""
from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from agents.dreamer.agent import DreamerV3, Oracle
from agents.dreamer.config import PRESETS
from agents.dreamer.pretrained import Pretrained
from agents.dreamer.weights import (FORMAT_VERSION, WeightsError, export_policy, load_policy,
                                    main as export_main, policy_nbytes)
from ood_suite.evaluator import budgets, protocols
from ood_suite.evaluator.agent import EVAL, EVALUATE, SCRATCH
from ood_suite.evaluator.cli import main as cli_main
from ood_suite.evaluator.protocols import JobRequest, resolve
from ood_suite.evaluator.runner import RunOptions, run_job

ROOT = Path(__file__).resolve().parents[1]
OBS = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
ACT = gym.spaces.Box(-1.0, 1.0, (6,), np.float32)     # WalkerWalk's
TARGET = "agents.dreamer.pretrained:Pretrained"        # what the entry point names
PROV = dict(command="ood-eval --agent oracle ...", commit="0" * 40, agent_version="2",
            env="OOD/WalkerWalk-Train-v0", budget="smoke", seed=0, env_steps=0)


def _trained_like(seed: int = 0, preset: str = "tiny") -> DreamerV3:
    """A DreamerV3 whose every weight is perturbed: zero-initialised heads and LayerNorm
    gains at 1 would hide a tensor loaded into the wrong place."""
    # on the CPU wherever the tests run: exact comparisons, CPU-made perturbations
    agent = Oracle(OBS, ACT, {"preset": preset, "device": "cpu"}, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in list(agent.wm.parameters()) + list(agent.behavior.parameters()):
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return agent


def _checkpoint(tmp_path: Path, agent: DreamerV3) -> str:
    path = str(tmp_path / "agent")
    agent.save(path)             # the evaluator's checkpoint: torch.save(state_dict())
    return path


def _episodes(seed: int, b: int = 2, t: int = 12) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.integers(0, 256, (t, b, 64, 64, 3), dtype=np.uint8)
    first = np.zeros((t, b), bool)
    first[0] = True
    first[7, 1] = True          # row 1 starts a new episode mid-sequence
    return obs, first


def _actions(agent, obs: np.ndarray, first: np.ndarray) -> np.ndarray:
    state, out = None, []
    for o, f in zip(obs, first):
        a, state = agent.policy(o, f, state, EVAL)
        out.append(a)
    return np.stack(out)


@pytest.fixture
def weights(tmp_path) -> tuple[str, DreamerV3]:
    agent = _trained_like()
    out = str(tmp_path / "policy.pt")
    export_policy(_checkpoint(tmp_path, agent), out, **PROV)
    return out, agent


# -- export -> load ---------------------------------------------------------------------------
def test_exported_policy_acts_exactly_as_the_full_agent(weights):
    path, full = weights
    pre = Pretrained(OBS, ACT, {"weights": path, "device": "cpu"}, seed=3)
    obs, first = _episodes(0)
    want = _actions(full, obs, first)
    got = _actions(pre, obs, first)
    assert got.dtype == np.float32 and got.shape == (12, 2, 6)
    assert np.array_equal(got, want)
    assert np.abs(want).mean() > 0.01 and np.unique(want.round(4)).size > 20   # not constant
    # deterministic in every mode, and never learns
    assert np.array_equal(_actions_mode(pre, obs, first, "explore"), want)
    assert pre.needs_replay is False and pre.train({}) == {}


def _actions_mode(agent, obs, first, mode):
    state, out = None, []
    for o, f in zip(obs, first):
        a, state = agent.policy(o, f, state, mode)
        out.append(a)
    return np.stack(out)


def test_export_keeps_only_the_acting_modules_and_the_provenance(weights):
    path, full = weights
    raw = torch.load(path, weights_only=True)
    assert set(raw) == {"format", "format_version", "spec", "provenance", "encoder",
                        "dynamics", "actor"}
    assert raw["spec"]["image_shape"] == [64, 64, 3] and raw["spec"]["action_shape"] == [6]
    prov = raw["provenance"]
    assert {k: prov[k] for k in PROV} == PROV and prov["agent"] == "oracle"
    assert len(prov["source_sha256"]) == 64
    n_full = sum(v.numel() for v in full.state_dict()["wm"].values())
    n_kept = sum(v.numel() for m in ("encoder", "dynamics", "actor") for v in raw[m].values())
    assert n_kept < 0.8 * n_full    # no decoder, reward/continue heads or critics


def _job_dir(tmp_path: Path, agent: DreamerV3, steps=(6, 12)) -> Path:
    """A job dir as the runner leaves it (job.json, ckpt/ through the evaluator's own
    Checkpoints writer, mid-stage checkpoints listing replay files the job has deleted);
    the slow test below checks the same on a real job."""
    from ood_suite.evaluator.checkpoint import Checkpoints
    job = resolve(JobRequest("oracle", "OOD/WalkerWalk-Train-v0", "oracle", "smoke", 1))
    d = tmp_path / "job"
    d.mkdir()
    (d / "job.json").write_text(json.dumps(job.to_dict(), default=str))
    ckpts = Checkpoints(str(d / "ckpt"), str(d), log=lambda m: None)
    for n in steps:
        end = n == steps[-1]
        rs = {"stage": 0, "end": end, "phases": [{"env_steps": n}] if end else [],
              "stage_state": None if end else {"env_steps": n}}

        def writer(tmp, rs=rs):
            agent.save(os.path.join(tmp, "agent"))
            Path(tmp, "runner.json").write_text(json.dumps(rs))
        ckpts.save(0, n, end, writer, {}, None if end else {"replay/stage00/c0.npz": (1, "x")})
    return d


def test_export_from_a_job_dir_takes_its_newest_good_checkpoint(tmp_path):
    d = _job_dir(tmp_path, _trained_like())
    out = str(tmp_path / "w.pt")
    assert export_main([str(d), out, "--command", "ood-eval ...", "--commit", "abc"]) == 0
    prov = load_policy(out)[1]["provenance"]
    assert (prov["agent"], prov["env"], prov["budget"], prov["seed"], prov["env_steps"],
            prov["agent_version"], prov["commit"]) == \
        ("oracle", "OOD/WalkerWalk-Train-v0", "smoke", 1, 12, Oracle.version, "abc")
    # a damaged newest checkpoint: the previous one, mid-stage (the replay files its
    # manifest lists went with the finished job; only the agent file matters here)
    ckpt = d / "ckpt"
    names = sorted(p.name for p in ckpt.iterdir())
    (ckpt / names[-1] / "agent").write_bytes(b"damaged")
    assert export_main([str(d), out, "--command", "c", "--commit", "c"]) == 0
    assert load_policy(out)[1]["provenance"]["env_steps"] == 6
    assert sorted(p.name for p in ckpt.iterdir()) == names           # read-only: no rename
    (ckpt / names[0] / "agent").write_bytes(b"damaged")
    with pytest.raises(WeightsError, match="no checkpoint"):
        export_policy(str(d), out, command="c", commit="c")


@pytest.mark.slow
def test_export_from_a_real_job_dir(tmp_path):
    """A real (tiny) oracle job from pixels; the export takes its job dir (slow: ~15 s
    on 2 loaded cores, mostly making the MuJoCo envs)."""
    over = (("preset", "tiny"), ("scratch_steps", 12), ("episode_steps", 6),
            ("eval_episodes", 1), ("prefill", 6), ("batch_size", 2), ("seq_len", 4),
            ("train_ratio", 2), ("checkpoint_every", 6), ("num_envs", 1))
    job = resolve(JobRequest("agents.dreamer.agent:Oracle", "OOD/WalkerWalk-Train-v0", "oracle",
                          "smoke", 1, over))
    result = run_job(job, RunOptions(runs_dir=str(tmp_path), tensorboard=False))
    out = str(tmp_path / "w.pt")
    rc = export_main([result["job_dir"], out, "--command", "ood-eval ...", "--commit", "abc"])
    assert rc == 0
    _, header = load_policy(out)
    prov = header["provenance"]
    assert (prov["agent"], prov["env"], prov["budget"], prov["seed"], prov["env_steps"]) == \
        ("agents.dreamer.agent:Oracle", "OOD/WalkerWalk-Train-v0", "smoke", 1, 12)
    assert prov["agent_version"] == Oracle.version and prov["commit"] == "abc"


def test_export_refuses_a_source_without_provenance(tmp_path):
    src = _checkpoint(tmp_path, _trained_like())
    with pytest.raises(WeightsError, match="provenance lacks env"):
        export_policy(src, str(tmp_path / "x.pt"), command="c", commit="c", agent_version="2",
                      budget="smoke", seed=0, env_steps=0)


# -- size ---------------------------------------------------------------------------------------
def test_small_preset_export_is_under_10_mb():
    cfg = {**PRESETS["small"], "unimix": 0.01, "actor_min_std": 0.1, "actor_max_std": 1.0}
    nbytes = policy_nbytes(cfg, (64, 64, 3), ACT.shape[0])
    assert nbytes < 10e6 - 50_000, nbytes        # headroom for the header and zip records
    assert policy_nbytes(cfg, (64, 64, 3), ACT.shape[0], "float16") == nbytes // 2


def test_float16_export_halves_the_file_and_barely_moves_the_actions(tmp_path):
    agent = _trained_like()
    src = _checkpoint(tmp_path, agent)
    f32 = export_policy(src, str(tmp_path / "a32.pt"), **PROV)
    f16 = export_policy(src, str(tmp_path / "a16.pt"), dtype="float16", **PROV)
    assert f16["bytes"] < 0.6 * f32["bytes"]
    obs, first = _episodes(1)
    a32 = _actions(Pretrained(OBS, ACT, {"weights": str(tmp_path / "a32.pt"), "device": "cpu"}),
                   obs, first)
    a16 = _actions(Pretrained(OBS, ACT, {"weights": str(tmp_path / "a16.pt"), "device": "cpu"}),
                   obs, first)
    # tiny preset: rounding each weight to 11 significant bits moves the actions by < 1e-3
    # (measured: max 6.6e-4, mean 1.9e-4). Not so in general: with the small preset's
    # 32 x 32 latents the same export flipped the posterior's argmax classes and moved
    # actions by up to 0.82 (mean 0.10; perturbed untrained weights, measured once), so
    # float32, which fits 10 MB (test above), is the default and float16 only a fallback.
    assert 0 < np.abs(a16 - a32).max() < 1e-2


# -- unusable files: one error type, one line ----------------------------------------------
def _bad(kind: str, good: str, tmp: Path) -> str:
    path = str(tmp / f"{kind}.pt")
    raw = torch.load(good, weights_only=True)
    if kind == "missing":
        return str(tmp / "nope.pt")
    if kind == "text":
        Path(path).write_text("not weights\n")
    elif kind == "truncated":
        data = Path(good).read_bytes()
        Path(path).write_bytes(data[: len(data) // 2])
    elif kind == "foreign_state_dict":          # a torch file, but not ours
        torch.save(torch.nn.Linear(2, 2).state_dict(), path)
    elif kind == "full_checkpoint":             # the checkpoint itself, not an export
        torch.save({"format": 1, "wm": {}}, path)
    elif kind == "pickled_code":                # needs unsafe loading: refused unexecuted
        torch.save({"format": "ood-suite/dreamer-policy", "x": gym.spaces.Discrete(2)}, path)
    elif kind == "format_version":
        torch.save({**raw, "format_version": FORMAT_VERSION + 1}, path)
    elif kind == "wrong_config":                # tensors do not fit the config
        spec = {**raw["spec"], "config": {**raw["spec"]["config"], "deter": 32}}
        torch.save({**raw, "spec": spec}, path)
    elif kind == "missing_tensor":
        actor = dict(raw["actor"])
        actor.pop("net.head.bias")
        torch.save({**raw, "actor": actor}, path)
    elif kind == "not_tensors":
        torch.save({**raw, "encoder": {"net.0.weight": [1.0]}}, path)
    return path


BAD = ["missing", "text", "truncated", "foreign_state_dict", "full_checkpoint", "pickled_code",
       "format_version", "wrong_config", "missing_tensor", "not_tensors"]


@pytest.mark.parametrize("kind", BAD)
def test_unusable_weights_file_is_one_error(kind, weights, tmp_path):
    path = _bad(kind, weights[0], tmp_path)
    with pytest.raises(WeightsError) as e:
        load_policy(path)
    msg = str(e.value)
    assert "\n" not in msg and len(msg) <= 500 and os.path.basename(path) in msg


def test_weights_for_another_env_are_refused_when_the_agent_is_built(weights):
    with pytest.raises(WeightsError, match="acts with"):
        Pretrained(OBS, gym.spaces.Box(-1.0, 1.0, (2,), np.float32), {"weights": weights[0]})


# -- the evaluate protocol and the CLI --------------------------------------------------------
def test_evaluate_protocol_is_one_evaluation_stage():
    cfg = budgets.budget("smoke")
    stages = protocols.plan("evaluate", "OOD/WalkerWalk-UnseenView-v0", cfg)
    assert [(s.phase, s.env_id, s.steps) for s in stages] == \
        [(EVALUATE, "OOD/WalkerWalk-UnseenView-v0", cfg["eval_episodes"])]
    assert Pretrained.default_protocol == "evaluate"


def test_pretrained_job_runs_with_no_learning_stage(weights, tmp_path):
    over = (("weights", weights[0]), ("eval_episodes", 2), ("episode_steps", 5),
            ("num_envs", 1))
    job = resolve(JobRequest(TARGET, "OOD/WalkerWalk-UnseenGravity-v0", "evaluate", "smoke", 0,
                          over))
    assert len(job.config["weights_sha256"]) == 64       # results key on the content
    result = run_job(job, RunOptions(runs_dir=str(tmp_path), tensorboard=False))
    assert [p["phase"] for p in result["phases"]] == [EVALUATE]
    assert result["phases"][0]["updates"] == 0
    m = result["metrics"]
    assert m["episodes"] == 2 and m["lengths"] == [5, 5]
    # other weights at the same path: another result key, and the planned job refuses them
    export_policy(_checkpoint(tmp_path, _trained_like(seed=5)), weights[0], **PROV)
    again = resolve(JobRequest(TARGET, "OOD/WalkerWalk-UnseenGravity-v0", "evaluate", "smoke",
                            0, over))
    assert again.config_hash != job.config_hash
    with pytest.raises(WeightsError, match="changed since the job was planned"):
        Pretrained(OBS, ACT, job.config)


def test_pretrained_never_learns_under_a_learning_protocol(weights, tmp_path):
    over = (("weights", weights[0]), ("eval_episodes", 1), ("episode_steps", 5),
            ("num_envs", 1), ("scratch_steps", 5), ("prefill", 0))
    job = resolve(JobRequest(TARGET, "OOD/WalkerWalk-Train-v0", "oracle", "smoke", 0, over))
    result = run_job(job, RunOptions(runs_dir=str(tmp_path), tensorboard=False))
    assert [(p["phase"], p["updates"]) for p in result["phases"]] == [(SCRATCH, 0),
                                                                      (EVALUATE, 0)]


@pytest.mark.parametrize("setting", [None, "does/not/exist.pt", "README.md"])
def test_pretrained_without_usable_weights_is_a_usage_error(setting, tmp_path, capsys):
    argv = ["--agent", TARGET, "--env", "OOD/WalkerWalk-Train-v0", "--results",
            str(tmp_path / "r.sqlite")] + ([] if setting is None else
                                           ["--set", f"weights={ROOT / setting}"])
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ood-eval: error: agent Pretrained:") and "\n" not in err
    assert not (tmp_path / "jobs").exists()                # no job ran


def test_pretrained_is_registered_and_weights_are_package_data():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["entry-points"]["ood_suite.agents"]["pretrained"] == TARGET
    assert "weights/*.pt" in meta["tool"]["setuptools"]["package-data"]["agents"]


def test_a_bare_name_finds_the_packaged_weights(weights, monkeypatch, tmp_path):
    import agents.dreamer.pretrained as P
    monkeypatch.setattr(P, "packaged_weights_dir", lambda: os.path.dirname(weights[0]))
    monkeypatch.chdir(tmp_path.parent)
    assert P.resolve_weights("policy.pt") == weights[0]
    with pytest.raises(WeightsError, match="not found"):
        P.resolve_weights("other.pt")
