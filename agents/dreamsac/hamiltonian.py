"""Learned controlled Hamiltonian: the invariant H_phi, the input matrix g_phi, their bundle.

Supplementary §6.2, §7.2.2 and §7.2.3. Shapes: ``q, p: [..., N, D]`` (N object slots,
D = 64 in DreamSAC), ``a: [..., A]``. ``H(q, p) -> [...]`` and ``g(q) -> [..., N, D, A]``:
the force on slot i is ``g_phi(q^i) a``.

Spatial coordinates and the SE(3) action
----------------------------------------
The first 3 coordinates of each slot's q are a position x^i in R^3. The first 3 of its p
are the conjugate momentum v^i. The other D - 3 coordinates of q and of p are invariant
scalars. A rigid motion (R, t), with R in SO(3) and t in R^3, acts on every slot at once:

    x^i -> R x^i + t,    v^i -> R v^i,    the scalars unchanged.

This is the cotangent lift of the rigid motion, so it is a canonical (symplectic) map. A
Hamiltonian invariant under it conserves total linear momentum (sum of v^i) and angular
momentum (sum of x^i × v^i) when no force acts (Noether).

How the invariance holds by construction
----------------------------------------
The network sees the spatial parts only through SE(3) invariants. Per pair (i, j), with
r_ij = x^j - x^i: a smooth distance sqrt(|r|² + ε), a Gaussian radial basis of it,
v^i·r, v^j·r, v^i·v^j and the triple product r·(v^i × v^j). Per slot: |v^i|² and the
scalar coordinates. Translations cancel in r_ij. Rotations preserve dot products, and the
triple product too because det R = +1. The triple product changes sign under a
reflection, so H is SE(3)-invariant but not O(3)-invariant. After these features, nothing
in the network sees coordinates again, so any weights give an invariant H, at
initialisation and after training.

This is the Lie Transformer's structure for SE(3) acting on a set of particles (§7.2.2).
The attention logits are a content term plus a term on the pair's group-invariant
"relative location". Here that term is the exact set of pairwise invariants above, not a
Monte-Carlo lift to the group, so the invariance is exact, not approximate. Every
activation is smooth (SiLU, LayerNorm; no ReLU) because the integrators differentiate H.
With ``spatial_dim=0`` there are no spatial coordinates and the network is a plain
permutation-invariant set transformer over scalars (used where a system has no Cartesian
slot structure, e.g. the acrobot bench).

g_phi is the paper's plain MLP on q^i (§7.2.3). It sees absolute positions and is not
equivariant: the actions are exactly what breaks the symmetry (§6.1).
"""
from __future__ import annotations

import contextlib
import math
import warnings
from typing import Optional

import torch
from torch import Tensor, nn

from . import integrators as _int

__all__ = [
    "SPATIAL_DIM", "rigid_transform", "pair_invariants", "LieSelfAttention",
    "InvariantEnergyNet", "InvariantHamiltonian", "SeparableHamiltonian", "InputMatrixNet",
    "HamiltonianDynamics",
]

SPATIAL_DIM = 3


def _no_autocast(x: Tensor):
    return torch.autocast(device_type=x.device.type, enabled=False)


def rigid_transform(q: Tensor, p: Tensor, R: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """Apply the rigid motion (R, t) to every slot: x -> R x + t, v -> R v, scalars unchanged."""
    x, s = q[..., :SPATIAL_DIM], q[..., SPATIAL_DIM:]
    v, sig = p[..., :SPATIAL_DIM], p[..., SPATIAL_DIM:]
    x = x @ R.transpose(-1, -2) + t.unsqueeze(-2)
    v = v @ R.transpose(-1, -2)
    return torch.cat([x, s], -1), torch.cat([v, sig], -1)


def pair_invariants(x: Tensor, v: Optional[Tensor], n_rbf: int = 16, r_max: float = 5.0,
                    eps: float = 1e-2) -> Tensor:
    """SE(3)-invariant features of each ordered pair of slots: [..., N, N, F].

    ``x, v: [..., N, 3]``. Everything is a polynomial or a smooth function of one, so it
    has derivatives everywhere, including at i = j and for coinciding slots (hence the ε
    in the distance).
    """
    r = x.unsqueeze(-3) - x.unsqueeze(-2)                          # r[i, j] = x_j - x_i
    return pair_invariants_of(r, v, n_rbf, r_max, eps)


_PAIRS: dict = {}


def _unordered_pairs(n: int, device) -> tuple[Tensor, Tensor, Tensor]:
    """(lo, hi) of the N(N+1)/2 pairs lo ≤ hi, and for each ordered pair (i, j), row-major,
    the index of {i, j} among them. Cached per (n, device): built once, no host sync later."""
    key = (n, str(device))
    if key not in _PAIRS:
        lo, hi = torch.triu_indices(n, n, device=device)
        rank = torch.arange(lo.shape[0], device=device)
        index = torch.empty(n, n, dtype=torch.long, device=device)
        index[lo, hi] = rank
        index[hi, lo] = rank
        _PAIRS[key] = (lo, hi, index.flatten())
    return _PAIRS[key]


def pair_invariants_of(r: Tensor, v: Optional[Tensor], n_rbf: int = 16, r_max: float = 5.0,
                       eps: float = 1e-2) -> Tensor:
    """:func:`pair_invariants` from the pair offsets ``r [..., N, N, 3]`` (r[i, j] = x_j −
    x_i), or, without momenta, from any list of offsets ``[..., P, 3]``."""
    d = torch.sqrt((r * r).sum(-1, keepdim=True) + eps)
    centres = torch.linspace(0.0, r_max, n_rbf, device=r.device, dtype=r.dtype)
    gamma = (n_rbf / r_max) ** 2
    feats = [torch.exp(-gamma * (d - centres) ** 2), d]
    if v is not None:
        vi, vj = v.unsqueeze(-2).expand_as(r), v.unsqueeze(-3).expand_as(r)
        feats += [(vi * r).sum(-1, keepdim=True), (vj * r).sum(-1, keepdim=True),
                  (vi * vj).sum(-1, keepdim=True),
                  (r * torch.linalg.cross(vi, vj, dim=-1)).sum(-1, keepdim=True)]
    return torch.cat(feats, -1)


class LieSelfAttention(nn.Module):
    """Pre-norm self-attention over slots whose logits and values also see the pair invariants."""

    def __init__(self, width: int = 128, heads: int = 4, pair_width: Optional[int] = 128):
        super().__init__()
        assert width % heads == 0
        self.heads, self.dh = heads, width // heads
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)
        self.ff = nn.Sequential(nn.Linear(width, 2 * width), nn.SiLU(), nn.Linear(2 * width, width))
        if pair_width:
            self.pair_logit = nn.Linear(pair_width, heads)
            self.pair_value = nn.Linear(pair_width, width)

    def pair_weights(self) -> tuple[Tensor, Tensor]:
        """pair_logit and pair_value as one linear map ``[heads + width, pair_width]``."""
        return (torch.cat([self.pair_logit.weight, self.pair_value.weight], 0),
                torch.cat([self.pair_logit.bias, self.pair_value.bias], 0))

    def forward(self, h: Tensor, e: Optional[Tensor],
                pair: Optional[tuple[Tensor, Tensor]] = None) -> Tensor:
        """``e``: the pair embeddings ``[..., N, N, pair_width]``; or ``pair``: their
        projections (pair_logit(e), pair_value(e)) when the caller computed them."""
        *b, n, w = h.shape
        Q, K, V = self.qkv(self.norm1(h)).view(*b, n, 3, self.heads, self.dh).unbind(-3)
        logits = torch.einsum("...ihd,...jhd->...hij", Q, K) / math.sqrt(self.dh)
        vals = V.unsqueeze(-4)                                          # [..., 1, j, h, d]
        if pair is None and e is not None:
            pair = self.pair_logit(e), self.pair_value(e)
        if pair is not None:
            logits = logits + pair[0].movedim(-1, -3)                   # [..., h, i, j]
            vals = vals + pair[1].view(*b, n, n, self.heads, self.dh)
        attn = torch.softmax(logits, dim=-1)
        vals = vals.expand(*b, n, n, self.heads, self.dh)
        msg = torch.einsum("...hij,...ijhd->...ihd", attn, vals).reshape(*b, n, w)
        h = h + self.out(msg)
        return h + self.ff(self.norm2(h))


class InvariantEnergyNet(nn.Module):
    """Scalar energy of a set of slots, SE(3)- and permutation-invariant by construction.

    Slot embedding of the invariant per-slot features, then ``layers`` LieSelfAttention
    blocks, mean pooling over slots, then an MLP to a scalar. ``use_momentum=False`` gives
    a potential V(q).
    """

    def __init__(self, slot_dim: int = 64, spatial_dim: int = SPATIAL_DIM, use_momentum: bool = True,
                 width: int = 128, layers: int = 4, heads: int = 4, n_rbf: int = 16,
                 r_max: float = 5.0):
        super().__init__()
        if spatial_dim not in (0, SPATIAL_DIM):
            raise ValueError("spatial_dim must be 0 or 3")
        if slot_dim <= spatial_dim:
            raise ValueError("slot_dim must exceed spatial_dim")
        self.slot_dim, self.spatial_dim, self.use_momentum = slot_dim, spatial_dim, use_momentum
        self.n_rbf, self.r_max = n_rbf, r_max
        n_scalar = slot_dim - spatial_dim
        node_in = n_scalar * (2 if use_momentum else 1) + (1 if use_momentum and spatial_dim else 0)
        self.embed = nn.Sequential(nn.Linear(node_in, width), nn.SiLU(), nn.Linear(width, width))
        pair_width = None
        if spatial_dim:
            pair_in = n_rbf + 1 + (4 if use_momentum else 0)
            self.pair_embed = nn.Sequential(nn.Linear(pair_in, width), nn.SiLU(), nn.Linear(width, width))
            pair_width = width
        self.blocks = nn.ModuleList(LieSelfAttention(width, heads, pair_width) for _ in range(layers))
        self.head = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width), nn.SiLU(),
                                  nn.Linear(width, 1))

    def _pair_projections(self, feats: Tensor, gather=None) -> list[tuple[Tensor, Tensor]]:
        """Every block's (pair_logit(e), pair_value(e)) of the pair embedding
        e = pair_embed(feats), in one matmul: the blocks read e only through those linear
        maps, so they are composed with pair_embed's last linear layer, and e (the widest
        tensor of the net, N² rows) is never formed. The same function (up to float
        rounding); the parameters are unchanged. ``gather`` maps the projections of
        ``feats``' rows to the ordered pairs (:meth:`_symmetric_pair_projections`)."""
        last = self.pair_embed[-1]
        hidden = self.pair_embed[:-1](feats)
        ws, bs = zip(*(blk.pair_weights() for blk in self.blocks))
        w_blocks, b_blocks = torch.cat(ws, 0), torch.cat(bs, 0)
        out = nn.functional.linear(hidden, w_blocks @ last.weight,
                                   w_blocks @ last.bias + b_blocks)
        if gather is not None:
            out = gather(out)
        sizes = [s for blk in self.blocks for s in (blk.heads, blk.heads * blk.dh)]
        parts = out.split(sizes, -1)
        return [(parts[2 * i], parts[2 * i + 1]) for i in range(len(self.blocks))]

    def _symmetric_pair_projections(self, x: Tensor) -> list[tuple[Tensor, Tensor]]:
        """:meth:`_pair_projections` of a potential (no momenta): its pair invariants are
        the distance features, the same for (i, j) and (j, i) (|x_j − x_i| = |x_i − x_j|
        exactly), so the pair network runs on the N(N+1)/2 unordered pairs and its output
        is gathered to the N² ordered ones. The same values; a gradient is summed over a
        pair's two orders in another order of floating-point additions."""
        n = x.shape[-2]
        lo, hi, full = _unordered_pairs(n, x.device)
        feats = pair_invariants_of(x[..., hi, :] - x[..., lo, :], None, self.n_rbf, self.r_max)
        return self._pair_projections(feats, lambda out: out.index_select(-2, full)
                                      .unflatten(-2, (n, n)))

    def forward(self, q: Tensor, p: Optional[Tensor] = None) -> Tensor:
        with _no_autocast(q):
            q = q.float()
            k = self.spatial_dim
            x, s = q[..., :k], q[..., k:]
            node, v = [s], None
            if self.use_momentum:
                p = p.float()
                v, sig = p[..., :k], p[..., k:]
                node.append(sig)
                if k:
                    node.append((v * v).sum(-1, keepdim=True))
            h = self.embed(torch.cat(node, -1) if len(node) > 1 else node[0])
            if not k:
                pairs = [None] * len(self.blocks)
            elif v is None:
                pairs = self._symmetric_pair_projections(x)
            else:
                pairs = self._pair_projections(pair_invariants(x, v, self.n_rbf, self.r_max))
            for blk, pair in zip(self.blocks, pairs):
                h = blk(h, None, pair)
            return self.head(h.mean(-2)).squeeze(-1)


class InvariantHamiltonian(InvariantEnergyNet):
    """The general H_phi(q, p) of §7.2.2: one invariant network over (q, p)."""

    def __init__(self, slot_dim: int = 64, spatial_dim: int = SPATIAL_DIM, **kw):
        super().__init__(slot_dim, spatial_dim, use_momentum=True, **kw)

    def forward(self, q: Tensor, p: Tensor) -> Tensor:  # noqa: D102 - same as the parent's
        return super().forward(q, p)


class SeparableHamiltonian(nn.Module):
    """H_phi(q, p) = T(p) + V(q): the option under which explicit leapfrog is exactly symplectic.

    V is the invariant network on q alone. T is a learned positive quadratic form, the
    same for every slot (slots are interchangeable):
        T(p) = ½ Σ_i ( m |v^i|² + σ^iᵀ A σ^i ),   A = L Lᵀ,  m = softplus(c_v),
    where L is lower triangular with diagonal softplus(c), so A is positive definite.
    The Cholesky factor, unlike A = diag + UᵀU with U = 0, has a nonzero gradient for
    the couplings at initialisation. |v|² is rotation-invariant, and the scalar block does
    not mix with v, so T is invariant. Its gradient is analytic (``kinetic_grad``), so a
    leapfrog step with the ∂V/∂q cache costs one backward pass. At initialisation A = I
    and m = 1 (unit masses).
    Limitation: constant masses. A configuration-dependent mass matrix, like the
    acrobot's, is not separable and can only be approximated.
    """

    def __init__(self, slot_dim: int = 64, spatial_dim: int = SPATIAL_DIM,
                 compile: bool = False, **kw):
        super().__init__()
        self.spatial_dim = spatial_dim
        self.V = InvariantEnergyNet(slot_dim, spatial_dim, use_momentum=False, **kw)
        n_scalar = slot_dim - spatial_dim
        unit = math.log(math.e - 1.0)                      # softplus(unit) = 1
        self.c = nn.Parameter(torch.full((n_scalar,), unit))
        self.L_off = nn.Parameter(torch.zeros(n_scalar, n_scalar))   # strictly lower part used
        self.c_v = nn.Parameter(torch.tensor(unit))
        # the integrators take ∂V/∂q (with its graph) from potential_and_grad, compiled
        self.compile_potential = compile

    def inverse_mass(self) -> Tensor:
        L = torch.tril(self.L_off, -1) + torch.diag(nn.functional.softplus(self.c))
        return L @ L.T

    def kinetic_grad(self, p: Tensor) -> Tensor:
        with _no_autocast(p):
            p = p.float()
            k = self.spatial_dim
            parts = [nn.functional.softplus(self.c_v) * p[..., :k]] if k else []
            parts.append(p[..., k:] @ self.inverse_mass())   # A is symmetric
            return torch.cat(parts, -1)

    def kinetic(self, p: Tensor) -> Tensor:
        with _no_autocast(p):
            return 0.5 * (p.float() * self.kinetic_grad(p)).sum((-1, -2))

    def potential(self, q: Tensor) -> Tensor:
        return self.V(q)

    def potential_and_grad(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """(V(q), ∂V/∂q) with the graph of both: torch.func's transform of V, which
        tracing turns into one first-order graph of plain ops, so torch.compile takes all
        of it, backward included (``compile_potential``); what differentiates the result
        afterwards (the world-model loss through the prior, the actor through
        imagination) then runs no double backward. The same values as V and its autograd
        derivative with ``create_graph``, to float rounding, in fp32 whatever the
        autocast, and with its graph under ``torch.no_grad()`` too, as the integrators'
        ``create_graph`` path. The integrators use it when ``compile_potential`` is set:
        run eager it is the same backward of a backward as autograd's, and no faster.

        Compiled, each new batch size of q is one more (static) compile, and torch runs
        the function eager past its recompile limit (8): a job uses two sizes (the
        prior's B × T, imagination's starts)."""
        fn = _compiled_potential_and_grad() if self.compile_potential else _potential_and_grad
        lead = q.shape[:-2]
        with _no_autocast(q), torch.enable_grad():
            if self.spatial_dim:
                # the slot-pair index cache is filled here, outside the traced function:
                # built inside it (a job's first V), its in-place index writes fail there
                _unordered_pairs(q.shape[-2], q.device)
            v, d = fn(self.V, q.reshape(-1, *q.shape[-2:]))
        return v.reshape(lead), d.reshape(q.shape)

    def forward(self, q: Tensor, p: Tensor) -> Tensor:
        return self.kinetic(p) + self.potential(q)


def _potential_and_grad(V: nn.Module, q: Tensor) -> tuple[Tensor, Tensor]:
    def total(x: Tensor) -> tuple[Tensor, Tensor]:
        v = V(x)
        return v.sum(), v          # each batch element's V depends on its own q only
    d, v = torch.func.grad(total, has_aux=True)(q.float())
    return v, d


_COMPILED: dict[str, object] = {}        # one compiled function (and cache) per process


def _compiled_potential_and_grad():
    """``_potential_and_grad`` under torch.compile. A compile that fails (no C++
    compiler, an unsupported backend) switches to eager for good, with a warning,
    instead of stopping a training job: the values are the same either way. Errors that
    eager raises too (bad input) are raised as they are, and out-of-memory passes
    through untouched."""
    if "fn" in _COMPILED:
        return _COMPILED["fn"]
    fn = _potential_and_grad
    compiled = torch.compile(fn)
    config = torch._functorch.config
    known = getattr(config, "_config", {})
    # the backward compiled with the forward, inside the try below (by default it is
    # compiled lazily at the first backward, where a failure would stop the job)
    lowering = "force_non_lazy_backward_lowering" in known

    def compile_options():
        return (config.patch(force_non_lazy_backward_lowering=True) if lowering
                else contextlib.nullcontext())
    state = {"eager": False}

    def call(*args):
        if state["eager"]:
            return fn(*args)
        try:
            with compile_options():
                return compiled(*args)
        except torch.OutOfMemoryError:
            raise
        except Exception as e:          # noqa: BLE001 - decided below: eager raises real errors
            out = fn(*args)
            state["eager"] = True
            lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
            warnings.warn(f"torch.compile of the potential's derivative failed "
                          f"({type(e).__name__}: {' / '.join(lines[:2])[:300]}); "
                          f"running it eager")
            return out
    _COMPILED["fn"] = call
    return call


class InputMatrixNet(nn.Module):
    """g_phi(q^i) in R^{D × A}: 3-layer MLP, 128 ELU units, applied to each slot (§7.2.3).

    The last layer starts at scale 1e-3 (weights ~ N(0, 1e-3²), zero bias), so the
    initial dynamics are nearly autonomous.
    """

    def __init__(self, slot_dim: int = 64, action_dim: int = 1, hidden: int = 128,
                 init_scale: float = 1e-3):
        super().__init__()
        self.slot_dim, self.action_dim = slot_dim, action_dim
        self.net = nn.Sequential(nn.Linear(slot_dim, hidden), nn.ELU(),
                                 nn.Linear(hidden, hidden), nn.ELU(),
                                 nn.Linear(hidden, slot_dim * action_dim))
        nn.init.normal_(self.net[-1].weight, std=init_scale)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, q: Tensor) -> Tensor:
        with _no_autocast(q):
            return self.net(q.float()).view(*q.shape, self.action_dim)


class HamiltonianDynamics(nn.Module):
    """H_phi, g_phi and the integrator choice: the latent transition of Eq. 11.

    ``integrator`` is the default scheme ("euler" for world-model training in the paper's
    dual strategy, "leapfrog" for imagination; "symplectic_euler" also available). Each call
    may override it. ``create_graph`` defaults to the grad mode: the derivatives of H are
    then differentiable — world-model training needs that for H's parameters, imagination
    for the actor's gradient through the rollout. Under torch.no_grad() it is False.
    """

    def __init__(self, action_dim: int, slot_dim: int = 64, spatial_dim: int = SPATIAL_DIM,
                 separable: bool = False, integrator: str = "euler", dt: float = 0.1,
                 compile_potential: bool = False, **net_kw):
        super().__init__()
        _int.get_integrator(integrator)  # validate early
        self.integrator, self.dt, self.separable = integrator, dt, separable
        if separable:
            self.H = SeparableHamiltonian(slot_dim, spatial_dim, compile=compile_potential,
                                          **net_kw)
        else:
            self.H = InvariantHamiltonian(slot_dim, spatial_dim, **net_kw)
        self.g = InputMatrixNet(slot_dim, action_dim)

    def energy(self, q: Tensor, p: Tensor) -> Tensor:
        return self.H(q, p)

    def _cg(self, create_graph: Optional[bool]) -> bool:
        return torch.is_grad_enabled() if create_graph is None else create_graph

    def step(self, q: Tensor, p: Tensor, a: Optional[Tensor], integrator: Optional[str] = None,
             create_graph: Optional[bool] = None) -> tuple[Tensor, Tensor]:
        fn = _int.get_integrator(integrator or self.integrator)
        return fn(self.H, self.g, q, p, a, self.dt, self._cg(create_graph))

    forward = step

    def rollout(self, q: Tensor, p: Tensor, actions: Optional[Tensor] = None,
                steps: Optional[int] = None, integrator: Optional[str] = None,
                create_graph: Optional[bool] = None) -> tuple[Tensor, Tensor]:
        """Time-major actions [T, ..., A]; returns (qs, ps) of shape [T + 1, ..., N, D]."""
        return _int.rollout(self.H, self.g, q, p, actions, steps, integrator or self.integrator,
                            self.dt, self._cg(create_graph))
