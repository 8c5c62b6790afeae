"""Integrators for the controlled Hamiltonian dynamics of Eq. 11 (supplementary §6.2).

    dq/dt =  ∂H/∂p (q, p)
    dp/dt = -∂H/∂q (q, p) + g(q) a

Plain functions over any callables, so the same code is tested on analytic systems and
drives the learned world model.

Conventions
- ``H(q, p)`` returns one energy per batch element (shape ``batch``). ``q`` and ``p``
  share the shape ``batch + state``: ``state = (N, D)`` for object slots, ``(d,)`` for an
  analytic system.
- ``g(q)`` returns ``q.shape + (A,)`` and ``a`` has shape ``batch + (A,)``: the force is
  ``F = g(q) a``, contracted over A. The action is held over the step and, in leapfrog,
  applied in both half-kicks (Eqs. 12 and 14). ``g`` or ``a`` may be None (no force).
- fp32 always, autocast off: ΔH (the intrinsic reward) is a difference of nearly equal
  numbers, and half precision destroys it. Inputs of other dtypes are cast to fp32.
- The partial derivatives of H come from autograd.
  ``create_graph=False`` (acting, evaluation, Table 10's rollouts): they are constants.
  The step holds no graph of H and costs one backward pass per derivative. Gradients
  would flow only along the explicit paths (the identity in q and p, the force g(q) a),
  not through ∂H: a truncated Jacobian — wrong for anything that backpropagates through
  the rollout.
  ``create_graph=True`` (world-model training, and the actor's imagination): the
  derivatives stay differentiable, so a loss on the next state reaches H's parameters
  and the earlier states and actions (second derivatives: Hessian-vector products in the
  backward). Autograd's ``create_graph`` makes that a double backward, which
  torch.compile does not support; an H with ``compile_potential`` set (the separable
  H_phi's option) gives V and ∂V/∂q from its ``potential_and_grad(q)`` instead: a
  first-order graph (torch.func's transform), compiled.
  Both work under ``torch.no_grad()``: grad mode is switched on locally, for the
  derivative only.
- Separable H: any object with ``kinetic(p)`` and ``potential(q)``, and optionally an
  analytic ``kinetic_grad(p)``. Then ∂H/∂q comes from V alone and ∂H/∂p from T alone.
  Leapfrog needs one ∂V/∂q per step if the last one is carried into the next step
  (``separable_leapfrog_step`` and ``rollout``). Explicit leapfrog (and symplectic
  Euler) is exactly symplectic only in this case. For a general H, Eqs. 12-14 are the
  paper's explicit approximation of the (implicit) generalised leapfrog.
"""
from __future__ import annotations

import contextlib
from typing import Callable, Iterator, NamedTuple, Optional

import torch
from torch import Tensor

HamiltonianFn = Callable[[Tensor, Tensor], Tensor]
InputMatrixFn = Callable[[Tensor], Tensor]

__all__ = [
    "Separable", "is_separable", "count_grad_evals",
    "euler_step", "symplectic_euler_step", "leapfrog_step", "separable_leapfrog_step",
    "LeapfrogCache", "leapfrog_cache",
    "INTEGRATORS", "get_integrator", "rollout", "energy_std",
]


# ----------------------------------------------------------------------------- helpers

class Separable:
    """H(q, p) = T(p) + V(q), built from two callables (one energy per batch element)."""

    def __init__(self, kinetic: Callable[[Tensor], Tensor], potential: Callable[[Tensor], Tensor],
                 kinetic_grad: Optional[Callable[[Tensor], Tensor]] = None):
        self.kinetic = kinetic
        self.potential = potential
        if kinetic_grad is not None:
            self.kinetic_grad = kinetic_grad

    def __call__(self, q: Tensor, p: Tensor) -> Tensor:
        return self.kinetic(p) + self.potential(q)


def is_separable(H) -> bool:
    return callable(getattr(H, "kinetic", None)) and callable(getattr(H, "potential", None))


class _Counter:
    def __init__(self) -> None:
        self.n = 0


_COUNTERS: list[_Counter] = []


@contextlib.contextmanager
def count_grad_evals() -> Iterator[_Counter]:
    """Count autograd derivative evaluations of H (or V, or T) made inside the block.

    One evaluation is one backward pass through the energy network. Analytic kinetic
    gradients are not counted. ``with count_grad_evals() as c: ...; c.n``.
    """
    c = _Counter()
    _COUNTERS.append(c)
    try:
        yield c
    finally:
        _COUNTERS.remove(c)


def _tick() -> None:
    for c in _COUNTERS:
        c.n += 1


def _f32(x: Optional[Tensor]) -> Optional[Tensor]:
    return None if x is None else x.float()


def _no_autocast(x: Tensor):
    return torch.autocast(device_type=x.device.type, enabled=False)


def _leaf(x: Tensor, create_graph: bool) -> Tensor:
    # With create_graph, differentiate against x itself, so the derivative stays connected
    # to whatever produced x (the encoder). Without it the result is a constant: cut x off
    # its graph.
    if create_graph and x.requires_grad:
        return x
    return x.detach().requires_grad_(True)


def _grad(out: Tensor, x: Tensor, create_graph: bool) -> Tensor:
    (d,) = torch.autograd.grad(out.sum(), x, create_graph=create_graph, allow_unused=True)
    return torch.zeros_like(x) if d is None else d


def _dH_dq(H, q: Tensor, p: Tensor, create_graph: bool) -> Tensor:
    return _dH_dq_and_value(H, q, p, create_graph)[0]


def _dH_dq_and_value(H, q: Tensor, p: Tensor, create_graph: bool) -> tuple[Tensor, Tensor]:
    """(∂H/∂q, the energy differentiated: V(q) if H is separable, else H(q, p))."""
    _tick()
    if create_graph and getattr(H, "compile_potential", False):
        # a first-order graph of V's derivative, compiled (SeparableHamiltonian's); eager,
        # autograd's double backward below is the faster of the two (bench/README.md)
        v, d = H.potential_and_grad(q)
        return d, v
    with torch.enable_grad():
        qi = _leaf(q, create_graph)
        pi = p if create_graph or p is None else p.detach()
        e = (H.potential(qi) if is_separable(H) else H(qi, pi)).float()
        d = _grad(e, qi, create_graph)
    return d, (e if create_graph else e.detach())


def _dH_dp(H, q: Tensor, p: Tensor, create_graph: bool) -> Tensor:
    if is_separable(H) and callable(getattr(H, "kinetic_grad", None)):
        # Analytic: no backward pass.
        with torch.set_grad_enabled(create_graph and torch.is_grad_enabled()):
            d = H.kinetic_grad(p if create_graph else p.detach()).float()
        return d if create_graph else d.detach()
    _tick()
    with torch.enable_grad():
        pi = _leaf(p, create_graph)
        if is_separable(H):
            return _grad(H.kinetic(pi).float(), pi, create_graph)
        qi = q if create_graph else q.detach()
        return _grad(H(qi, pi).float(), pi, create_graph)


def _dH_both(H, q: Tensor, p: Tensor, create_graph: bool) -> tuple[Tensor, Tensor]:
    if is_separable(H):
        return _dH_dq(H, q, p, create_graph), _dH_dp(H, q, p, create_graph)
    _tick()  # one backward pass gives both partials
    with torch.enable_grad():
        qi, pi = _leaf(q, create_graph), _leaf(p, create_graph)
        dq, dp = torch.autograd.grad(H(qi, pi).float().sum(), (qi, pi),
                                     create_graph=create_graph, allow_unused=True)
    return (torch.zeros_like(qi) if dq is None else dq,
            torch.zeros_like(pi) if dp is None else dp)


def _force(g: Optional[InputMatrixFn], q: Tensor, a: Optional[Tensor],
           G: Optional[Tensor] = None) -> Optional[Tensor]:
    """F = g(q) a with g(q): q.shape + (A,), a: batch + (A,); None when there is no control.
    ``G`` is g(q) when it is already known."""
    if g is None or a is None:
        return None
    G = (g(q) if G is None else G).float()
    n_batch = a.dim() - 1
    # a over every axis of q but the last (the slots): [*batch, 1, A]
    a = a.reshape(a.shape[:-1] + (1,) * (q.dim() - n_batch - 1) + a.shape[-1:])
    # a contraction, not (G * a).sum(-1): 2.5x faster forward + backward at 256 x 6 slots
    return torch.einsum("...da,...a->...d", G, a)


def _kick(p: Tensor, h: float, dHdq: Tensor, F: Optional[Tensor]) -> Tensor:
    return p - h * dHdq if F is None else p + h * (F - dHdq)


# ----------------------------------------------------------------------------- steps

def euler_step(H: HamiltonianFn, g: Optional[InputMatrixFn], q: Tensor, p: Tensor,
               a: Optional[Tensor] = None, dt: float = 0.1,
               create_graph: bool = False) -> tuple[Tensor, Tensor]:
    """Explicit Euler: both updates use the derivatives at (q_t, p_t).

    One derivative evaluation (one backward gives both partials). Not symplectic: on a
    harmonic oscillator the energy grows by (1 + ω²Δt²) per step. Used for world-model
    training (§6.2).
    """
    q, p, a = _f32(q), _f32(p), _f32(a)
    with _no_autocast(q):
        dHdq, dHdp = _dH_both(H, q, p, create_graph)
        q1 = q + dt * dHdp
        p1 = _kick(p, dt, dHdq, _force(g, q, a))
    return q1, p1


def symplectic_euler_step(H: HamiltonianFn, g: Optional[InputMatrixFn], q: Tensor, p: Tensor,
                          a: Optional[Tensor] = None, dt: float = 0.1,
                          create_graph: bool = False) -> tuple[Tensor, Tensor]:
    """Symplectic Euler, kick then drift: p' = p + Δt(-∂H/∂q(q, p) + g(q)a), q' = q + Δt ∂H/∂p(q, p').

    Exactly symplectic for separable H: one ∂V/∂q per step. For a general H this is the
    explicit approximation: the exact method would need ∂H/∂q(q, p'), an implicit
    equation. Two derivative evaluations.
    """
    q, p, a = _f32(q), _f32(p), _f32(a)
    with _no_autocast(q):
        p1 = _kick(p, dt, _dH_dq(H, q, p, create_graph), _force(g, q, a))
        q1 = q + dt * _dH_dp(H, q, p1, create_graph)
    return q1, p1


class LeapfrogCache(NamedTuple):
    """What a separable leapfrog step knows at its end point q_{t+1}, for the next step."""
    dVdq: Tensor                    # ∂V/∂q at q_{t+1}
    G: Optional[Tensor] = None      # g(q_{t+1}), the input matrix (None without control)
    V: Optional[Tensor] = None      # V(q_{t+1}), the potential itself


def leapfrog_cache(H, g: Optional[InputMatrixFn], q: Tensor,
                   create_graph: bool = False) -> LeapfrogCache:
    """The cache of a separable H at a point where no step has ended (a rollout's start)."""
    q = q.float()
    with _no_autocast(q):
        d, v = _dH_dq_and_value(H, q, None, create_graph)
        G = None if g is None else g(q)
    return LeapfrogCache(d, G, v)


def separable_leapfrog_step(H, g: Optional[InputMatrixFn], q: Tensor, p: Tensor,
                            a: Optional[Tensor] = None, dt: float = 0.1,
                            create_graph: bool = False,
                            cache: Optional[LeapfrogCache] = None
                            ) -> tuple[Tensor, Tensor, LeapfrogCache]:
    """Leapfrog (Eqs. 12-14) for H = T(p) + V(q), reusing what is known at q.

    ``cache`` is the third value returned by the previous step. Returns ``(q_next, p_next, cache_next)``. With the cache, one derivative
    evaluation of V per step (plus the kinetic one, analytic if H has ``kinetic_grad``),
    and one of g: both half-kicks at q_{t+1} (the end of this step and the start of the
    next) use the same g(q_{t+1}).
    """
    if not is_separable(H):
        raise TypeError("separable_leapfrog_step needs H with .kinetic(p) and .potential(q)")
    q, p, a = _f32(q), _f32(p), _f32(a)
    with _no_autocast(q):
        f0 = _dH_dq(H, q, p, create_graph) if cache is None else cache.dVdq.float()
        G0 = None if cache is None else cache.G
        p_half = _kick(p, 0.5 * dt, f0, _force(g, q, a, G0))                    # Eq. 12
        q1 = q + dt * _dH_dp(H, q, p_half, create_graph)                        # Eq. 13
        f1, V1 = _dH_dq_and_value(H, q1, p_half, create_graph)
        G1 = None if g is None or a is None else g(q1)
        p1 = _kick(p_half, 0.5 * dt, f1, _force(g, q1, a, G1))                  # Eq. 14
    return q1, p1, LeapfrogCache(f1, G1, V1)


def leapfrog_step(H: HamiltonianFn, g: Optional[InputMatrixFn], q: Tensor, p: Tensor,
                  a: Optional[Tensor] = None, dt: float = 0.1,
                  create_graph: bool = False) -> tuple[Tensor, Tensor]:
    """Explicit leapfrog of Eqs. 12-14, with the action applied in both half-kicks.

    General H: three derivative evaluations, ∂H/∂q(q_t, p_t), ∂H/∂p(q_t, p_½) and
    ∂H/∂q(q_{t+1}, p_½). This is the paper's explicit scheme; it is not exactly symplectic
    unless H is separable. Separable H: dispatched to ``separable_leapfrog_step``, which is
    exactly symplectic. Used alone it costs two ∂V/∂q; ``rollout`` carries the cache and
    costs one.
    """
    if is_separable(H):
        q1, p1, _ = separable_leapfrog_step(H, g, q, p, a, dt, create_graph)
        return q1, p1
    q, p, a = _f32(q), _f32(p), _f32(a)
    with _no_autocast(q):
        p_half = _kick(p, 0.5 * dt, _dH_dq(H, q, p, create_graph), _force(g, q, a))
        q1 = q + dt * _dH_dp(H, q, p_half, create_graph)
        p1 = _kick(p_half, 0.5 * dt, _dH_dq(H, q1, p_half, create_graph), _force(g, q1, a))
    return q1, p1


INTEGRATORS = {
    "euler": euler_step,
    "symplectic_euler": symplectic_euler_step,
    "leapfrog": leapfrog_step,
}


def get_integrator(name: str):
    try:
        return INTEGRATORS[name]
    except KeyError:
        raise ValueError(f"unknown integrator {name!r}; choose from {sorted(INTEGRATORS)}") from None


def rollout(H, g: Optional[InputMatrixFn], q: Tensor, p: Tensor,
            actions: Optional[Tensor] = None, steps: Optional[int] = None,
            method: str = "leapfrog", dt: float = 0.1,
            create_graph: bool = False) -> tuple[Tensor, Tensor]:
    """Integrate for T steps; returns ``(qs, ps)`` of shape ``[T + 1, *q.shape]`` (with z_0).

    ``actions`` is time-major ``[T, *batch, A]``, or None with ``steps`` (autonomous).
    Separable H with leapfrog carries ∂V/∂q between steps: one V-derivative per step.
    """
    if actions is None and steps is None:
        raise ValueError("give actions or steps")
    T = actions.shape[0] if actions is not None else steps
    q, p = _f32(q), _f32(p)
    qs, ps = [q], [p]
    cache = None
    step = get_integrator(method)
    for t in range(T):
        a = None if actions is None else actions[t]
        if method == "leapfrog" and is_separable(H):
            q, p, cache = separable_leapfrog_step(H, g, q, p, a, dt, create_graph, cache)
        else:
            q, p = step(H, g, q, p, a, dt, create_graph)
        qs.append(q)
        ps.append(p)
    return torch.stack(qs), torch.stack(ps)


def energy_std(H: HamiltonianFn, qs: Tensor, ps: Tensor) -> Tensor:
    """σ_H of Table 10: the standard deviation over time (axis 0) of H(q_t, p_t), per batch element."""
    with torch.no_grad(), _no_autocast(qs):
        Hs = torch.stack([H(q, p).float() for q, p in zip(qs.float(), ps.float())])
    return Hs.std(dim=0)
