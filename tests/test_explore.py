"""Exploration plugs (agents/explore): RND, ICM, Plan2Explore on the DreamerV3 backbone.

Fast (tiny preset) and seeded; one torch thread while these tests run.
"""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from agents.dreamer.agent import DreamerV3ICM, DreamerV3P2E, DreamerV3RND
from agents.dreamer.config import resolve_config
from agents.dreamer.streams import Imagined, ReplayContext
from agents.explore import ICM, RND, BatchedMLP, Plan2Explore, RunningMeanStd
from ood_suite.evaluator.agent import ADAPT_A, PRETRAIN, SCRATCH

from test_dreamer import ACT, OBS, synthetic_batch


def tiny_cfg(**over):
    return resolve_config({"preset": "tiny", **over})


def _ctx(image, feat, batch, post=None):
    from agents.dreamer.streams import ReplayContext
    return ReplayContext(image=image, action=torch.as_tensor(batch["action"]),
                         is_first=torch.as_tensor(batch["is_first"]), post=post or {},
                         feat=feat, dynamics=None)


# --- running statistics ---------------------------------------------------------------
def test_running_std_matches_numpy_over_all_batches():
    rng = np.random.default_rng(0)
    rms = RunningMeanStd(())
    seen = []
    for n in (1, 7, 100, 3, 50):
        x = rng.normal(3.0, 2.5, n)
        seen.append(x)
        rms.update(torch.as_tensor(x))
    allx = np.concatenate(seen)
    assert np.isclose(float(rms.mean), allx.mean(), rtol=1e-10)
    assert np.isclose(float(rms.var), allx.var(), rtol=1e-10)
    assert np.isclose(float(rms.std), np.sqrt(allx.var() + 1e-8), rtol=1e-10)
    per_pixel = RunningMeanStd((2, 3))
    y = rng.normal(size=(10, 2, 3))
    per_pixel.update(torch.as_tensor(y[:4]))
    per_pixel.update(torch.as_tensor(y[4:]))
    assert np.allclose(per_pixel.var.numpy(), y.var(0))


def test_rnd_reward_is_divided_by_its_running_std():
    from agents.dreamer.world_model import preprocess
    torch.manual_seed(0)
    rnd = RND((64, 64, 3), feat_dim=10, cfg=tiny_cfg())
    seen = []
    for s in range(3):
        batch = synthetic_batch(seed=s)
        ctx = _ctx(preprocess(batch)["image"], torch.zeros(2, 8, 10), batch)
        # what update() must see: the raw error after the obs statistics took this batch
        shadow = copy.deepcopy(rnd)
        shadow.obs_rms.update(ctx.image.reshape(-1, 64, 64, 3))
        with torch.no_grad():
            raw = shadow.raw_reward(ctx.image).flatten()
        seen.append(raw)
        metrics = rnd.update(ctx)
        allr = torch.cat(seen).double()
        std = torch.sqrt(allr.var(unbiased=False) + 1e-8)
        assert torch.isclose(rnd.rew_rms.std, std, rtol=1e-5)
        # the head's target (reported as rnd_reward_real) is raw / running std
        assert np.isclose(metrics["rnd_reward_real"], float((raw / std).mean()), rtol=1e-4)
    assert int(rnd.rew_rms.count) == 3 * 16
    image = preprocess(synthetic_batch(seed=0))["image"]
    with torch.no_grad():
        raw = rnd.raw_reward(image)
    assert torch.allclose(rnd.normalised_reward(image), raw / rnd.rew_rms.std.float())


# --- Plan2Explore ---------------------------------------------------------------------
def test_batched_ensemble_equals_a_loop_over_members():
    torch.manual_seed(0)
    ens = BatchedMLP(members=4, inp=5, out=3, units=7, layers=2)
    x = torch.randn(11, 5)
    out = ens(x)
    assert out.shape == (4, 11, 3)
    for k in range(4):
        h = x
        for i in range(3):
            h = h @ ens.weights[i][k] + ens.biases[i][k]
            if i < 2:
                h = torch.nn.functional.layer_norm(h, (7,), eps=1e-3)
                h = torch.nn.functional.silu(h * ens.norm_w[i][k] + ens.norm_b[i][k])
        assert torch.allclose(out[k], h, atol=1e-5)


def test_plan2explore_reward_zero_when_members_agree_and_grows_with_spread():
    torch.manual_seed(0)
    cfg = tiny_cfg(p2e_members=5)
    p2e = Plan2Explore(deter_dim=6, stoch_dim=8, action_dim=2, cfg=cfg)
    x = torch.randn(20, 6 + 8 + 2)
    base = [w.detach().clone() for w in p2e.ensemble.parameters()]
    # all members equal to member 0: no disagreement at all
    with torch.no_grad():
        for p, b0 in zip(p2e.ensemble.parameters(), base):
            p.copy_(b0[:1].expand_as(p))
    assert torch.count_nonzero(p2e.disagreement(x)) == 0
    # members = member 0 + s * (a fixed perturbation): reward grows with s
    g = torch.Generator().manual_seed(1)
    noise = [torch.randn(p.shape, generator=g) for p in p2e.ensemble.parameters()]
    means = []
    for s in (0.01, 0.03, 0.1, 0.3):
        with torch.no_grad():
            for p, b0, n in zip(p2e.ensemble.parameters(), base, noise):
                p.copy_(b0[:1].expand_as(p) + s * n)
        with torch.no_grad():
            means.append(float(p2e.disagreement(x).mean()))
    assert all(a < b for a, b in zip(means, means[1:])), means
    assert means[0] > 0
    # and it is the members' variance, averaged over the outputs
    with torch.no_grad():
        ref = p2e.ensemble(x).var(0, unbiased=False).mean(-1)
        assert torch.allclose(p2e.disagreement(x), ref, rtol=1e-4, atol=1e-7)


def test_plan2explore_reward_is_differentiable_but_not_trained_by_the_actor():
    agent = DreamerV3P2E(OBS, ACT, {"preset": "tiny"}, seed=0)
    p2e = agent.streams[0]
    dyn = agent.wm.dynamics
    start = dyn.initial(4)
    action = torch.zeros(4, 2, requires_grad=True)
    s1 = dyn.img_step(start, action)
    traj = Imagined(state={k: torch.stack([start[k], s1[k]]) for k in start},
                    feat=torch.stack([dyn.feat(start), dyn.feat(s1)]),
                    action=torch.stack([action, torch.zeros(4, 2)]), dynamics=dyn)
    r = p2e.reward(traj)
    assert r.shape == (1, 4)
    (g,) = torch.autograd.grad(r.sum(), [action], retain_graph=True)
    assert torch.count_nonzero(g) > 0
    before = copy.deepcopy(p2e.state_dict())
    r = p2e.reward(traj)
    r.sum().backward(inputs=[action])
    assert all(p.grad is None for p in p2e.parameters())
    assert all(torch.equal(before[k], v) for k, v in p2e.state_dict().items())


# --- ICM --------------------------------------------------------------------------------
def test_icm_inverse_loss_is_mse_and_reward_is_forward_error():
    torch.manual_seed(0)
    # a huge clip so the recorded gradients are the loss's own; icm_scale != 1 so the
    # reward's scale is checked too
    icm = ICM(feat_dim=12, action_dim=2, cfg=tiny_cfg(grad_clip=1e9, icm_scale=0.7))
    beta = icm.beta
    assert beta == 0.2
    B, T = 2, 5
    feat = torch.randn(B, T, 12)
    action = torch.rand(B, T, 2) * 2 - 1
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[0, 3] = True          # an episode starts inside: (2 -> 3) is no transition
    ctx = ReplayContext(image=torch.zeros(B, T, 1, 1, 3), action=action, is_first=is_first,
                        post={}, feat=feat, dynamics=None)

    # the losses, by hand, on the parameters before the update
    params = dict(icm.named_parameters())
    e = icm.embed(feat)
    valid = torch.ones(B, T - 1)
    valid[0, 2] = 0.0
    inv_pred = torch.tanh(icm.inverse(torch.cat([e[:, :-1], e[:, 1:]], -1)))
    inv_err = ((inv_pred - action[:, :-1]) ** 2).sum(-1)
    inv_loss = (inv_err * valid).sum() / valid.sum()
    ed = e.detach()                # the forward loss sees the embedding stop-gradiented
    fwd_pred = icm.forward_model(torch.cat([ed[:, :-1], action[:, :-1]], -1))
    fwd_err = 0.5 * ((fwd_pred - ed[:, 1:]) ** 2).sum(-1)
    fwd_loss = (fwd_err * valid).sum() / valid.sum()
    # the masked-out transition matters: leaving it in would change the inverse loss
    assert abs(float((inv_err.mean() - inv_loss).detach())) > 1e-3
    # and the stop-gradient matters: without it the forward loss would reach the embedding
    leak = icm.forward_model(torch.cat([e[:, :-1], action[:, :-1]], -1)) - e[:, 1:]
    g_leak = torch.autograd.grad((leak ** 2).sum(), list(icm.embed.parameters()),
                                 retain_graph=True)
    assert any(torch.count_nonzero(g) > 0 for g in g_leak)
    names = list(params)
    g_inv = dict(zip(names, torch.autograd.grad(inv_loss, list(params.values()),
                                                retain_graph=True, allow_unused=True)))
    g_fwd = dict(zip(names, torch.autograd.grad(fwd_loss, list(params.values()),
                                                retain_graph=True, allow_unused=True)))

    # the update's gradients, recorded at the optimiser step (which is skipped)
    seen = {}
    icm.opt.step = lambda: seen.update(
        {k: None if p.grad is None else p.grad.clone() for k, p in icm.named_parameters()})
    m = icm.update(ctx)
    assert torch.allclose(m["icm_inverse_loss"], inv_loss.detach(), rtol=1e-5, atol=1e-7)
    assert torch.allclose(m["icm_forward_loss"], fwd_loss.detach(), rtol=1e-5, atol=1e-7)
    zero = torch.zeros(())
    for k in names:
        # total = (1 - beta) * inverse + beta * forward ...
        gi = zero if g_inv[k] is None else g_inv[k]
        gf = zero if g_fwd[k] is None else g_fwd[k]
        assert torch.allclose(seen[k], (1 - beta) * gi + beta * gf, rtol=1e-4, atol=1e-7), k
        if k.startswith("embed."):
            # ... and the forward loss does not train the embedding
            assert seen[k].abs().sum() > 0, k                 # the inverse loss does
            assert torch.allclose(seen[k], (1 - beta) * gi, rtol=1e-4, atol=1e-7), k
    # the forward loss through the module's own update: nothing reaches the embedding
    icm1 = ICM(feat_dim=12, action_dim=2, cfg=tiny_cfg(grad_clip=1e9, icm_beta=1.0))
    seen.clear()
    icm1.opt.step = lambda: seen.update(
        {k: None if p.grad is None else p.grad.clone() for k, p in icm1.named_parameters()})
    icm1.update(ctx)
    for k, g in seen.items():
        if k.startswith("embed."):
            assert g is None or torch.count_nonzero(g) == 0, k
        elif k.startswith("forward_model.") and k.endswith("weight"):
            assert torch.count_nonzero(g) > 0, k

    # the reward: scale * 1/2 ||f(e_t, a_t) - e_{t+1}||^2 on imagined transitions
    ifeat = torch.randn(4, 3, 12)                    # [H+1, N, F]
    iaction = torch.rand(4, 3, 2) * 2 - 1
    traj = Imagined(state={}, feat=ifeat, action=iaction, dynamics=None)
    with torch.no_grad():
        ie = icm.embed(ifeat)
        pred = icm.forward_model(torch.cat([ie[:-1], iaction[:-1]], -1))
        expect = 0.7 * 0.5 * ((pred - ie[1:]) ** 2).sum(-1)
        r = icm.reward(traj)
    assert r.shape == (3, 3)
    assert torch.allclose(r, expect, rtol=1e-5, atol=1e-8)
    assert (r > 0).all()


# --- each plug learns, inside its agent ----------------------------------------------------
@pytest.mark.parametrize("cls,keys", [
    (DreamerV3RND, ["rnd_pred_loss", "rnd_head_loss"]),
    (DreamerV3ICM, ["icm_inverse_loss", "icm_forward_loss"]),
    (DreamerV3P2E, ["p2e_loss"]),
], ids=["rnd", "icm", "p2e"])
def test_exploration_agent_losses_fall_on_a_fixed_batch(cls, keys):
    # learning rates 1e-3 so 50 updates move every loss well clear of noise
    agent = cls(OBS, ACT, {"preset": "tiny", "lr_world_model": 1e-3, "lr_actor_critic": 1e-3,
                           "rnd_lr": 1e-3, "icm_lr": 1e-3, "p2e_lr": 1e-3}, seed=0)
    agent.begin_phase(PRETRAIN)
    batch = synthetic_batch(reward=False)
    hist = [agent.train(batch) for _ in range(50)]
    mean = lambda k, sl: float(np.mean([h[k] for h in hist[sl]]))  # noqa: E731
    name = agent.streams[0].name
    for k in keys + ["image_loss", f"{name}_critic_loss"]:
        assert mean(k, slice(45, 50)) < 0.95 * mean(k, slice(0, 5)), k
    assert "extr_return" not in hist[-1]           # pretraining is reward-free
    assert np.isfinite(hist[-1]["actor_loss"])


def test_intrinsic_streams_are_off_in_adaptation_and_scratch_by_default():
    agent = DreamerV3RND(OBS, ACT, {"preset": "tiny"}, seed=0)
    agent.begin_phase(PRETRAIN)
    assert agent.stream_weights() == {"extr": 0.0, "rnd": 1.0}
    agent.begin_phase(ADAPT_A)
    assert agent.stream_weights() == {"extr": 1.0, "rnd": 0.0}
    m = agent.train(synthetic_batch())
    assert "rnd_pred_loss" not in m and "extr_return" in m
    agent = DreamerV3RND(OBS, ACT, {"preset": "tiny", "scratch_intr_weight": 0.5,
                                    "stream_weights": {"rnd": 2.0}}, seed=0)
    agent.begin_phase(SCRATCH)
    assert agent.stream_weights() == {"extr": 1.0, "rnd": 1.0}
    m = agent.train(synthetic_batch())
    assert "rnd_return" in m and "extr_return" in m   # each stream its own critic


def test_streams_can_be_combined_on_one_backbone():
    agent = DreamerV3RND(OBS, ACT, {"preset": "tiny", "streams": ["rnd", "p2e", "icm"]},
                         seed=0)
    assert sorted(agent.behavior.critics) == ["extr", "icm", "p2e", "rnd"]
    agent.begin_phase(PRETRAIN)
    m = agent.train(synthetic_batch(reward=False))
    for name in ("rnd", "p2e", "icm"):
        assert f"{name}_return" in m and f"{name}_scale" in m


def test_a_new_reward_stream_plugs_in_by_name():
    """The interface DreamSAC's |ΔH| bonus will use: register a stream, name it in config."""
    from agents.dreamer.agent import STREAMS, DreamerV3, register_stream
    from agents.dreamer.streams import RewardStream

    class Constant(RewardStream):
        name = "const"

        def reward(self, traj):
            return torch.ones(traj.feat.shape[0] - 1, traj.feat.shape[1])

    register_stream("const", lambda agent: Constant())
    try:
        agent = DreamerV3(OBS, ACT, {"preset": "tiny", "streams": ["const"]}, seed=0)
        agent.begin_phase(PRETRAIN)
        m = agent.train(synthetic_batch(reward=False))
        # a reward of 1 per step: positive λ-returns, its own critic and normaliser
        assert m["const_reward"] == 1.0 and m["const_return"] > 0
        assert "const" in agent.behavior.critics and "const" in agent.behavior.retnorms
    finally:
        STREAMS.pop("const")
