"""DreamSAC (agents/dreamsac): modules, losses, exploration, phases, checkpoints, ood-eval.

Fast (tiny preset, batches of 2 × 8), seeded, one torch thread.
"""
from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

from agents.dreamsac.agent import DreamSAC, smoothness_penalty
from agents.dreamsac.augment import ViewAugment, blur_kernel
from agents.dreamsac.behavior import TanhActor
from agents.dreamsac.config import PRESETS, resolve_config
from agents.dreamsac.contrastive import info_nce
from agents.dreamsac.encoder import ResNetTrunk, SlotAttention, sinusoidal_2d
from agents.dreamsac.exploration import (AnnealedSymmetry, anneal_weight, scaled_t_anneal,
                                         real_symmetry_reward, symmetry_reward)
from agents.dreamsac.world_model import (SlotDecoder, SlotHamiltonianDynamics, gaussian_kl,
                                         scale_gradient)
from agents.dreamer.world_model import preprocess
from ood_suite.evaluator.agent import ADAPT_A, ADAPT_B, EVALUATE, PRETRAIN, SCRATCH

OBS = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
ACT = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


def batch(b: int = 2, t: int = 8, seed: int = 0, reward: bool = True) -> dict:
    rng = np.random.default_rng(seed)
    obs = np.zeros((b, t, 64, 64, 3), np.uint8)
    action = rng.uniform(-1, 1, (b, t, 2)).astype(np.float32)
    for i in range(b):
        pos = rng.uniform(16, 48, 2)
        for j in range(t):
            if j:
                pos = np.clip(pos + 6 * action[i, j - 1], 4, 60)
            y, x = pos.astype(int)
            obs[i, j, y - 4:y + 4, x - 4:x + 4] = (255, 200, 50)
    out = {"obs": obs, "action": action, "is_first": np.zeros((b, t), bool),
           "is_terminal": np.zeros((b, t), bool)}
    out["is_first"][:, 0] = True
    if reward:
        out["reward"] = rng.normal(size=(b, t)).astype(np.float32)
    return out


def tiny(seed: int = 0, **kw) -> DreamSAC:
    return DreamSAC(OBS, ACT, {"preset": "tiny", **kw}, seed=seed)


# --- modules -----------------------------------------------------------------------------
def test_module_shapes_at_paper_slot_layout():
    cfg = resolve_config({"preset": "tiny", "num_slots": 6, "slot_dim": 128, "slot_in": 32})
    trunk = ResNetTrunk(width=16, stages=2, image_size=64, out=32)
    x = torch.rand(3, 64, 64, 3, generator=torch.Generator().manual_seed(0)) - 0.5
    assert trunk.feature_map(x).shape == (3, 32, 8, 8)
    emb = trunk(x)
    assert emb.shape == (3, 64 * 32) and trunk.locations == 64
    dyn = SlotHamiltonianDynamics(trunk.locations, trunk.loc_dim, 2, cfg)
    b, t = 2, 3
    post, prior = dyn.observe(emb[None].expand(b, t, -1), torch.zeros(b, t, 2),
                              torch.tensor([[True, False, False]] * b))
    for s in (post, prior):
        assert s["z"].shape == s["mean"].shape == s["std"].shape == (b, t, 6, 128)
        assert s["deter"].shape == (b, t, cfg["deter"])
    q, p = dyn.qp(post)
    assert q.shape == p.shape == (b, t, 6, 64)
    assert (post["std"] > 0).all() and (prior["std"][:, 0] == 1).all()
    feat = dyn.feat(post)
    assert feat.shape == (b, t, dyn.feat_dim) and dyn.feat_dim == cfg["deter"] + 6 * 128
    assert SlotDecoder(dyn.feat_dim, 4).forward(feat.reshape(b * t, -1)).shape == (6, 64, 64, 3)
    nxt = dyn.imagine_step({k: v[:, -1] for k, v in post.items()}, torch.ones(b, 2))
    assert nxt["z"].shape == (b, 6, 128) and dyn.energy(nxt).shape == (b,)
    actor = TanhActor(dyn.feat_dim, 2, 16, 4)
    dist = actor(feat[:, 0])
    a = dist.sample()
    assert a.shape == (b, 2) and a.abs().max() < 1 and dist.entropy().shape == (b,)
    assert sum(isinstance(m, torch.nn.ELU) for m in actor.modules()) == 4


def test_tanh_entropy_is_exact_and_pulls_a_saturated_sample_back():
    """The change of variables log(1 - tanh^2 u) is exact, finite where tanh^2 rounds to 1,
    and its gradient stays -2 sign(u) at a saturated sample. (The 1e-6 floor it replaced
    gave 0.016 at u = 10 and nothing beyond: a saturated actor stayed bang-bang.)"""
    from agents.dreamsac.behavior import TanhNormal, log_one_minus_tanh_sq
    u = torch.tensor([-3.0, -0.5, 0.0, 0.7, 2.5], dtype=torch.float64)
    assert torch.allclose(log_one_minus_tanh_sq(u), torch.log(1 - torch.tanh(u) ** 2),
                          rtol=1e-12)
    loc = torch.tensor([[10.0, -30.0]], requires_grad=True)
    d = TanhNormal(loc, torch.full((1, 2), 0.1))
    d.sample_from(torch.zeros(1, 2))
    ent = d.entropy()
    assert torch.isfinite(ent).all()
    # H[N(mu, 0.1)] + 2 (log 2 - |u| - softplus(-2|u|)) summed over the two dimensions
    expected = 2 * (0.5 + 0.5 * math.log(2 * math.pi) + math.log(0.1)) \
        + 2 * (2 * math.log(2) - 40.0)
    assert float(ent.detach()) == pytest.approx(expected, rel=1e-5)
    ent.sum().backward()
    assert torch.allclose(loc.grad, torch.tensor([[-2.0, 2.0]]), atol=1e-6)


def _entropy_after_a_pull_to_the_bound(actent: float, steps: int = 300) -> float:
    """The tanh-Gaussian actor's entropy after ``steps`` Adam steps on −(adv + actent·H),
    adv = −0.05‖a − 1‖²: a weak, differentiable pull toward the action bound, the
    bang-bang direction of a locomotion return's gradient."""
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    actor = TanhActor(16, 6, 64, 2)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3, eps=1e-5)
    feat = torch.randn(256, 16, generator=g)
    for _ in range(steps):
        dist = actor(feat)
        adv = -0.05 * ((dist.sample(g) - 1.0) ** 2).sum(-1)
        loss = -(adv + actent * dist.entropy()).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(dist.entropy().mean())


def test_the_actor_entropy_weight_keeps_the_tanh_gaussian_from_collapsing():
    """A tanh-Gaussian's entropy is unbounded below (its saturation term), so DreamerV3's
    weight, set for a bounded Normal (≥ −0.9 nats a dimension), lets a pull toward the
    bound drive it to a deterministic, saturated actor — what version 11 did in Opt A
    (seed 1: +2.3 → −17.7 nats). DreamSAC's own weight keeps it above −|A| = −6."""
    from agents.dreamer.config import DEFAULTS as BACKBONE
    ours = resolve_config(budget="cpu")["actent"]
    assert ours > BACKBONE["actent"]
    assert _entropy_after_a_pull_to_the_bound(ours) > -6.0
    assert _entropy_after_a_pull_to_the_bound(BACKBONE["actent"]) < -12.0


def test_the_update_weighs_the_actor_entropy_by_actent():
    """The weight the test above calibrates is the one DreamSAC's update uses: one fixed-
    seed update with another ``actent`` trains another actor and the same world model."""
    def after_one_update(actent):
        agent = tiny(seed=0, actent=actent)
        agent.begin_phase(SCRATCH)
        agent.train(batch(seed=0))
        return agent

    base, same, other = after_one_update(0.01), after_one_update(0.01), after_one_update(1.0)
    pairs = lambda m1, m2: zip(m1.state_dict().values(), m2.state_dict().values())
    assert all(torch.equal(a, b) for a, b in pairs(base.behavior.actor, same.behavior.actor))
    assert all(torch.equal(a, b) for a, b in pairs(base.wm, other.wm))
    assert not all(torch.equal(a, b) for a, b in pairs(base.behavior.actor,
                                                        other.behavior.actor))


@pytest.mark.parametrize("bad", [0, -1.0, "5", True])
def test_a_bad_post_bound_is_a_clear_error(bad):
    with pytest.raises(ValueError, match="post_bound.? must be"):
        resolve_config({"preset": "tiny", "post_bound": bad})


@pytest.mark.parametrize("bad", ["0.5", True, None, -0.1, 1.5])
def test_dyn_to_encoder_must_be_a_share(bad):
    # a string or a bool would be read as a number silently; outside [0, 1] it is no share
    with pytest.raises(ValueError, match="dyn_to_encoder.? must be"):
        resolve_config({"preset": "tiny", "dyn_to_encoder": bad})


@pytest.mark.parametrize("over", [{"drift_to_encoder": "0.5"}, {"drift_to_encoder": 1.5},
                                  {"drift_to_encoder": 0.5, "ham_separable": False},
                                  {"drift_to_encoder": 0.5, "ham_separable": True,
                                   "train_integrator": "leapfrog"}])
def test_drift_to_encoder_is_a_share_of_an_analytic_euler_drift(over):
    with pytest.raises(ValueError, match="drift_to_encoder"):
        resolve_config({"preset": "tiny", **over})


def test_drift_to_encoder_trains_p_through_the_drift_alone():
    """The share drift_to_encoder of the gradient of L_dyn's q part reaches the
    posterior's p_{t−1}, none its q_{t−1}; the losses' values and the prior's gradient are
    those without it."""
    def run(share):
        wm = tiny(ham_separable=True, drift_to_encoder=share).wm
        post, prior, _ = wm.observe(preprocess(batch(), "cpu"))
        dyn, rep, _ = wm.kl_losses(post, prior)
        dyn = dyn.mean()
        d = wm.dynamics.d
        (g,) = torch.autograd.grad(dyn, post["mean"], retain_graph=True, allow_unused=True)
        g = torch.zeros_like(post["mean"]) if g is None else g
        ham = list(wm.dynamics.ham.parameters()) + list(wm.dynamics.prior_std.parameters())
        return (float(dyn), float(rep.mean()), float(g[..., :d].abs().sum()),
                g[..., d:].abs().sum((0, 2, 3)), _grads(dyn, ham))
    off, half, full = run(0.0), run(0.5), run(1.0)
    assert off[:2] == half[:2] == full[:2]                    # the same values
    assert off[2] == half[2] == full[2] == 0.0                # never through q_{t−1}
    assert float(off[3].sum()) == 0.0 and float(full[3].sum()) > 0
    assert torch.allclose(half[3], 0.5 * full[3], rtol=1e-4)
    # the last step's p predicts nothing in the sequence: no gradient reaches it
    assert float(full[3][-1]) == 0.0
    assert off[4] == pytest.approx(full[4], rel=1e-6)         # the prior trains as before


def test_the_default_posterior_is_bounded():
    """Version 6: unbounded, the posterior's scale diverged in pretraining (issue 17)."""
    assert resolve_config({"preset": "small"})["post_bound"] == 5.0
    assert resolve_config({"preset": "paper"})["post_bound"] == 5.0


@pytest.mark.parametrize("bad", [0.1, 0.05, "1", True])
def test_a_bad_max_std_is_a_clear_error(bad):
    with pytest.raises(ValueError, match="max_std.? must be"):
        resolve_config({"preset": "tiny", "max_std": bad})


def test_posterior_and_prior_stds_are_bounded():
    """Version 8: std in [min_std, max_std] for the posterior and the prior however large
    the heads' outputs (unbounded, L_dyn and L_rep widened each other until a sample was
    mostly noise: std 4.9 against a spread of 0.35 over frames); max_std=None is the
    unbounded softplus."""
    b, t = 2, 3
    emb = torch.randn(b, t, 16 * 8, generator=torch.Generator().manual_seed(0))

    def stds(top, shift):
        cfg = resolve_config({"preset": "tiny", "max_std": top})
        torch.manual_seed(0)
        dyn = SlotHamiltonianDynamics(16, 8, 2, cfg)
        with torch.no_grad():
            dyn.post_net[-1].bias[cfg["slot_dim"]:] = shift
            dyn.prior_std.bias[:] = shift
        post, prior = dyn.observe(emb, torch.zeros(b, t, 2),
                                  torch.zeros(b, t, dtype=torch.bool))
        return post["std"].detach(), prior["std"][:, 1:].detach()   # step 0: N(0, I)

    for s in stds(1.0, 40.0):
        assert s.max() <= 1.0 and s.max() > 0.99
    for s in stds(1.0, -40.0):
        assert s.min() >= 0.1 and s.min() < 0.11
    for s in stds(None, 40.0):
        assert s.max() > 30.0
    assert resolve_config({"preset": "small"})["max_std"] == 1.0
    assert resolve_config({"preset": "paper"})["max_std"] == 1.0
    assert resolve_config({"preset": "small"})["prior_from_mean"] is True


@pytest.mark.parametrize("from_mean", [True, False])
def test_the_prior_flows_the_posterior_mean(from_mean):
    """Version 9: the prior of Z_t is Φ of the posterior's mean of Z_{t−1}, imagination
    starts from that mean and the real |ΔH| is taken between means (a Hamiltonian flow
    keeps phase-space volume: fed samples, version 8's prior carried their noise into every
    prediction, 374 of its 380 nats of KL). prior_from_mean=False is the sample, as before."""
    b, t = 2, 4
    g = torch.Generator().manual_seed(0)
    emb, act = torch.randn(b, t, 16 * 8, generator=g), torch.randn(b, t, 2, generator=g)
    cfg = resolve_config({"preset": "tiny", "prior_from_mean": from_mean})
    torch.manual_seed(0)
    dyn = SlotHamiltonianDynamics(16, 8, 2, cfg)
    with torch.no_grad():
        post, prior = dyn.observe(emb, act, torch.zeros(b, t, dtype=torch.bool))
        src = post["mean"] if from_mean else post["z"]
        assert not torch.allclose(post["mean"], post["z"])        # the sample differs
        mean, std = dyn.prior_from(src[:, :-1], act[:, 1:])
        assert torch.allclose(prior["mean"][:, 1:], mean, atol=1e-5)
        assert torch.allclose(prior["std"][:, 1:], std, atol=1e-6)
        start = dyn.imagine_start({k: v[:, 0] for k, v in post.items()})
        assert torch.equal(start["z"], src[:, 0])
        r, _ = real_symmetry_reward(dyn, post, torch.zeros(b, t, dtype=torch.bool))
        energy = dyn.energy({**post, "z": src})
        assert torch.allclose(r, (energy[:, 1:] - energy[:, :-1]).abs(), atol=1e-5)


def test_posterior_mean_is_softly_bounded():
    """|posterior mean| < post_bound however large the MLP's output (unbounded, the latents'
    scale drifted to ~500 in pretraining and the Hamiltonian prior could not follow);
    inside the bound it is nearly the identity; post_bound=None is the unbounded mean."""
    b, t = 2, 3
    emb = torch.randn(b, t, 16 * 8, generator=torch.Generator().manual_seed(0))

    def posterior_mean(bound, shift):
        cfg = resolve_config({"preset": "tiny", "post_bound": bound})
        torch.manual_seed(0)                     # the same weights for either bound
        dyn = SlotHamiltonianDynamics(16, 8, 2, cfg)
        with torch.no_grad():
            dyn.post_net[-1].bias[: cfg["slot_dim"]] = shift
        post, _ = dyn.observe(emb, torch.zeros(b, t, 2), torch.zeros(b, t, dtype=torch.bool))
        return post["mean"].detach()

    assert posterior_mean(5.0, 40.0).abs().max() < 5.0          # a mean far out
    assert posterior_mean(None, 40.0).abs().max() > 30.0
    small = posterior_mean(None, 0.0)
    assert 0 < small.abs().max() < 1.0
    # the first frame's (later frames also differ through the samples fed back into h_t)
    assert torch.allclose(posterior_mean(5.0, 0.0)[:, 0], small[:, 0], rtol=0.02, atol=1e-6)


def test_sinusoidal_position_embedding():
    pe = sinusoidal_2d(8, 8, 16)
    assert pe.shape == (8, 8, 16)
    assert torch.allclose(pe[:, 0, :8], pe[:, 5, :8])      # row half ignores the column
    assert not torch.allclose(pe[0, :, :8], pe[3, :, :8])
    assert len({tuple(v.tolist()) for v in pe.reshape(-1, 16)}) == 64    # all distinct


def test_slot_attention_is_permutation_equivariant_in_its_slots():
    torch.manual_seed(0)
    sa = SlotAttention(in_dim=12, slot_dim=16, iters=3, hidden=32)
    x = torch.randn(2, 20, 12)
    slots = torch.randn(2, 5, 16)
    perm = torch.tensor([3, 0, 4, 1, 2])
    out, attn = sa(x, slots)
    out_p, attn_p = sa(x, slots[:, perm])
    assert torch.allclose(out_p, out[:, perm], atol=1e-5)
    assert torch.allclose(attn_p, attn[:, perm], atol=1e-6)
    assert torch.allclose(attn.sum(1), torch.ones(2, 20), atol=1e-4)   # softmax over slots
    assert not torch.allclose(out[:, 0], out[:, 1])


# --- contrastive loss and augmentations ----------------------------------------------------
def test_info_nce_matches_a_direct_computation():
    g = torch.Generator().manual_seed(1)
    k, d, tau = 4, 6, 0.07
    z1, z2 = torch.randn(k, d, generator=g), torch.randn(k, d, generator=g)
    views = [*z1, *z2]

    def cos(u, v):
        return float(u @ v / (u.norm() * v.norm()))
    total = 0.0
    for i in range(2 * k):
        j = (i + k) % (2 * k)
        num = math.exp(cos(views[i], views[j]) / tau)
        den = sum(math.exp(cos(views[i], views[m]) / tau) for m in range(2 * k) if m != i)
        total += -math.log(num / den)
    assert info_nce(z1, z2, tau).item() == pytest.approx(total / (2 * k), rel=1e-5)


def test_info_nce_lower_for_matched_than_shuffled_pairs():
    g = torch.Generator().manual_seed(2)
    z = torch.randn(8, 16, generator=g)
    z2 = z + 0.1 * torch.randn(8, 16, generator=g)
    shuffled = z2[torch.tensor([1, 2, 3, 4, 5, 6, 7, 0])]
    assert info_nce(z, z2).item() < 0.1 < info_nce(z, shuffled).item()


def test_augmentations_keep_shape_dtype_and_are_seeded():
    assert blur_kernel(64) == 7 and blur_kernel(224) == 23
    aug = ViewAugment(64)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(4, 64, 64, 3, generator=g) - 0.5
    before = torch.random.get_rng_state()
    a = aug(x, torch.Generator().manual_seed(5))
    assert torch.equal(torch.random.get_rng_state(), before)   # global RNG untouched
    b = aug(x, torch.Generator().manual_seed(5))
    c = aug(x, torch.Generator().manual_seed(6))
    assert a.shape == x.shape and a.dtype == x.dtype
    assert torch.equal(a, b) and not torch.allclose(a, c)
    assert not torch.allclose(a, x)
    assert a.min() >= -0.5 - 1e-6 and a.max() <= 0.5 + 1e-6
    # frame-wise: each frame's view depends on that frame only (nothing temporal)
    y = x.clone()
    y[1:] = torch.rand(3, 64, 64, 3, generator=g) - 0.5
    assert torch.allclose(aug(y, 5)[0], aug(x, 5)[0], atol=1e-6)


# --- exploration ---------------------------------------------------------------------------
def test_table6_t_anneal_of_every_suite_task():
    """Supplementary Table 6, pinned: DreamSAC's table covers every task of the suite."""
    from ood_suite import catalog
    table6 = {"AcrobotSwingup": 200_000, "ReacherHard": 500_000, "HopperHop": 500_000,
              "WalkerWalk": 500_000, "WalkerRun": 500_000, "CheetahRun": 500_000,
              "QuadrupedRun": 1_000_000, "QuadrupedEscape": 1_000_000,
              "HumanoidWalk": 1_000_000, "FetchReach": 200_000, "FetchPush": 500_000,
              "FetchSlide": 1_000_000}
    assert {t: scaled_t_anneal(f"OOD/{t}-Train-v0", None) for t in catalog.TASKS} == table6


def test_annealing_weight_and_table6_scaling():
    assert [anneal_weight(t, 100) for t in (-5, 0, 25, 100, 1e6)] == [0.0, 0.0, 0.25, 1.0, 1.0]
    assert anneal_weight(10, 0) == 1.0
    assert scaled_t_anneal("OOD/AcrobotSwingup-Train-v0", None) == 200_000
    assert scaled_t_anneal("OOD/AcrobotSwingup-UnseenGravity-v0", 100_000) == 10_000
    assert scaled_t_anneal("OOD/HumanoidWalk-Train-v0", 2_000_000) == 1_000_000
    assert scaled_t_anneal(None, 10) is None
    assert scaled_t_anneal("Pendulum-v1", 10) is None          # not a suite task
    agent = tiny()
    agent.begin_phase(PRETRAIN, env_id="OOD/FetchPush-Train-v0", total_steps=20_000)
    assert agent.t_anneal == 5_000
    agent.env_steps = 1_250
    assert agent.anneal_weight() == 0.25
    obs = batch()["obs"][:, 0]
    agent.policy(obs, np.array([True, True]), None, "explore")
    assert agent.env_steps == 1_252
    agent.policy(obs, np.array([True, True]), None, "eval")     # eval steps do not count
    assert agent.env_steps == 1_252


class _Dyn:
    def __init__(self, values):
        self.values = values

    def energy(self, state):
        return state["e"]


def test_symmetry_reward_and_running_std_normalisation():
    e = torch.tensor([[1.0, 0.0], [3.0, -1.0], [2.0, -1.0]])    # [H+1, N]
    r = symmetry_reward(_Dyn(None), {"e": e})
    assert torch.equal(r, torch.tensor([[2.0, 1.0], [1.0, 0.0]]))
    stream = AnnealedSymmetry(rnd=None, source="imagined")
    assert stream.w == 1.0
    g = torch.Generator().manual_seed(0)
    outs, raws = [], []
    for _ in range(50):
        e = torch.cumsum(5.0 * torch.randn(9, 16, generator=g), 0)
        traj = type("T", (), {"dynamics": _Dyn(None), "state": {"e": e}})
        raws.append(symmetry_reward(_Dyn(None), {"e": e}))
        outs.append(stream.reward(traj))
    raw = torch.cat([x.flatten() for x in raws])
    assert float(stream.sym_rms.std) == pytest.approx(float(raw.double().std(unbiased=False)), rel=1e-4)
    assert float(stream.sym_rms.mean) == pytest.approx(float(raw.double().mean()), rel=1e-4)
    assert float(torch.cat([o.flatten() for o in outs[25:]]).std()) == pytest.approx(1.0, abs=0.15)
    assert float(raw.std()) > 3.0                      # the raw scale was far from 1


def test_eq17_mix_of_the_two_normalised_rewards():
    class FakeRND(torch.nn.Module):
        def reward(self, traj):
            return torch.full((2, 3), 4.0)
    s = AnnealedSymmetry(FakeRND(), source="imagined")
    traj = type("T", (), {"dynamics": _Dyn(None),
                          "state": {"e": torch.tensor([[0.0] * 3, [1.0] * 3, [3.0] * 3])}})
    s.w = 0.0
    assert torch.allclose(s.reward(traj), torch.full((2, 3), 4.0))
    s.w = 0.25
    out = s.reward(traj)      # rms now holds r_sym = [1, 2]: std 0.5
    assert torch.allclose(out, 0.75 * 4.0 + 0.25 * torch.tensor([[1.0] * 3, [2.0] * 3]) / 0.5,
                          atol=1e-4)


def test_smoothness_penalty_form():
    a = torch.tensor([[[0.0, 0.0]], [[1.0, 0.0]], [[1.0, 2.0]]])   # [T=3, N=1, A=2]
    assert smoothness_penalty(a, 0.01).item() == pytest.approx(0.01 * (1.0 + 4.0) / 2)
    assert smoothness_penalty(a[:1], 0.01).item() == 0.0
    agent = tiny()
    agent.begin_phase(PRETRAIN)
    m = agent.train(batch(reward=False))
    assert m["actor_reg"] > 0
    off = tiny(lambda_s=0.0)
    off.begin_phase(PRETRAIN)
    assert "actor_reg" not in off.train(batch(reward=False))


# --- world model losses ----------------------------------------------------------------------
def test_gaussian_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    m1, m2 = torch.randn(3, 2, 5, generator=g), torch.randn(3, 2, 5, generator=g)
    s1, s2 = torch.rand(3, 2, 5, generator=g) + 0.1, torch.rand(3, 2, 5, generator=g) + 0.1
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(m1, s1),
                                            torch.distributions.Normal(m2, s2)).sum((-1, -2))
    assert torch.allclose(gaussian_kl(m1, s1, m2, s2), ref, atol=1e-5)


def _grads(loss, params):
    gs = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return sum(0.0 if g is None else float(g.abs().sum()) for g in gs)


def _kl_grads(share: float) -> dict[str, float]:
    """Each KL term's gradient (sum of |∂|) on the encoder and on the prior."""
    wm = tiny(dyn_to_encoder=share).wm
    post, prior, _ = wm.observe(preprocess(batch(), "cpu"))
    dyn, rep, _ = wm.kl_losses(post, prior)
    dyn, rep = dyn.mean(), rep.mean()
    ham = list(wm.dynamics.ham.parameters()) + list(wm.dynamics.prior_std.parameters())
    enc = wm.param_groups()["encoder"]
    return {"dyn_enc": _grads(dyn, enc), "dyn_prior": _grads(dyn, ham),
            "dyn_H": _grads(dyn, list(wm.dynamics.ham.H.parameters())),
            "rep_enc": _grads(rep, enc), "rep_prior": _grads(rep, ham)}


@pytest.mark.parametrize("share", [0.0, 0.3, 1.0])
def test_scale_gradient_keeps_the_value_and_scales_the_gradient(share):
    x = torch.randn(4, 3, generator=torch.Generator().manual_seed(0))
    x[0, 0] = float("inf")          # an unbounded posterior's value passes as it is
    x.requires_grad_(True)
    y = scale_gradient(x * 2.0, share)
    assert torch.equal(y, x * 2.0)
    x = x.detach()[1:].requires_grad_(True)
    y = scale_gradient(x * 2.0, share)
    if share == 0:
        assert not y.requires_grad
    else:
        (g,) = torch.autograd.grad((y * y).sum(), x)
        assert torch.allclose(g, share * 8.0 * x.detach())


def test_kl_stop_gradient_directions():
    """L_rep trains the encoder only; L_dyn the prior (through ∂H: create_graph), and the
    encoder through Z_{t−1} with the share ``dyn_to_encoder`` of its gradient: none at 0,
    DreamerV3's whole path at 1, proportionally between."""
    off, part, full = (_kl_grads(s) for s in (0.0, 0.25, 1.0))
    for g in (off, part, full):
        assert g["dyn_prior"] > 0 and g["dyn_H"] > 0
        assert g["rep_enc"] > 0 and g["rep_prior"] == 0.0
    assert off["dyn_enc"] == 0.0 and full["dyn_enc"] > 0
    assert part["dyn_enc"] == pytest.approx(0.25 * full["dyn_enc"], rel=1e-4)
    # the share scales the encoder's path only: the prior's gradient is the same
    assert part["dyn_prior"] == pytest.approx(full["dyn_prior"], rel=1e-5)
    assert off["dyn_prior"] == pytest.approx(full["dyn_prior"], rel=1e-5)


def test_integrator_is_a_switch():
    a, b = tiny(imag_integrator="euler"), tiny(imag_integrator="leapfrog")
    assert a.wm.dynamics.train_integrator == "euler"
    state = a.wm.dynamics.initial(2)
    state["z"] = torch.randn(2, 3, 16, generator=torch.Generator().manual_seed(0))
    act = torch.ones(2, 2)
    za = a.wm.dynamics.imagine_step(state, act)["z"]
    zb = b.wm.dynamics.imagine_step(state, act)["z"]    # same weights (same seed)
    assert za.shape == zb.shape and not torch.allclose(za, zb)
    with pytest.raises(ValueError):
        tiny(train_integrator="rk4")
    with pytest.raises(ValueError):
        tiny(exploration="curiosity")
    with pytest.raises(ValueError):
        resolve_config({"tua": 0.1})


# --- phases --------------------------------------------------------------------------------
def _snap(params):
    return [p.detach().clone() for p in params]


def _changed(before, params):
    return any(not torch.equal(a, b) for a, b in zip(before, params))


def test_opt_b_changes_H_and_not_the_encoder_opt_a_changes_neither():
    agent = tiny()
    agent.begin_phase(PRETRAIN)
    agent.train(batch(reward=False))
    wm = agent.wm
    enc = wm.param_groups()["encoder"]
    H = list(wm.dynamics.ham.parameters())
    head = wm.param_groups()["reward"]
    actor = lambda: list(agent.behavior.actor.parameters())   # noqa: E731 - re-initialised
    for phase, h_moves in ((ADAPT_A, False), (ADAPT_B, True)):
        agent.begin_phase(phase)
        e0, h0, r0, a0 = _snap(enc), _snap(H), _snap(head), _snap(actor())
        for i in range(2):
            agent.train(batch(seed=i))
        assert not _changed(e0, enc), phase
        assert _changed(h0, H) == h_moves, phase
        assert _changed(r0, head) and _changed(a0, actor()), phase
    lrs = {g["name"]: g["lr"] for g in agent.wm_opt.param_groups}
    assert lrs == {"encoder": 0.0, "dynamics": 1e-5, "reward": 1e-4}
    assert all(not p.requires_grad for p in enc)
    # the encoder group is the trunk plus the posterior path, nothing of the prior
    ids = {id(p) for p in enc}
    assert all(id(p) not in ids for p in H)
    assert all(id(p) in ids for p in wm.dynamics.slot_attn.parameters())
    # and h_t's GRU, which q_phi reads: Opt B must not move it
    assert all(id(p) in ids for p in wm.dynamics.gru.parameters())


def test_actor_is_reinitialised_on_adaptation():
    agent = tiny()
    agent.begin_phase(PRETRAIN)
    agent.train(batch(reward=False))
    before = _snap(agent.behavior.actor.parameters())
    agent.begin_phase(ADAPT_A)
    assert _changed(before, list(agent.behavior.actor.parameters()))


@pytest.mark.parametrize("exploration", ["symmetry_only", "rnd", "icm", "p2e", "none"])
def test_exploration_ablations_train(exploration):
    agent = tiny(exploration=exploration)
    agent.begin_phase(PRETRAIN)
    m = agent.train(batch(reward=False))
    assert all(np.isfinite(float(v)) for v in m.values())
    if exploration != "none":
        assert "actor_loss" in m
    assert ("anneal_w" in m) == (exploration == "symmetry_only")


def test_an_update_with_the_compiled_potential_trains(monkeypatch, donated_buffers_on):
    """The `small` preset's compiled V derivative (compile_potential) through a whole
    pretraining update — the world model's prior and the actor's backward — with the
    same losses as the eager derivative (the ``aot_eager`` backend: dynamo and
    AOTAutograd, no C++ kernels to wait for). With torch's donated buffers on, a
    compiled backward may run only once: an actor's backward that kept its graph for the
    critic's (version 10's order) fails here."""
    from agents.dreamsac import hamiltonian
    real = torch.compile
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: real(fn, backend="aot_eager", **kw))
    monkeypatch.setattr(hamiltonian, "_COMPILED", {})
    torch._dynamo.reset()              # compiled here, not taken from an earlier test
    losses, params = {}, {}
    for compiled in (False, True):
        agent = tiny(ham_separable=True, compile_potential=compiled)
        agent.begin_phase(PRETRAIN)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            m = agent.train(batch(reward=False))
        assert not [c for c in caught if "running it eager" in str(c.message)]
        losses[compiled] = {k: float(v) for k, v in m.items() if k.endswith("loss")}
        # the parameters after the step: the gradients of the compiled path, too
        params[compiled] = [p.detach().clone() for p in
                            [*agent.wm.parameters(), *agent.behavior.parameters()]]
    assert "actor_loss" in losses[True] and "dyn_loss" in losses[True]
    for k, v in losses[False].items():
        assert losses[True][k] == pytest.approx(v, rel=1e-4, abs=1e-6), k
    for a, b in zip(params[False], params[True]):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)


def test_symmetry_stream_switches_from_rnd_to_dH():
    agent = tiny()
    agent.begin_phase(PRETRAIN, env_id="OOD/AcrobotSwingup-Train-v0", total_steps=1000)
    assert agent.t_anneal == 100
    m0 = agent.train(batch(reward=False))
    assert m0["anneal_w"] == 0.0 and "rnd_pred_loss" in m0
    agent.env_steps = 100
    m1 = agent.train(batch(reward=False))
    assert m1["anneal_w"] == 1.0 and "rnd_pred_loss" not in m1
    assert float(agent.streams[0].sym_rms.count) > 0


def test_save_load_gives_identical_actions(tmp_path):
    agent = tiny(seed=3)
    agent.begin_phase(PRETRAIN)
    agent.train(batch(reward=False))
    agent.env_steps = 40
    path = str(tmp_path / "ck.pt")
    agent.save(path)
    other = tiny(seed=99)
    other.load(path)
    other.resume_phase(PRETRAIN)
    obs = batch(seed=4)["obs"]
    for mode in ("eval", "explore"):
        sa = sb = None
        for t in range(3):
            first = np.array([t == 0] * 2)
            a1, sa = agent.policy(obs[:, t], first, sa, mode)
            a2, sb = other.policy(obs[:, t], first, sb, mode)
            np.testing.assert_array_equal(a1, a2)
    assert other.env_steps == agent.env_steps
    m1, m2 = agent.train(batch(seed=5, reward=False)), other.train(batch(seed=5, reward=False))
    assert m1 == m2


def test_eval_is_deterministic_and_evaluate_does_not_learn():
    agent = tiny()
    agent.begin_phase(EVALUATE)
    assert agent.train(batch()) == {}
    obs = batch()["obs"][:, 0]
    a1, _ = agent.policy(obs, np.array([True, True]), None, "eval")
    a2, _ = agent.policy(obs, np.array([True, True]), None, "eval")
    np.testing.assert_array_equal(a1, a2)
    assert a1.dtype == np.float32 and a1.shape == (2, 2)


def test_presets_are_complete_and_budgets_map():
    for name, preset in PRESETS.items():
        assert set(preset) == set(PRESETS["tiny"]), name
    assert DreamSAC.default_config("smoke")["preset"] == "tiny"
    assert DreamSAC.default_config("cpu")["preset"] == "small"
    paper = resolve_config({"preset": "paper"})
    assert (paper["num_slots"], paper["slot_dim"], paper["slot_iters"]) == (6, 128, 3)
    assert (paper["tau"], paper["lambda_s"], paper["beta_dyn"], paper["beta_rep"]) == \
        (0.07, 0.01, 0.5, 0.1)
    assert (paper["ac_units"], paper["ac_layers"], paper["ham_layers"]) == (256, 4, 4)


# --- the evaluator, end to end --------------------------------------------------------------
def test_dreamsac_completes_a_smoke_job_in_ood_eval(tmp_path, capsys):
    import json
    import sqlite3

    from ood_suite.evaluator import cli
    res = tmp_path / "results.sqlite"
    rc = cli.main(["run", "--agent", "dreamsac", "--env", "OOD/AcrobotSwingup-Train-v0",
                   "--protocol", "zeroshot-b", "--budget", "smoke", "--workers", "0",
                   "--no-progress", "--no-tensorboard", "--results", str(res), "--set",
                   "pretrain_steps=30", "adapt_steps=24", "eval_episodes=1",
                   "episode_steps=20", "prefill=10", "train_ratio=16", "checkpoint_every=20",
                   "log_every=20"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    db = sqlite3.connect(str(res))
    status, phases = db.execute("SELECT status, phases FROM jobs").fetchone()
    db.close()
    assert status == "done"
    phases = json.loads(phases)
    assert [p["phase"] for p in phases] == ["pretrain", "adapt_b", "evaluate"]
    assert all(p["updates"] > 0 for p in phases[:2])
    assert "vr_loss" in phases[0]["train_mean"]
    assert all(np.isfinite(v) for p in phases[:2] for v in p["train_mean"].values())


def test_separable_imagination_carries_the_leapfrog_cache_exactly():
    from agents.dreamsac import integrators as I
    agent = tiny(ham_separable=True)
    d = agent.wm.dynamics
    g = torch.Generator().manual_seed(0)
    state = d.initial(4)
    state["z"] = torch.randn(4, 3, 16, generator=g)
    act = torch.rand(5, 4, 2, generator=g) * 2 - 1
    s = state
    with I.count_grad_evals() as c:
        for t in range(5):
            s = d.imagine_step(s, act[t])
    assert c.n == 6                       # one ∂V/∂q per step, plus one at the start
    qs, ps = I.rollout(d.ham.H, d.ham.g, state["z"][..., :8], state["z"][..., 8:], act,
                       method="leapfrog", dt=d.ham.dt)
    assert torch.allclose(s["z"][..., :8], qs[-1], atol=1e-5)
    assert torch.allclose(s["z"][..., 8:], ps[-1], atol=1e-5)


def test_trajectory_energy_reuses_the_integrator_and_matches_energy():
    """Imagination carries V and ∂V/∂q from the leapfrog steps; the |ΔH| reward built on
    them has the value and the gradient (to the trajectory) of a fresh pass of H_phi."""
    agent = tiny(ham_separable=True)
    wm, dyn = agent.wm, agent.wm.dynamics
    torch.manual_seed(0)
    start = dyn.initial(5)
    start = {**start, "z": torch.randn_like(start["z"]), "deter": torch.randn_like(start["deter"])}
    actor = agent.behavior.actor

    def policy(feat):
        dist = actor(feat)
        return dist.sample(agent.generator), dist.entropy()

    traj = wm.imagine(policy, start, 4)
    state = traj["state"]
    assert "potential" in state and "leapfrog" not in state     # stacked tensors only
    fast, slow = dyn.trajectory_energy(state), dyn.energy(state)
    assert torch.allclose(fast, slow, atol=1e-5)
    g_fast = torch.autograd.grad(fast.sum(), list(actor.parameters()), retain_graph=True)
    g_slow = torch.autograd.grad(slow.sum(), list(actor.parameters()))
    for a, b in zip(g_fast, g_slow):
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-4)
    assert any(float(a.abs().max()) > 0 for a in g_fast)


@pytest.mark.parametrize("separable", [True, False])
def test_imagined_states_have_the_true_gradient_with_respect_to_earlier_actions(separable):
    """The actor learns by backpropagating through imagined leapfrog steps: the gradient of
    a later Z with respect to the actions must be the rollout's true derivative (checked
    against central finite differences), with every path — a → p (force), p → q (∂H/∂p)
    and q → p (the force field ∂H/∂q) — not only the direct kick."""
    agent = tiny(ham_separable=separable)
    d = agent.wm.dynamics
    g = torch.Generator().manual_seed(0)
    start = d.initial(3)
    start["z"] = torch.randn(3, 3, 16, generator=g)
    acts = (torch.rand(4, 3, 2, generator=g) * 2 - 1).requires_grad_(True)
    weights = torch.randn(3, 3, 16, generator=g)
    direction = torch.randn(4, 3, 2, generator=g)

    def final(a):
        s = d.imagine_start(start)
        for t in range(a.shape[0]):
            s = d.imagine_step(s, a[t])
        return (s["z"] * weights).sum()

    # scale g_phi up from its 1e-3 initialisation, so the actions move the state measurably
    with torch.no_grad():
        d.ham.g.net[-1].weight.mul_(300.0)
    (grad,) = torch.autograd.grad(final(acts), acts)
    eps = 1e-2
    with torch.no_grad():
        fd = (final(acts + eps * direction) - final(acts - eps * direction)) / (2 * eps)
    analytic = (grad * direction).sum()
    assert abs(float(analytic - fd)) <= 2e-2 * abs(float(fd)) + 1e-4, (float(analytic), float(fd))
    # q at the end depends on the first action (through p), not only p
    s = d.imagine_start(start)
    for t in range(acts.shape[0]):
        s = d.imagine_step(s, acts[t])
    (gq,) = torch.autograd.grad(s["z"][..., :8].sum(), acts)
    assert float(gq[0].abs().max()) > 0


def test_a_chunk_starting_mid_episode_has_no_prior_at_its_first_step():
    """No previous Z is known there: both KL terms are 0 at that step (Φ(0, a) would train
    H_phi at Z = 0); an episode's real first step keeps the N(0, I) prior."""
    wm = tiny().wm
    data = batch(b=2, t=4)
    data["is_first"][1, 0] = False                     # row 1 starts mid-episode
    d = preprocess(data, torch.device("cpu"))
    post, prior, _ = wm.observe(d)
    kl = wm.dynamics.kl(post, prior).detach()
    assert float(kl[1, 0]) == 0.0
    assert float(kl[0, 0]) > 0.0 and bool((kl[:, 1:] > 0).all())
    assert torch.equal(prior["mean"][0, 0], torch.zeros_like(prior["mean"][0, 0]))
    assert torch.equal(prior["std"][0, 0], torch.ones_like(prior["std"][0, 0]))


# --- issue 15: fidelity to Algorithm 1 ------------------------------------------------------
def test_windowed_normaliser_follows_a_tenfold_change_of_scale():
    """2 000 batches at scale 1, then 200 at scale 10: the normalised reward's std is ≈ 1
    again (the all-time RunningMeanStd of the old code leaves it at 1.8, its mean 3.15)."""
    from agents.dreamsac.exploration import WindowedMeanStd
    from agents.explore.rnd import RunningMeanStd
    g = torch.Generator().manual_seed(0)
    win, allt = WindowedMeanStd(), RunningMeanStd(())
    before, after = [], []
    for i in range(2200):
        r = (1.0 if i < 2000 else 10.0) * torch.rand(256, generator=g)
        win.update(r)
        allt.update(r)
        if 1900 <= i < 2000:
            before.append(r / win.std.float())
        if i >= 2100:
            after.append(r / win.std.float())
    before, after = torch.cat(before), torch.cat(after)
    assert float(after.std()) == pytest.approx(1.0, abs=0.1)
    assert float(after.mean()) == pytest.approx(float(before.mean()), rel=0.1)
    stale = 10.0 * torch.rand(25600, generator=g) / allt.std.float()
    assert float(stale.mean()) > 3.0 and float(stale.std()) > 1.7   # the old normaliser


def test_dreamsac_rnd_uses_the_windowed_normaliser_the_baseline_keeps_its_own():
    from agents.dreamer.agent import DreamerV3RND
    from agents.dreamsac.exploration import WindowedMeanStd
    from agents.explore.rnd import RunningMeanStd
    for exploration in ("symmetry", "rnd"):
        s = tiny(exploration=exploration).streams[0]
        rnd = s.rnd if exploration == "symmetry" else s
        assert isinstance(rnd.rew_rms, WindowedMeanStd)
    base = DreamerV3RND(OBS, ACT, {"preset": "tiny"}, seed=0)
    assert type(base.streams[0].rew_rms) is RunningMeanStd


def _replay_ctx(agent, data):
    from agents.dreamer.rssm import detach_state
    from agents.dreamer.streams import ReplayContext
    with torch.no_grad():
        post, _, _ = agent.wm.observe(data)
    post = detach_state(post)
    return ReplayContext(image=data["image"], action=data["action"], is_first=data["is_first"],
                         post=post, feat=agent.wm.dynamics.feat(post),
                         dynamics=agent.wm.dynamics)


def test_intrinsic_reward_is_computed_on_real_transitions_and_learned_by_a_head():
    """Algorithm 1 lines 6-8 (the default): r_int on the replayed real transitions, |ΔH|
    between consecutive posteriors (none into an episode's first step), learned by a
    latent head; imagination reads the head and never evaluates |ΔH| on its rollout."""
    agent = tiny(exploration="symmetry_only")
    assert agent.cfg["intr_source"] == "real"
    stream = agent.streams[0]
    b = batch(b=2, t=8)
    b["is_first"][0, 4] = True                      # an episode boundary inside a chunk
    data = preprocess(b, "cpu")
    ctx = _replay_ctx(agent, data)
    with torch.no_grad():            # between the posterior means (version 9)
        energy = agent.wm.dynamics.energy({**ctx.post, "z": ctx.post["mean"]})
    dh = (energy[:, 1:] - energy[:, :-1]).abs()
    valid = ~data["is_first"][:, 1:]
    m = stream.update(ctx)
    want = (dh[valid] / stream.sym_rms.std.float()).mean()
    assert float(m["intr_reward_real"]) == pytest.approx(float(want), rel=1e-4)
    assert float(stream.sym_rms.mean) == pytest.approx(float(dh[valid].mean()), rel=1e-4)
    for group in stream.opt.param_groups:
        group["lr"] = 1e-2                          # a fast head for a short test
    losses = [float(stream.update(ctx)["intr_head_loss"]) for _ in range(30)]
    assert losses[-1] < 0.5 * losses[0]             # the head learns r_int

    class NoEnergy:                                  # imagination must not call H on the rollout
        def energy(self, state):
            raise AssertionError("|ΔH| evaluated on an imagined rollout")
        trajectory_energy = energy
    feat = ctx.feat[:, :3].transpose(0, 1).requires_grad_(True)        # [H+1, N, F]
    traj = type("T", (), {"feat": feat, "state": {}, "dynamics": NoEnergy()})
    r = stream.reward(traj)
    assert r.shape == (2, 2)
    r.sum().backward()
    assert feat.grad is not None and float(feat.grad.abs().sum()) > 0   # differentiable
    # the named option keeps |ΔH| along the imagined rollout
    old = tiny(exploration="symmetry_only", intr_source="imagined").streams[0]
    with pytest.raises(AssertionError, match="imagined rollout"):
        old.reward(traj)
    with pytest.raises(ValueError, match="intr_source"):
        tiny(intr_source="stored")


def test_real_intrinsic_reward_mixes_rnd_and_dH_by_w_and_trains():
    agent = tiny()
    agent.begin_phase(PRETRAIN, env_id="OOD/AcrobotSwingup-Train-v0", total_steps=1000)
    agent.env_steps = 50                              # w = 0.5 (T_anneal 100)
    m = agent.train(batch(reward=False))
    assert m["anneal_w"] == 0.5 and "rnd_pred_loss" in m and "intr_head_loss" in m
    share = float(m["intr_rnd_share"])
    assert 0.0 < share < 1.0
    assert float(m["intr_rnd_term"]) / (float(m["intr_rnd_term"]) + float(m["intr_sym_term"])) \
        == pytest.approx(share, rel=1e-5)


def test_smoothness_penalty_does_not_push_the_policy_std_to_its_floor():
    """The penalty alone, minimised on imagined-like trajectories: on the policy mean it
    leaves σ where it is; on sampled actions (the old code) it drove σ to min_std."""
    from agents.dreamer.streams import Imagined
    agent = tiny(lambda_s=1.0)
    actor = agent.behavior.actor
    g = torch.Generator().manual_seed(0)
    feat = torch.randn(16, 64, agent.wm.dynamics.feat_dim, generator=g)
    opt = torch.optim.Adam(actor.parameters(), 1e-2)
    std0 = float(actor(feat).std.mean().detach())
    for _ in range(150):
        dist = actor(feat)
        traj = Imagined(state={}, feat=feat, action=dist.sample(g), dynamics=None)
        loss = agent.actor_regularizer(traj)
        opt.zero_grad()
        loss.backward()
        opt.step()
    std1 = float(actor(feat).std.mean().detach())
    floor = agent.cfg["actor_min_std"]
    assert std1 == pytest.approx(std0, rel=0.05) and std1 > floor + 0.5 * (std0 - floor)
    # at initialisation its gradient on the std head's output is exactly 0
    raw = actor.net(feat)
    raw.retain_grad()
    mean, r = raw.chunk(2, -1)
    std = (actor.max_std - actor.min_std) * torch.sigmoid(r + 2.0) + actor.min_std
    from agents.dreamsac.behavior import TanhNormal
    d = TanhNormal(mean, std)
    d.sample(g)
    smoothness_penalty(d.mode()[:-1], 1.0).backward()
    assert float(raw.grad[..., agent.action_dim:].abs().max()) == 0.0


def test_savi_predictor_is_a_transformer_over_slots():
    """SAVi's predictor: a slot's prediction depends on the other slots (a per-slot MLP,
    the old code, cannot), and it is permutation-equivariant."""
    dyn = tiny().wm.dynamics
    g = torch.Generator().manual_seed(0)
    slots = torch.randn(2, dyn.n, dyn.slot_dim, generator=g)
    out = dyn.predictor(slots)
    moved = slots.clone()
    moved[:, 1] += 1.0
    assert float((dyn.predictor(moved)[:, 0] - out[:, 0]).abs().max()) > 1e-3
    perm = torch.tensor([2, 0, 1])
    assert torch.allclose(dyn.predictor(slots[:, perm]), out[:, perm], atol=1e-5)
    # frozen with q_phi (Opt A / B): the predictor's parameters are posterior parameters
    post = {id(p) for p in dyn.posterior_parameters()}
    assert all(id(p) in post for p in dyn.predictor.parameters())


# --- speed work (issue 16): the update computes what it computed before ------------------
# recorded from the unchanged code (branch sac-speed at ab3b197), tiny preset, seed 0:
# two updates per case (the second sees the first's optimiser step), then the sum of
# every world-model and behaviour parameter
_RECORDED_UPDATES = {
    'pretrain': {
        "metrics": [
            {
                'image_loss': 3392.76685, 'cont_loss': 0.608029008, 'dyn_loss': 24.0017319,
                'rep_loss': 24.0017319, 'kl': 24.0017319, 'vr_loss': 1.94372082,
                'model_loss': 3409.71948, 'model_grad_norm': 7413.44287, 'anneal_w': 0.5,
                'rnd_pred_loss': 0.0162777882, 'rnd_reward_std': 0.0107621209,
                'intr_rnd_term': 0.761895657, 'intr_sym_term': 0.954621673,
                'intr_rnd_share': 0.443861336, 'intr_sym_std': 0.0810851893,
                'intr_head_loss': 5.5412631, 'intr_reward_real': 1.71651721,
                'intr_reward': 1.8317518e-05, 'actor_reg': 3.03824254e-06,
                'intr_critic_loss': 11.0825262, 'intr_return': 8.08192344e-05,
                'actor_grad_norm': 0.00023403934, 'intr_critic_grad_norm': 1.80722225,
                'actor_loss': -0.000303188077, 'critic_loss': 11.0825262,
                'actor_entropy': 1.1720401, 'intr_scale': 1,
            },
            {
                'image_loss': 3389.96533, 'cont_loss': 0.704832673, 'dyn_loss': 23.2491589,
                'rep_loss': 23.2491589, 'kl': 23.2491589, 'vr_loss': 1.94852483,
                'model_loss': 3406.56836, 'model_grad_norm': 7409.76025, 'anneal_w': 0.5,
                'rnd_pred_loss': 0.0199967716, 'rnd_reward_std': 0.0106640446,
                'intr_rnd_term': 0.908101857, 'intr_sym_term': 0.887845874,
                'intr_rnd_share': 0.505639315, 'intr_sym_std': 0.101960981,
                'intr_head_loss': 5.54064274, 'intr_reward_real': 1.79594779,
                'intr_reward': 4.05057363e-05, 'actor_reg': 3.38642212e-06,
                'intr_critic_loss': 11.0822458, 'intr_return': 0.000172334519,
                'actor_grad_norm': 0.00031301158, 'intr_critic_grad_norm': 1.51509941,
                'actor_loss': -0.000339762511, 'critic_loss': 11.0822458,
                'actor_entropy': 1.29294002, 'intr_scale': 1,
            },
        ],
        "param_sum": 320.69477692945827,
    },
    'pretrain_separable': {
        "metrics": [
            {
                'image_loss': 2827.64868, 'cont_loss': 0.771838367, 'dyn_loss': 24.2203846,
                'rep_loss': 24.2203846, 'kl': 24.2203846, 'vr_loss': 1.94372082,
                'model_loss': 2844.89673, 'model_grad_norm': 6779.20947, 'anneal_w': 0.5,
                'rnd_pred_loss': 0.0111242644, 'rnd_reward_std': 0.00673347251,
                'intr_rnd_term': 0.889846146, 'intr_sym_term': 0.792301476,
                'intr_rnd_share': 0.528994083, 'intr_sym_std': 4.35894486,
                'intr_head_loss': 5.5412631, 'intr_reward_real': 1.68214774,
                'intr_reward': 2.13528983e-05, 'actor_reg': 7.25420523e-06,
                'intr_critic_loss': 11.0825272, 'intr_return': 6.83867183e-05,
                'actor_grad_norm': 0.000126055878, 'intr_critic_grad_norm': 1.19017673,
                'actor_loss': -0.000208547412, 'critic_loss': 11.0825272,
                'actor_entropy': 1.3099246, 'intr_scale': 1,
            },
            {
                'image_loss': 2824.80347, 'cont_loss': 0.674370289, 'dyn_loss': 23.2179966,
                'rep_loss': 23.2179966, 'kl': 23.2179966, 'vr_loss': 1.94851255,
                'model_loss': 2841.35693, 'model_grad_norm': 6774.4707, 'anneal_w': 0.5,
                'rnd_pred_loss': 0.0129301939, 'rnd_reward_std': 0.00835031954,
                'intr_rnd_term': 0.810762763, 'intr_sym_term': 0.569636464,
                'intr_rnd_share': 0.587339342, 'intr_sym_std': 4.0198822,
                'intr_head_loss': 5.54071283, 'intr_reward_real': 1.38039935,
                'intr_reward': 3.70163652e-05, 'actor_reg': 1.06157195e-05,
                'intr_critic_loss': 11.0823727, 'intr_return': 0.000143678437,
                'actor_grad_norm': 0.000215367705, 'intr_critic_grad_norm': 1.45716131,
                'actor_loss': -0.000366259366, 'critic_loss': 11.0823727,
                'actor_entropy': 1.40387547, 'intr_scale': 1,
            },
        ],
        "param_sum": 330.95233872531645,
    },
    'scratch': {
        "metrics": [
            {
                'image_loss': 3392.76685, 'cont_loss': 0.608029008, 'dyn_loss': 24.0017319,
                'rep_loss': 24.0017319, 'kl': 24.0017319, 'reward_loss': 5.54126358,
                'vr_loss': 1.94372082, 'model_loss': 3415.2605,
                'model_grad_norm': 7413.44287, 'extr_reward': 4.96171288e-06,
                'actor_reg': 3.03824254e-06, 'extr_critic_loss': 11.0825262,
                'extr_return': 2.11737297e-05, 'actor_grad_norm': 0.000233512183,
                'extr_critic_grad_norm': 1.71432436, 'actor_loss': -0.000248558528,
                'critic_loss': 11.0825262, 'actor_entropy': 1.1720401, 'extr_scale': 1,
            },
            {
                'image_loss': 3389.96533, 'cont_loss': 0.704832673, 'dyn_loss': 23.2491589,
                'rep_loss': 23.2491589, 'kl': 23.2491589, 'reward_loss': 5.54068565,
                'vr_loss': 1.94852483, 'model_loss': 3412.10913,
                'model_grad_norm': 7409.76074, 'extr_reward': 5.19077912e-06,
                'actor_reg': 3.38642235e-06, 'extr_critic_loss': 11.0821133,
                'extr_return': 2.41681282e-05, 'actor_grad_norm': 0.000312173943,
                'extr_critic_grad_norm': 1.50329113, 'actor_loss': -0.000218015368,
                'critic_loss': 11.0821133, 'actor_entropy': 1.29293978, 'extr_scale': 1,
            },
        ],
        "param_sum": 320.3201619816871,
    },
    'pretrain_chunked_sep': {
        "metrics": [
            {
                'image_loss': 2827.64868, 'cont_loss': 0.771838367, 'dyn_loss': 24.2203846,
                'rep_loss': 24.2203846, 'kl': 24.2203846, 'vr_loss': 1.94372082,
                'model_loss': 2844.89673, 'model_grad_norm': 6779.20947, 'anneal_w': 0.5,
                'rnd_pred_loss': 0.0111242644, 'rnd_reward_std': 0.00673347251,
                'intr_rnd_term': 0.889846146, 'intr_sym_term': 0.792301476,
                'intr_rnd_share': 0.528994083, 'intr_sym_std': 4.35894486,
                'intr_head_loss': 5.5412631, 'intr_reward_real': 1.68214774,
                'intr_reward': 2.13528983e-05, 'intr_critic_loss': 11.0825272,
                'intr_return': 6.83867183e-05, 'actor_reg': 7.25420432e-06,
                'actor_grad_norm': 0.000126055878, 'intr_critic_grad_norm': 1.19017673,
                'actor_loss': -0.000208547397, 'critic_loss': 11.0825272,
                'actor_entropy': 1.3099246, 'intr_scale': 1,
            },
            {
                'image_loss': 2824.80347, 'cont_loss': 0.674370289, 'dyn_loss': 23.2179966,
                'rep_loss': 23.2179966, 'kl': 23.2179966, 'vr_loss': 1.94851255,
                'model_loss': 2841.35693, 'model_grad_norm': 6774.4707, 'anneal_w': 0.5,
                'rnd_pred_loss': 0.0129301939, 'rnd_reward_std': 0.00835031954,
                'intr_rnd_term': 0.810762763, 'intr_sym_term': 0.569636464,
                'intr_rnd_share': 0.587339342, 'intr_sym_std': 4.0198822,
                'intr_head_loss': 5.54071283, 'intr_reward_real': 1.38039935,
                'intr_reward': 3.70163652e-05, 'intr_critic_loss': 11.0823727,
                'intr_return': 0.000143678437, 'actor_reg': 1.06157204e-05,
                'actor_grad_norm': 0.000215367691, 'intr_critic_grad_norm': 1.45716131,
                'actor_loss': -0.000366259337, 'critic_loss': 11.0823727,
                'actor_entropy': 1.40387547, 'intr_scale': 1,
            },
        ],
        "param_sum": 330.9523387176345,
    },
}

# recorded before version 6 bounded the posterior mean, version 7 detached Z_{t−1} in
# L_dyn, version 8 bounded the stds, version 9 flowed the posterior mean and version 12
# raised the actor's entropy weight: these cases keep the settings they were recorded with
_UNBOUNDED = {"post_bound": None, "dyn_to_encoder": 1.0, "max_std": None,
              "prior_from_mean": False, "actent": 3e-4}
_UPDATE_CASES = {
    "pretrain": (_UNBOUNDED, PRETRAIN),
    "pretrain_separable": ({**_UNBOUNDED, "ham_separable": True}, PRETRAIN),
    "scratch": (_UNBOUNDED, SCRATCH),
    "pretrain_chunked_sep": ({**_UNBOUNDED, "ham_separable": True, "imag_chunk": 8,
                              "imag_starts": 24}, PRETRAIN),
}


@pytest.mark.parametrize("case", list(_UPDATE_CASES))
def test_fixed_seed_updates_give_the_recorded_losses(case):
    """Issue 16 made the update cheaper without changing what it computes: two seeded
    updates reproduce the metrics recorded from the code before that work (float
    tolerance: kernels may sum in another order, and another CPU rounds differently —
    the means of the near-zero rewards and returns of a fresh head differed by up to
    3e-8 on an AVX512 EPYC). Covers the tiny preset's general H
    (Euler training, explicit leapfrog imagination), the small preset's separable H
    (the carried leapfrog cache), the extrinsic phase and imagination in chunks."""
    kw, phase = _UPDATE_CASES[case]
    torch.manual_seed(0)
    agent = tiny(seed=0, **kw)
    agent.begin_phase(phase)
    if phase == PRETRAIN:
        agent.t_anneal, agent.env_steps = 100, 50         # w = 0.5: RND and |ΔH| both
    want = _RECORDED_UPDATES[case]
    for i, expected in enumerate(want["metrics"]):
        got = agent.train(batch(seed=i, reward=phase != PRETRAIN))
        assert set(got) == set(expected), (i, set(got) ^ set(expected))
        for k, v in expected.items():
            assert got[k] == pytest.approx(v, rel=1e-4, abs=1e-7), (i, k, got[k], v)
    with torch.no_grad():
        total = sum(float(p.double().sum()) for p in
                    list(agent.wm.parameters()) + list(agent.behavior.parameters()))
    assert total == pytest.approx(want["param_sum"], rel=1e-6)
