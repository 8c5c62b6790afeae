"""DreamerV3 backbone (agents/dreamer): math pieces, KL balancing, phases, checkpoints.

Fast (tiny preset, batches of 2 × 8) and seeded; one torch thread while these tests run
(tiny networks are dominated by thread hand-offs on a shared 2-core machine).
"""
from __future__ import annotations

import importlib.metadata as md
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.dreamer.agent import (DreamerV3, DreamerV3ICM, DreamerV3P2E, DreamerV3RND,
                                  Oracle)
from agents.dreamer.behavior import ReturnNormalizer, lambda_return
from agents.dreamer.config import PRESETS, resolve_config
from agents.dreamer.dists import OneHotDist, TwoHot, categorical_kl, symexp, symlog
from agents.dreamer.rssm import RSSM
from agents.dreamer.world_model import WorldModel
from ood_suite.evaluator.agent import ADAPT_A, ADAPT_B, EVALUATE, PRETRAIN, SCRATCH

OBS = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
ACT = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
ALL_AGENTS = [DreamerV3, DreamerV3RND, DreamerV3ICM, DreamerV3P2E]


def synthetic_batch(b: int = 2, t: int = 8, seed: int = 0, reward: bool = True) -> dict:
    """A square that the actions move about a dark frame; reward = -distance to centre."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((b, t, 64, 64, 3), np.uint8)
    action = rng.uniform(-1, 1, (b, t, ACT.shape[0])).astype(np.float32)
    rew = np.zeros((b, t), np.float32)
    for i in range(b):
        pos = rng.uniform(16, 48, 2)
        for j in range(t):
            if j > 0:
                pos = np.clip(pos + 6 * action[i, j - 1], 4, 60)
            y, x = pos.astype(int)
            obs[i, j, y - 4:y + 4, x - 4:x + 4] = (255, 200, 50)
            rew[i, j] = -np.linalg.norm(pos - 32) / 32
    batch = {"obs": obs, "action": action, "is_first": np.zeros((b, t), bool),
             "is_terminal": np.zeros((b, t), bool)}
    batch["is_first"][:, 0] = True
    if reward:
        batch["reward"] = rew
    return batch


def tiny(cls=DreamerV3, seed: int = 0, **over):
    return cls(OBS, ACT, {"preset": "tiny", **over}, seed=seed)


# --- symlog, two-hot ------------------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(st.floats(-1e6, 1e6, allow_nan=False))
def test_symlog_symexp_are_inverse(x):
    t = torch.tensor([x], dtype=torch.float64)
    assert torch.allclose(symexp(symlog(t)), t, rtol=1e-9, atol=1e-9)
    assert torch.allclose(symlog(symexp(t.clamp(-30, 30))), t.clamp(-30, 30), rtol=1e-9,
                          atol=1e-9)


def test_symlog_values():
    assert symlog(torch.tensor(0.0)) == 0
    assert torch.isclose(symlog(torch.tensor(math.e - 1)), torch.tensor(1.0))
    assert torch.isclose(symlog(torch.tensor(-(math.e - 1))), torch.tensor(-1.0))


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_two_hot_encodes_and_decodes_exactly(y):
    bins = torch.linspace(-20, 20, 255, dtype=torch.float64)
    w = TwoHot.encode(torch.tensor([y], dtype=torch.float64), bins)
    assert torch.isclose(w.sum(), torch.tensor(1.0, dtype=torch.float64))
    nz = torch.nonzero(w[0]).flatten()
    assert 1 <= len(nz) <= 2 and (len(nz) == 1 or nz[1] - nz[0] == 1)
    assert torch.allclose(TwoHot.decode(w, bins), torch.tensor([y], dtype=torch.float64),
                          rtol=1e-9, atol=1e-9)


def test_two_hot_on_a_bin_is_one_hot_and_head_starts_at_zero():
    bins = torch.linspace(-20, 20, 255, dtype=torch.float64)
    w = TwoHot.encode(symexp(bins[100:101]), bins)   # symlog(y) on a bin: all weight there
    assert w[0, 100] > 1 - 1e-9 and w.sum() - w[0, 100] < 1e-9
    # zero logits (the zero-initialised output layer) predict exactly 0
    assert TwoHot(torch.zeros(3, 255)).mean().abs().max() < 1e-6
    wm = WorldModel((64, 64, 3), 2, resolve_config({"preset": "tiny"}))
    assert torch.count_nonzero(wm.reward_head.head.weight) == 0


# --- categorical latents --------------------------------------------------------------
def test_unimix_and_straight_through():
    logits = torch.tensor([[[20.0, -20.0, -20.0, -20.0]]], requires_grad=True)
    d = OneHotDist(logits, unimix=0.01)
    assert torch.isclose(d.probs.min(), torch.tensor(0.01 / 4))
    g = torch.Generator().manual_seed(0)
    s = d.sample(g)
    assert set(s.detach().flatten().tolist()) <= {0.0, 1.0} and s.detach().sum() == 1
    (s * torch.tensor([1.0, 2.0, 3.0, 4.0])).sum().backward()
    # straight-through: the gradient is that of the probabilities
    logits2 = logits.detach().clone().requires_grad_(True)
    (OneHotDist(logits2).probs * torch.tensor([1.0, 2.0, 3.0, 4.0])).sum().backward()
    assert torch.allclose(logits.grad, logits2.grad)


def test_sampling_frequencies_match_probabilities():
    logits = torch.randn(4, 6, generator=torch.Generator().manual_seed(1)).unsqueeze(0)
    d = OneHotDist(logits, unimix=0.01)
    g = torch.Generator().manual_seed(2)
    freq = torch.stack([d.sample(g).detach() for _ in range(4000)]).mean(0)
    assert (freq - d.probs).abs().max() < 0.03


# --- λ-return and return normalisation --------------------------------------------------
def test_lambda_return_hand_computed():
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[10.0], [20.0], [30.0], [40.0]])
    d = torch.tensor([[0.9], [0.9], [0.0]])     # the last transition ends the episode
    lam = 0.5
    # R2 = 3 + 0 = 3
    # R1 = 2 + 0.9 * (0.5 * 30 + 0.5 * 3)  = 2 + 0.9 * 16.5 = 16.85
    # R0 = 1 + 0.9 * (0.5 * 20 + 0.5 * 16.85) = 1 + 0.9 * 18.425 = 17.5825
    ret = lambda_return(r, v, d, lam)
    assert torch.allclose(ret.flatten(), torch.tensor([17.5825, 16.85, 3.0]))
    # λ = 1: discounted Monte-Carlo return bootstrapped at the end; λ = 0: one-step TD
    assert torch.allclose(lambda_return(r, v, torch.full((3, 1), 0.5), 1.0).flatten(),
                          torch.tensor([1 + .5 * 2 + .25 * 3 + .125 * 40,
                                        2 + .5 * 3 + .25 * 40, 3 + .5 * 40]))
    assert torch.allclose(lambda_return(r, v, torch.full((3, 1), 0.5), 0.0).flatten(),
                          torch.tensor([1 + 10.0, 2 + 15.0, 3 + 20.0]))


def test_percentile_return_normaliser():
    norm = ReturnNormalizer(decay=0.99)
    x = torch.linspace(0, 100, 10001)           # P5 = 5, P95 = 95
    for n in range(1, 301):
        norm.update(x)
    offset, scale = norm.stats()
    k = 1 - 0.99 ** 300                          # the EMA starts at zero
    assert torch.isclose(offset, torch.tensor(5.0 * k), rtol=1e-4)
    assert torch.isclose(scale, torch.tensor(90.0 * k), rtol=1e-4)
    # small returns are not scaled up: the scale is floored at 1
    small = ReturnNormalizer(decay=0.0)
    small.update(torch.linspace(0, 0.1, 101))
    assert small.stats()[1] == 1.0
    # outliers beyond the percentiles do not move the scale
    a, b = ReturnNormalizer(decay=0.0), ReturnNormalizer(decay=0.0)
    base = torch.linspace(0, 100, 1001)
    a.update(base)
    b.update(torch.cat([base, torch.tensor([1e6, -1e6])]))
    assert torch.isclose(a.stats()[1], b.stats()[1], rtol=1e-2)


# --- KL balancing ------------------------------------------------------------------------
def _kl_setup():
    cfg = resolve_config({"preset": "tiny", "free_bits": 0.0})
    wm = WorldModel((64, 64, 3), 2, cfg)
    g = torch.Generator().manual_seed(0)
    s, c = cfg["stoch"], cfg["classes"]
    post_logits = (3 * torch.randn(2, 5, s, c, generator=g)).requires_grad_(True)
    prior_logits = (3 * torch.randn(2, 5, s, c, generator=g)).requires_grad_(True)
    deter = torch.zeros(2, 5, cfg["deter"])
    post = {"deter": deter, "stoch": torch.zeros(2, 5, s, c), "logits": post_logits}
    prior = {"deter": deter, "stoch": torch.zeros(2, 5, s, c), "logits": prior_logits}
    return wm, post, prior, post_logits, prior_logits


def test_imagined_continue_is_the_heads_mode_without_gradient():
    wm = tiny().wm
    g = torch.Generator().manual_seed(0)
    feat = torch.randn(64, wm.dynamics.feat_dim, generator=g, requires_grad=True)
    # logits of both signs: random output weights, zero bias (the head has one output, so
    # a random bias alone would shift every logit the same way)
    with torch.no_grad():
        wm.cont_head.head.weight.normal_(0.0, 1.0, generator=g)
        wm.cont_head.head.bias.zero_()
    logits = wm.cont_head(feat).squeeze(-1)
    assert (logits > 0).any() and (logits < 0).any()    # so the mode takes both values
    c = wm.cont(feat)
    assert torch.equal(c, (logits > 0).float())
    assert not c.requires_grad


def test_kl_balancing_gradients_reach_one_side_each():
    wm, post, prior, post_logits, prior_logits = _kl_setup()
    dyn, rep, _ = wm.kl_losses(post, prior)
    g_post, g_prior = torch.autograd.grad(dyn.sum(), [post_logits, prior_logits],
                                          allow_unused=True)
    assert g_post is None or torch.count_nonzero(g_post) == 0
    assert torch.count_nonzero(g_prior) > 0
    dyn, rep, _ = wm.kl_losses(post, prior)
    g_post, g_prior = torch.autograd.grad(rep.sum(), [post_logits, prior_logits],
                                          allow_unused=True)
    assert torch.count_nonzero(g_post) > 0
    assert g_prior is None or torch.count_nonzero(g_prior) == 0
    # both terms have the value of the same KL[post || prior], summed over latents
    p = torch.softmax(post_logits, -1) * 0.99 + 0.01 / post_logits.shape[-1]
    q = torch.softmax(prior_logits, -1) * 0.99 + 0.01 / prior_logits.shape[-1]
    by_hand = (p * (p.log() - q.log())).sum(-1).sum(-1)
    assert torch.allclose(dyn, by_hand, atol=1e-5) and torch.allclose(rep, by_hand, atol=1e-5)
    assert dyn.shape == (2, 5)     # one value per step


def test_free_bits_clip_per_step():
    wm, post, prior, post_logits, prior_logits = _kl_setup()
    raw = categorical_kl(post_logits, prior_logits).detach()
    free = float(raw.median())
    wm.cfg["free_bits"] = free
    dyn, rep, kl = wm.kl_losses(post, prior)
    assert torch.allclose(dyn.detach(), raw.clamp(min=free))
    assert torch.allclose(kl, raw)
    below = raw < free
    assert below.any() and (~below).any()
    # steps under the free bits give no gradient at all; steps above do
    g_prior = torch.autograd.grad(dyn.sum(), prior_logits)[0]
    assert torch.count_nonzero(g_prior[below]) == 0
    assert torch.count_nonzero(g_prior[~below]) > 0


def test_world_model_loss_uses_the_2023_weights():
    cfg = resolve_config({"preset": "tiny"})
    assert (cfg["beta_dyn"], cfg["beta_rep"], cfg["free_bits"]) == (0.5, 0.1, 1.0)
    assert cfg["bins"] == 255 and cfg["unimix"] == 0.01 and cfg["imag_horizon"] == 15
    assert math.isclose(cfg["gamma"], 0.997, abs_tol=1e-4) and cfg["lam"] == 0.95
    assert cfg["actent"] == 3e-4
    assert (cfg["lr_world_model"], cfg["lr_actor_critic"], cfg["grad_clip"]) == (1e-4, 3e-5,
                                                                                100.0)
    paper = PRESETS["paper"]
    assert (paper["stoch"], paper["classes"], paper["deter"], paper["depth"]) == (32, 32, 512,
                                                                                32)


# --- RSSM ----------------------------------------------------------------------------------
def test_rssm_resets_to_the_learned_initial_state():
    torch.manual_seed(0)
    rssm = RSSM(embed_dim=10, action_dim=2, deter=8, hidden=8, stoch=3, classes=4)
    embed = torch.randn(2, 6, 10)
    act = torch.randn(2, 6, 2)
    first = torch.zeros(2, 6, dtype=torch.bool)
    first[:, 0] = True
    first[1, 3] = True
    post, prior = rssm.observe(embed, act, first)
    assert post["deter"].shape == (2, 6, 8) and post["stoch"].shape == (2, 6, 3, 4)
    assert prior["logits"].shape == (2, 6, 3, 4)
    # row 1 restarts at step 3: its deter there equals a fresh episode's first deter
    fresh, _ = rssm.observe(embed[1:, 3:4], act[1:, 3:4], first[1:, 3:4])
    assert torch.allclose(post["deter"][1, 3], fresh["deter"][0, 0], atol=1e-6)
    # the initial state is learned: it receives gradient
    post["deter"].sum().backward()
    assert rssm.initial_deter.grad is not None and rssm.initial_deter.grad.abs().sum() > 0


# --- the agents ----------------------------------------------------------------------------
def test_registered_entry_points():
    eps = {ep.name: ep.value for ep in md.entry_points(group="ood_suite.agents")}
    expect = {"dreamerv3": DreamerV3, "dreamerv3-rnd": DreamerV3RND,
              "dreamerv3-icm": DreamerV3ICM, "dreamerv3-p2e": DreamerV3P2E, "oracle": Oracle}
    for name, cls in expect.items():
        assert name in eps, f"{name} not registered (pip install --no-deps -e .)"
        ep = next(e for e in md.entry_points(group="ood_suite.agents") if e.name == name)
        assert ep.load() is cls
    assert Oracle.default_protocol == "oracle"


def test_default_config_per_budget_and_unknown_keys():
    assert DreamerV3.default_config("smoke")["preset"] == "tiny"
    assert DreamerV3.default_config("cpu")["preset"] == "small"
    assert DreamerV3.default_config("paper")["preset"] == "paper"
    with pytest.raises(ValueError):
        tiny(deepth=3)
    # evaluator fields are accepted; a preset named on the command line wins over the
    # size values that default_config("cpu") filled in
    cfg = dict(DreamerV3.default_config("cpu"), preset="tiny", pretrain_steps=10,
               obs_mode="pixels", env_kwargs={})
    assert resolve_config(cfg)["deter"] == PRESETS["tiny"]["deter"]


@pytest.mark.parametrize("key, bad", [("deter", "256"), ("unimix", True),
                                      ("free_bits", "1.0"), ("units", [256])])
def test_an_override_of_another_kind_is_a_clear_error(key, bad):
    # --set values are JSON: "256" is a string, true a bool — neither is a size
    with pytest.raises(ValueError, match=f"'{key}' must be"):
        resolve_config({"preset": "tiny", key: bad})


def test_overrides_of_the_same_kind_pass():
    # an integer where the default is a float (JSON's 0 for 0.0); null for a key whose
    # default is null
    cfg = resolve_config({"preset": "tiny", "unimix": 0, "layers": 1, "threads": 2})
    assert (cfg["unimix"], cfg["layers"], cfg["threads"]) == (0, 1, 2)


@pytest.mark.parametrize("phase", [SCRATCH, PRETRAIN])
def test_dreamer_losses_fall_on_a_fixed_batch(phase):
    # learning rates 1e-3 so 50 updates move the losses well clear of noise (at the
    # defaults, 1e-4 / 3e-5, they fall too, by less than 1 % for the critic)
    agent = tiny(DreamerV3, lr_world_model=1e-3, lr_actor_critic=1e-3)
    agent.begin_phase(phase)
    batch = synthetic_batch(reward=phase != PRETRAIN)
    first, last = [], []
    for i in range(50):
        m = agent.train(batch)
        (first if i < 5 else last if i >= 45 else []).append(m)
    mean = lambda ms, k: float(np.mean([m[k] for m in ms]))  # noqa: E731
    assert mean(last, "image_loss") < 0.5 * mean(first, "image_loss")
    assert mean(last, "model_loss") < mean(first, "model_loss")
    if phase == SCRATCH:
        assert mean(last, "reward_loss") < 0.95 * mean(first, "reward_loss")
        assert mean(last, "critic_loss") < 0.95 * mean(first, "critic_loss")
    else:
        assert "reward_loss" not in last[-1]     # reward-free
        assert "actor_loss" not in last[-1]      # no intrinsic stream: no behaviour learning


def _params(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _changed(before, module, prefix=""):
    after = module.state_dict()
    return {k for k in before if k.startswith(prefix) and not torch.equal(before[k], after[k])}


def test_phase_semantics_freeze_what_the_protocol_says():
    agent = tiny(DreamerV3RND)
    agent.begin_phase(PRETRAIN)
    agent.train(synthetic_batch(reward=False))
    # PRETRAIN: the reward head is not trained (no reward), the rest is
    before = _params(agent.wm)
    agent.train(synthetic_batch(seed=1, reward=False))
    changed = _changed(before, agent.wm)
    assert not any(k.startswith("reward_head") for k in changed)
    assert any(k.startswith("encoder") for k in changed)
    assert any(k.startswith("dynamics.gru") for k in changed)

    # ADAPT_A: actor re-initialised; only the reward head of the world model moves
    actor_before = _params(agent.behavior.actor)
    agent.begin_phase(ADAPT_A)
    assert _changed(actor_before, agent.behavior.actor)
    before = _params(agent.wm)
    agent.train(synthetic_batch(seed=2))
    changed = _changed(before, agent.wm)
    assert changed and all(k.startswith("reward_head") for k in changed)

    # ADAPT_B: encoder and posterior frozen; dynamics (lr 1e-5), decoder and reward head move
    agent.begin_phase(ADAPT_B)
    lrs = {g["name"]: g["lr"] for g in agent.wm_opt.param_groups}
    assert lrs == {"encoder": 0.0, "dynamics": 1e-5, "reward": 1e-4}
    before = _params(agent.wm)
    agent.train(synthetic_batch(seed=3))
    changed = _changed(before, agent.wm)
    assert not any(k.startswith("encoder") or k.startswith("dynamics.obs_") for k in changed)
    assert any(k.startswith("dynamics.gru") for k in changed)
    assert any(k.startswith("reward_head") for k in changed)

    # EVALUATE: nothing moves
    agent.begin_phase(EVALUATE)
    before, actor_before = _params(agent.wm), _params(agent.behavior)
    assert agent.train(synthetic_batch(seed=4)) == {}
    assert not _changed(before, agent.wm) and not _changed(actor_before, agent.behavior)


def test_adapt_phases_need_a_reward():
    agent = tiny()
    agent.begin_phase(ADAPT_A)
    with pytest.raises(ValueError, match="reward"):
        agent.train(synthetic_batch(reward=False))


def _rollout(agent, obs, mode):
    state, out = None, []
    for t in range(obs.shape[1]):
        first = np.full(obs.shape[0], t == 0)
        action, state = agent.policy(obs[:, t], first, state, mode)
        out.append(action)
    return np.stack(out, 1)


@pytest.mark.parametrize("cls", ALL_AGENTS, ids=lambda c: c.name)
def test_save_load_gives_identical_actions(cls, tmp_path):
    agent = tiny(cls, seed=3)
    agent.begin_phase(PRETRAIN)
    for i in range(2):
        agent.train(synthetic_batch(seed=i, reward=False))
    agent.save(str(tmp_path / "ckpt"))
    obs = synthetic_batch(seed=9)["obs"]
    other = tiny(cls, seed=123)                 # different init: load must overwrite all
    other.load(str(tmp_path / "ckpt"))
    other.resume_phase(PRETRAIN)
    for mode in ("eval", "explore"):
        a, b = _rollout(agent, obs, mode), _rollout(other, obs, mode)
        assert a.shape == (2, 8, 2) and np.all(np.abs(a) <= 1)
        np.testing.assert_array_equal(a, b)
    # and training continues identically (optimisers and generators were saved)
    batch = synthetic_batch(seed=5, reward=False)
    m1, m2 = agent.train(batch), other.train(batch)
    assert m1 == m2


def test_resume_mid_adaptation_keeps_the_adapted_actor(tmp_path):
    agent = tiny(DreamerV3RND, seed=1)
    agent.begin_phase(PRETRAIN)
    agent.train(synthetic_batch(reward=False))
    agent.begin_phase(ADAPT_B)
    agent.train(synthetic_batch(seed=1))
    agent.save(str(tmp_path / "mid"))
    other = tiny(DreamerV3RND, seed=1)
    other.load(str(tmp_path / "mid"))
    other.resume_phase(ADAPT_B)                  # must not re-initialise the actor
    obs = synthetic_batch(seed=9)["obs"]
    np.testing.assert_array_equal(_rollout(agent, obs, "eval"), _rollout(other, obs, "eval"))
    assert {g["name"]: g["lr"] for g in other.wm_opt.param_groups}["dynamics"] == 1e-5
    batch = synthetic_batch(seed=2)
    assert agent.train(batch) == other.train(batch)
    # a shared pretraining checkpoint entered with begin_phase does re-initialise
    fresh = tiny(DreamerV3RND, seed=1)
    fresh.load(str(tmp_path / "mid"))
    fresh.begin_phase(ADAPT_A)
    assert _changed(_params(agent.behavior.actor), fresh.behavior.actor)


def test_policy_modes_and_episode_resets():
    agent = tiny(seed=0)
    obs = synthetic_batch()["obs"][:, 0]
    first = np.array([True, True])
    a1, s = agent.policy(obs, first, None, "eval")
    a2, _ = agent.policy(obs, first, s, "eval")      # is_first resets the state
    np.testing.assert_array_equal(a1, a2)
    e1, _ = agent.policy(obs, first, None, "explore")
    e2, _ = agent.policy(obs, first, None, "explore")
    assert not np.array_equal(e1, e2)                 # stochastic, from the agent's generator
    assert a1.dtype == np.float32 and a1.shape == (2, 2)


def test_same_seed_same_agent():
    a, b = tiny(seed=7), tiny(seed=7)
    for (k, v), (_, w) in zip(a.wm.state_dict().items(), b.wm.state_dict().items()):
        assert torch.equal(v, w), k
    batch = synthetic_batch()
    a.begin_phase(SCRATCH)
    b.begin_phase(SCRATCH)
    assert a.train(batch) == b.train(batch)


# --- the evaluator, end to end ------------------------------------------------------------
SMOKE_ENV = "OOD/CheetahRun-Train-v0"
SMOKE_SET = ["pretrain_steps=40", "adapt_steps=30", "scratch_steps=40", "eval_episodes=1",
             "episode_steps=20", "prefill=10", "train_ratio=8", "checkpoint_every=20",
             "log_every=20"]


@pytest.mark.parametrize("agent,protocol", [
    ("dreamerv3", "zeroshot-a"), ("dreamerv3-rnd", "zeroshot-b"),
    ("dreamerv3-icm", "fewshot-a"), ("dreamerv3-p2e", "fewshot-b"), ("oracle", "oracle"),
])
def test_every_agent_completes_a_smoke_job_in_ood_eval(agent, protocol, tmp_path, capsys):
    """`ood-eval run` (in this process) through pretrain -> adapt -> evaluate (or scratch)."""
    import json
    import sqlite3

    from ood_suite.evaluator import cli
    res = tmp_path / "results.sqlite"
    rc = cli.main(["run", "--agent", agent, "--env", SMOKE_ENV, "--protocol", protocol,
                   "--budget", "smoke", "--workers", "0", "--no-progress", "--no-tensorboard",
                   "--results", str(res), "--set", *SMOKE_SET])
    out = capsys.readouterr()
    assert rc == 0, out.err
    db = sqlite3.connect(str(res))
    status, phases = db.execute("SELECT status, phases FROM jobs").fetchone()
    db.close()
    assert status == "done"
    phases = json.loads(phases)
    learning = [p for p in phases if p["phase"] != "evaluate"]
    expect = ["scratch"] if protocol == "oracle" else ["pretrain", protocol.replace(
        "zeroshot-", "adapt_").replace("fewshot-", "adapt_")]
    assert [p["phase"] for p in learning] == expect
    assert all(p["updates"] > 0 for p in learning)
    assert all(np.isfinite(v) for p in learning for v in p["train_mean"].values())
