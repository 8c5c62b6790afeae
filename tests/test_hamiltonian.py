"""Hamiltonian core (issue 5): integrators against known answers, and the invariant H_phi / g_phi.

Fast and seeded. The analytic systems run through the same integrator functions as the
learned model.
"""
import math
import warnings

import pytest
import torch

from agents.dreamsac.hamiltonian import (HamiltonianDynamics, InputMatrixNet, InvariantHamiltonian,
                                         SeparableHamiltonian, rigid_transform)
from agents.dreamsac.integrators import (Separable, count_grad_evals, energy_std, euler_step,
                                         get_integrator, leapfrog_step, rollout,
                                         separable_leapfrog_step, symplectic_euler_step)

STEPS = (euler_step, symplectic_euler_step, leapfrog_step)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    torch.set_num_threads(1)


def random_rotation(gen=None) -> torch.Tensor:
    Q, _ = torch.linalg.qr(torch.randn(3, 3, generator=gen))
    return Q * torch.sign(torch.det(Q))      # det = +1: a proper rotation


def random_slots(batch=4, n=6, d=64):
    return torch.randn(batch, n, d), torch.randn(batch, n, d)


# ------------------------------------------------------------------ 1. long-horizon energy

W = 0.5  # oscillator frequency: Euler's growth (1 + ω²Δt²)^10000 = e^25 stays finite in fp32


def oscillator_and_pendulum(q, p):
    """Two decoupled systems in one state: [harmonic oscillator (ω = 0.5), pendulum (g/l = 1)]."""
    return (0.5 * p.pow(2).sum(-1) + 0.5 * W**2 * q[..., 0] ** 2 - torch.cos(q[..., 1]))


def energies(qs, ps):
    e_ho = 0.5 * ps[..., 0] ** 2 + 0.5 * W**2 * qs[..., 0] ** 2
    e_pd = 0.5 * ps[..., 1] ** 2 - torch.cos(qs[..., 1])
    return e_ho, e_pd


def test_energy_bounded_for_leapfrog_and_drifting_for_euler():
    dt, n = 0.1, 10_000
    q0, p0 = torch.tensor([[1.0, 1.0]]), torch.zeros(1, 2)
    out = {m: rollout(oscillator_and_pendulum, None, q0, p0, steps=n, method=m, dt=dt)
           for m in ("leapfrog", "euler")}
    (ho_lf, pd_lf), (ho_eu, pd_eu) = energies(*out["leapfrog"]), energies(*out["euler"])
    e_ho0, e_pd0 = ho_lf[0].item(), pd_lf[0].item()
    pd_scale = e_pd0 + 1.0                           # pendulum energy above its minimum

    # Known answer, leapfrog on the oscillator: it conserves the modified energy
    # p²/2 + ω²q²(1 - ω²Δt²/4)/2 exactly, so the true energy error is bounded by ω²Δt²/4.
    q_lf, p_lf = out["leapfrog"]
    modified = 0.5 * p_lf[..., 0] ** 2 + 0.5 * W**2 * (1 - W**2 * dt**2 / 4) * q_lf[..., 0] ** 2
    assert (modified - modified[0]).abs().max() / e_ho0 < 1e-4
    lf_ho_err = ((ho_lf - e_ho0).abs() / e_ho0)
    assert lf_ho_err.max() <= W**2 * dt**2 / 4 * 1.05
    # Pendulum: bounded, and not growing (last 2000 steps no worse than the first 2000).
    lf_pd_err = (pd_lf - e_pd0).abs() / pd_scale
    assert lf_pd_err.max() < 1e-2
    assert lf_pd_err[-2000:].max() <= 1.2 * lf_pd_err[:2000].max()

    # Known answer, Euler on the oscillator: energy × (1 + ω²Δt²) per step.
    expected = e_ho0 * (1 + W**2 * dt**2) ** torch.arange(n + 1, dtype=torch.float64)
    assert torch.allclose(ho_eu[:, 0].double(), expected, rtol=1e-2)
    eu_ho_err = (ho_eu[-1] - e_ho0).abs().item() / e_ho0
    eu_pd_err = (pd_eu[-1] - e_pd0).abs().item() / pd_scale
    ratio_ho = eu_ho_err / lf_ho_err.max().item()
    ratio_pd = eu_pd_err / lf_pd_err.max().item()
    print(f"\n10k steps, dt={dt}: relative energy error Euler / leapfrog: "
          f"oscillator {eu_ho_err:.3g} / {lf_ho_err.max().item():.3g} = {ratio_ho:.3g}x, "
          f"pendulum {eu_pd_err:.3g} / {lf_pd_err.max().item():.3g} = {ratio_pd:.3g}x")
    assert ratio_ho > 1e6 and ratio_pd > 100


# ------------------------------------------------------------------ 2. symplecticity

def step_map(step, H, shape, dt):
    n = math.prod(shape)

    def f(z):
        q1, p1 = step(H, None, z[:n].view(shape), z[n:].view(shape), None, dt, create_graph=True)
        return torch.cat([q1.reshape(-1), p1.reshape(-1)])
    return f


def symplectic_defect(step, H, shape, dt, z=None):
    n = math.prod(shape)
    z = torch.randn(2 * n) if z is None else z
    J = torch.autograd.functional.jacobian(step_map(step, H, shape, dt), z)
    I = torch.eye(n)
    Om = torch.zeros(2 * n, 2 * n)
    Om[:n, n:], Om[n:, :n] = I, -I
    return (J.T @ Om @ J - Om).abs().max().item()


MINV = torch.tensor([[1.0, 0.3], [0.3, 0.6]])
analytic_separable = Separable(
    kinetic=lambda p: 0.5 * torch.einsum("...i,ij,...j->...", p, MINV, p),
    potential=lambda q: (-torch.cos(q[..., 0]) - 2 * torch.cos(q[..., 1])
                         + 0.5 * (q[..., 0] - q[..., 1]) ** 2 + 0.25 * q[..., 0] ** 4))


def nonseparable(q, p):  # a position-dependent mass, like a pendulum arm of varying length
    return (0.5 * (1 + q.pow(2).sum(-1)) * p.pow(2).sum(-1) + 0.5 * q.pow(2).sum(-1))


def test_leapfrog_step_of_separable_H_is_symplectic():
    z = torch.tensor([0.7, -0.4, 1.1, 0.5])
    lf = symplectic_defect(leapfrog_step, analytic_separable, (1, 2), 0.1, z)
    se = symplectic_defect(symplectic_euler_step, analytic_separable, (1, 2), 0.1, z)
    eu = symplectic_defect(euler_step, analytic_separable, (1, 2), 0.1, z)
    # and a general H through the paper's explicit scheme: not symplectic (so the check can fail)
    lf_general = symplectic_defect(leapfrog_step, nonseparable, (1, 2), 0.1, z)
    print(f"\n|JᵀΩJ - Ω|max: leapfrog {lf:.2e}, symplectic Euler {se:.2e}, Euler {eu:.2e}, "
          f"leapfrog on non-separable H {lf_general:.2e}")
    assert lf < 1e-5 and se < 1e-5
    assert eu > 1e-3 and lf_general > 1e-4


def test_leapfrog_step_of_learned_separable_H_is_symplectic():
    H = SeparableHamiltonian(slot_dim=8)
    with torch.no_grad():                      # a rough V: curvature well away from zero
        for prm in H.V.parameters():
            prm.mul_(2.0)
    lf = symplectic_defect(leapfrog_step, H, (1, 3, 8), 0.1)
    eu = symplectic_defect(euler_step, H, (1, 3, 8), 0.1)
    assert lf < 1e-5 and eu > 1e-3, (lf, eu)


# ------------------------------------------------------------------ 3. work-energy identity

def g_matrix(q):  # state-dependent input matrix: q.shape + (A = 2,)
    c, s = torch.cos(q[..., 0]), torch.sin(q[..., 1])
    row0 = torch.stack([1 + 0.5 * c, 0.2 * s], -1)
    row1 = torch.stack([0.3 * s, 1 - 0.4 * c], -1)
    return torch.stack([row0, row1], -2)


@pytest.mark.parametrize("step", STEPS, ids=lambda s: s.__name__)
def test_work_energy_identity(step):
    """Eq. 10: ΔH = q̇ᵀ g(q) a Δt + O(Δt²). The residual shrinks 4x when Δt halves."""
    q = torch.tensor([[0.6, -0.3], [-1.0, 0.8], [0.2, 0.4]])
    p = torch.tensor([[0.5, 0.9], [-0.2, 0.3], [1.1, -0.7]])
    a = torch.tensor([[0.7, -0.4], [1.0, 0.5], [-0.6, 0.9]])
    qdot = 0.5 * (1 + q.pow(2).sum(-1, keepdim=True)) * 2 * p        # ∂H/∂p
    power = (qdot.unsqueeze(-1) * g_matrix(q) * a.unsqueeze(-2)).sum((-1, -2))
    residuals = []
    for dt in (0.04, 0.02, 0.01, 0.005):
        q1, p1 = step(nonseparable, g_matrix, q, p, a, dt)
        dH = nonseparable(q1, p1) - nonseparable(q, p)
        residuals.append((dH - power * dt).abs().max().item())
    assert ((dH - power * dt).abs() < 0.25 * (power * dt).abs()).all()  # work dominates ΔH
    ratios = [r0 / r1 for r0, r1 in zip(residuals, residuals[1:])]
    assert all(3.0 < r < 5.5 for r in ratios), (residuals, ratios)


# ------------------------------------------------------------------ 4. invariance of H_phi

def check_invariance(H, q, p, tol=1e-5):
    h = H(q, p)
    scale = h.abs().clamp(min=1.0)
    for _ in range(3):
        R, t = random_rotation(), 3.0 * torch.randn(3)
        h2 = H(*rigid_transform(q, p, R, t))
        assert ((h2 - h).abs() / scale).max() < tol
    perm = torch.randperm(q.shape[-2])
    assert ((H(q[..., perm, :], p[..., perm, :]) - h).abs() / scale).max() < tol


def nonrigid_changes(H, q, p):
    """|ΔH| under changes that are not one rigid motion of all slots."""
    h = H(q, p)
    scale = torch.ones(q.shape[-1])
    scale[:3] = 1.3
    q_scaled = q * scale                                   # stretch all positions
    q_one, p_one = rigid_transform(q[..., :1, :], p[..., :1, :], random_rotation(), torch.randn(3))
    q_one = torch.cat([q_one, q[..., 1:, :]], -2)           # move one slot only
    p_one = torch.cat([p_one, p[..., 1:, :]], -2)
    return {"scaled": (H(q_scaled, p) - h).abs().max().item(),
            "one_slot": (H(q_one, p_one) - h).abs().max().item()}


@pytest.mark.parametrize("cls", [InvariantHamiltonian, SeparableHamiltonian])
def test_H_phi_se3_invariant_at_init_and_after_training(cls):
    H = cls()
    q, p = random_slots()
    check_invariance(H, q, p)
    changes = nonrigid_changes(H, q, p)
    assert min(changes.values()) > 1e-4, changes

    # Train towards a target that is NOT invariant (it reads slot 0's x coordinate):
    # the weights move, the invariance must not.
    before = [prm.detach().clone() for prm in H.parameters()]
    opt = torch.optim.Adam(H.parameters(), lr=1e-3)
    for _ in range(15):
        qb, pb = random_slots(batch=8)
        loss = (H(qb, pb) - qb[:, 0, 0] - pb[:, 1, 1]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    moved = max((a - b).abs().max().item() for a, b in zip(H.parameters(), before))
    assert moved > 5e-3
    check_invariance(H, q, p)
    changes = nonrigid_changes(H, q, p)
    assert min(changes.values()) > 1e-4, changes


def test_general_H_phi_is_not_reflection_invariant():
    """SE(3), not O(3): the triple product r·(v_i × v_j) flips sign under a reflection."""
    H = InvariantHamiltonian()
    q, p = random_slots()
    h_ref = H(*rigid_transform(q, p, -torch.eye(3), torch.zeros(3)))
    assert (h_ref - H(q, p)).abs().max() > 1e-4


def test_noether_momentum_conservation_in_leapfrog():
    """Translation invariance ⇒ Σ_i ∂H/∂x^i = 0 ⇒ total linear momentum is conserved exactly,
    and (separable, isotropic T) rotation invariance ⇒ leapfrog conserves angular momentum;
    Euler does not."""
    q, p = random_slots(batch=2)
    for H in (InvariantHamiltonian(), SeparableHamiltonian()):
        q1, p1 = leapfrog_step(H, None, q, p)
        assert (p1[..., :3].sum(-2) - p[..., :3].sum(-2)).abs().max() < 1e-4
    H = SeparableHamiltonian()
    with torch.no_grad():
        for prm in H.V.parameters():
            prm.mul_(2.0)

    def ang(qq, pp):
        return torch.linalg.cross(qq[..., :3], pp[..., :3], dim=-1).sum(-2)
    L0 = ang(q, p)
    dl_lf = (ang(*leapfrog_step(H, None, q, p)) - L0).abs().max().item()
    dl_eu = (ang(*euler_step(H, None, q, p)) - L0).abs().max().item()
    assert dl_lf < 1e-4 and dl_eu > 10 * dl_lf, (dl_lf, dl_eu)


# ------------------------------------------------------------------ 5. g_phi

def test_g_phi_shape_and_small_initial_output():
    g = InputMatrixNet(slot_dim=64, action_dim=3)
    last = g.net[-1]
    assert 0.8e-3 < last.weight.std().item() < 1.2e-3 and last.bias.abs().max() == 0
    assert sum(isinstance(m, torch.nn.Linear) for m in g.net) == 3
    q, _ = random_slots()
    G = g(q)
    assert G.shape == (4, 6, 64, 3)
    rms = G.pow(2).mean().sqrt().item()
    # 1e-3 weights on 128 ELU features of O(1): the output is ~1e-2, against ~0.3 for the
    # default initialisation of the same layer.
    default = torch.nn.Linear(128, 64 * 3)
    hidden = g.net[:-1](q)
    rms_default = default(hidden).pow(2).mean().sqrt().item()
    assert 1e-4 < rms < 3e-2 and rms < rms_default / 10, (rms, rms_default)


# ------------------------------------------------------------------ autograd modes, dtype, cache

@pytest.mark.parametrize("name", ["euler", "symplectic_euler", "leapfrog"])
@pytest.mark.parametrize("separable", [False, True])
def test_steps_under_no_grad_and_with_second_derivatives(name, separable):
    dyn = HamiltonianDynamics(action_dim=2, separable=separable, layers=2)
    q, p = random_slots(batch=2)
    a = torch.randn(2, 2)
    with torch.no_grad():
        q1, p1 = dyn.step(q, p, a, integrator=name)
    assert q1.grad_fn is None and p1.grad_fn is None and q1.shape == q.shape
    assert torch.isfinite(q1).all() and torch.isfinite(p1).all()

    # Training: a loss on the next state reaches H's parameters through ∂H (second derivative).
    q1, p1 = dyn.step(q, p, a, integrator=name, create_graph=True)
    (q1.pow(2).sum() + p1.pow(2).sum()).backward()
    grads = [prm.grad for prm in dyn.H.parameters() if prm.grad is not None]
    assert grads and sum(g_.abs().sum() for g_ in grads) > 0
    assert dyn.g.net[-1].weight.grad.abs().sum() > 0

    # Imagination (create_graph=False): same numbers, ∂H detached, the force path still live.
    dyn.zero_grad()
    q2, p2 = dyn.step(q, p, a, integrator=name, create_graph=False)
    assert torch.allclose(q1, q2, atol=1e-6) and torch.allclose(p1, p2, atol=1e-6)
    p2.sum().backward()
    assert all(prm.grad is None for prm in dyn.H.V.parameters()) if separable else \
        all(prm.grad is None for prm in dyn.H.parameters())
    assert dyn.g.net[-1].weight.grad.abs().sum() > 0


def test_fp32_always():
    dyn = HamiltonianDynamics(action_dim=1, layers=1)
    q, p = random_slots(batch=2)
    a = torch.randn(2, 1)
    q1, p1 = dyn.step(q.double(), p.double(), a.double(), integrator="leapfrog", create_graph=False)
    assert q1.dtype == p1.dtype == torch.float32
    with torch.autocast("cpu", dtype=torch.bfloat16):
        q2, p2 = dyn.step(q, p, a, integrator="leapfrog", create_graph=False)
        h = dyn.energy(q, p)
    assert q2.dtype == torch.float32 and h.dtype == torch.float32
    assert torch.allclose(q1, q2, atol=1e-6) and torch.allclose(p1, p2, atol=1e-6)


def test_separable_leapfrog_reuses_the_last_gradient():
    H = SeparableHamiltonian(layers=2)
    g = InputMatrixNet(64, 2)
    q, p = random_slots(batch=2)
    acts = torch.randn(5, 2, 2)
    with count_grad_evals() as c:
        qs, ps = rollout(H, g, q, p, acts, method="leapfrog")
    assert c.n == 5 + 1                                   # one ∂V/∂q per step, plus the first
    qq, pp = q, p
    with count_grad_evals() as c2:
        for t in range(5):
            qq, pp = leapfrog_step(H, g, qq, pp, acts[t])
    assert c2.n == 2 * 5
    assert torch.allclose(qs[-1], qq, atol=1e-5) and torch.allclose(ps[-1], pp, atol=1e-5)
    q1, p1, cache = separable_leapfrog_step(H, g, q, p, acts[0])
    assert torch.allclose(cache.dVdq,
                          torch.autograd.grad(H.potential(q1.requires_grad_()).sum(), q1)[0])
    assert torch.allclose(cache.G, g(q1))

    Hg = InvariantHamiltonian(layers=2)
    for name, per_step in (("leapfrog", 3), ("euler", 1), ("symplectic_euler", 2)):
        with count_grad_evals() as c3:
            rollout(Hg, g, q, p, acts, method=name)
        assert c3.n == 5 * per_step, name


def test_dynamics_module_api():
    dyn = HamiltonianDynamics(action_dim=3, layers=1, integrator="leapfrog")
    q, p = random_slots(batch=2)
    with torch.no_grad():
        qs, ps = dyn.rollout(q, p, torch.zeros(4, 2, 3))
        assert qs.shape == (5, 2, 6, 64) and ps.shape == (5, 2, 6, 64)
        assert energy_std(dyn.energy, qs, ps).shape == (2,)
        assert dyn.energy(q, p).shape == (2,)
        assert dyn.g(q).shape == (2, 6, 64, 3)
    with pytest.raises(ValueError):
        get_integrator("rk4")
    with pytest.raises(ValueError):
        HamiltonianDynamics(action_dim=1, integrator="midpoint")


# ------------------------------------------------------------------ V's derivative as a first-order graph

def _derivatives(H, q, w, params):
    """V, ∂V/∂q — from ``potential_and_grad`` where H has it, else from the integrators'
    create_graph path — and the gradients of a loss on both with respect to q and V's
    parameters (the second derivatives imagination needs)."""
    from agents.dreamsac.integrators import _dH_dq_and_value
    q = q.clone().requires_grad_(True)
    if hasattr(H, "potential_and_grad"):
        v, d = H.potential_and_grad(q)
    else:
        d, v = _dH_dq_and_value(H, q, None, True)
    grads = torch.autograd.grad((d * w).sum() + v.sum(), [q] + params)
    return [v, d, *grads]


def _plain(H):
    """The same H without potential_and_grad: autograd's double-backward path."""
    return Separable(H.kinetic, H.potential, H.kinetic_grad)


@pytest.mark.parametrize("lead", [(5,), (2, 3)])
def test_potential_and_grad_matches_autograds_double_backward(lead):
    H = SeparableHamiltonian(layers=2, width=32)
    q, _ = random_slots(batch=math.prod(lead))
    q = q.reshape(*lead, 6, 64)
    w = torch.randn_like(q)
    params = list(H.V.parameters())
    got, want = _derivatives(H, q, w, params), _derivatives(_plain(H), q, w, params)
    # the integrators take the first-order path where it is compiled, and only there
    from agents.dreamsac.integrators import _dH_dq_and_value
    calls = []
    real = H.potential_and_grad
    H.potential_and_grad = lambda x: calls.append(x) or real(x)
    _dH_dq_and_value(H, q, None, True)
    H.compile_potential = True
    _dH_dq_and_value(H, q, None, True)
    _dH_dq_and_value(H, q, None, False)                  # no graph wanted: plain autograd
    assert len(calls) == 1
    assert got[0].shape == lead and got[1].shape == q.shape
    for a, b in zip(got, want):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6), float((a - b).abs().max())
    assert float(got[2].abs().sum()) > 0 and float(got[3].abs().sum()) > 0


def test_compiled_potential_matches_eager(monkeypatch):
    """compile_potential: the graph torch.compile captures (dynamo and AOTAutograd; the
    ``aot_eager`` backend here, so the test does not wait for C++ kernels) gives the
    eager values and second derivatives."""
    from agents.dreamsac import hamiltonian
    real = torch.compile
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: real(fn, backend="aot_eager", **kw))
    # a job's first V is the compiled one: the slot-pair index cache is built there too
    monkeypatch.setattr(hamiltonian, "_PAIRS", {})
    monkeypatch.setattr(hamiltonian, "_COMPILED", {})
    eager = SeparableHamiltonian(layers=1, width=16, n_rbf=4)
    compiled = SeparableHamiltonian(layers=1, width=16, n_rbf=4, compile=True)
    compiled.load_state_dict(eager.state_dict())
    q, _ = random_slots(batch=4)
    w = torch.randn_like(q)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = _derivatives(compiled, q, w, list(compiled.V.parameters()))
    fallbacks = [str(c.message) for c in caught if "running it eager" in str(c.message)]
    assert not fallbacks, fallbacks               # compiled, not the eager fallback
    want = _derivatives(eager, q, w, list(eager.V.parameters()))
    for a, b in zip(got, want):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6), float((a - b).abs().max())


def test_the_compiled_potential_leaves_torchs_settings_alone(monkeypatch, donated_buffers_on):
    """Building and running the compiled derivative changes no process-wide torch setting
    (version 10 turned donated buffers off for the whole process so that the actor's
    backward could keep its graph; the backbone now runs the critic's backward first)."""
    import torch._functorch.config as functorch_config
    from agents.dreamsac import hamiltonian
    real = torch.compile
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: real(fn, backend="aot_eager", **kw))
    monkeypatch.setattr(hamiltonian, "_COMPILED", {})
    torch._dynamo.reset()              # compiled here, not taken from an earlier test
    before = functorch_config.save_config()
    H = SeparableHamiltonian(layers=1, width=16, n_rbf=4, compile=True)
    q = random_slots(batch=4)[0].requires_grad_(True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        v, d = H.potential_and_grad(q)
    assert not [c for c in caught if "running it eager" in str(c.message)]   # compiled
    (v.sum() + d.square().sum()).backward()
    assert float(q.grad.abs().sum()) > 0
    assert functorch_config.save_config() == before
    assert functorch_config.donated_buffer


def test_a_failed_compile_falls_back_to_eager_with_a_warning(monkeypatch):
    from agents.dreamsac import hamiltonian
    monkeypatch.setattr(hamiltonian, "_COMPILED", {})
    tried = []

    def broken(fn, **kw):
        def call(*args):
            tried.append(1)
            raise RuntimeError("no C++ compiler\nmore detail")
        return call
    monkeypatch.setattr(torch, "compile", broken)
    H = SeparableHamiltonian(layers=1, width=16, n_rbf=4, compile=True)
    q, _ = random_slots(batch=2)
    with pytest.warns(UserWarning, match="failed .RuntimeError: no C\\+\\+ compiler / more detail.; running it eager"):
        v, d = H.potential_and_grad(q)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                    # eager from now on: no new warning
        v2, d2 = H.potential_and_grad(q)
    assert len(tried) == 1                                # the compiled one is not retried
    assert torch.allclose(v, H.potential(q)) and torch.equal(d, d2)


def test_an_error_of_the_input_is_raised_not_taken_for_a_failed_compile(monkeypatch):
    from agents.dreamsac import hamiltonian
    monkeypatch.setattr(hamiltonian, "_COMPILED", {})
    calls = []

    def passthrough(fn, **kw):                            # "compiled": the function itself
        return lambda *args: calls.append(1) or fn(*args)
    monkeypatch.setattr(torch, "compile", passthrough)
    H = SeparableHamiltonian(layers=1, width=16, n_rbf=4, compile=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(RuntimeError):
            H.potential_and_grad(torch.randn(2, 6, 63))   # wrong slot width: eager fails too
        H.potential_and_grad(random_slots(batch=2)[0])    # still the compiled function
    assert len(calls) == 2


def test_potential_and_grad_keeps_its_graph_under_no_grad_and_fp32_under_autocast():
    H = SeparableHamiltonian(layers=1, width=16, n_rbf=4)
    q, _ = random_slots(batch=2)
    v0, d0 = H.potential_and_grad(q)
    with torch.no_grad():
        v, d = H.potential_and_grad(q)
    assert d.requires_grad and v.requires_grad            # as the create_graph path's
    with torch.autocast("cpu", dtype=torch.bfloat16):
        v2, d2 = H.potential_and_grad(q)
    assert d2.dtype == torch.float32 and torch.allclose(d2, d0, rtol=1e-5, atol=1e-7)
