"""Fit H_phi to MuJoCo acrobot trajectories, then compare Euler and leapfrog rollouts (Table 10).

Ground truth: dm_control's acrobot model, made conservative (joint damping 0) and
integrated with RK4 at 2 ms. It is sampled every 20 ms (the DMC control step with action
repeat 2). Canonical coordinates: q = (shoulder - π, elbow), zero hanging down, and
p = M(q) q̇ from mj_fullM. The elbow torque 2u (gear 2) enters as dp/dt = ... + (0, 2u),
held over each sample interval, like the action in Eq. 11. True energy comes from MuJoCo
(energy flag on): potential from mj_energyPos, kinetic ½ pᵀ M(q)⁻¹ p.

Model: one slot holding (q1, q2) as scalar channels, spatial_dim=0: the acrobot has no
Cartesian slot structure, so the SE(3) part is idle here; tests/test_hamiltonian.py
checks it. Otherwise the network is the paper's: 4 attention layers, 4 heads, width 128.
g_phi is the 3-layer ELU MLP. One sample interval is one latent step Δt = 0.1, and q, p
are scaled by one scalar each, which keeps the map canonical. Training follows the dual
strategy (§6.2): a one-step explicit Euler loss with create_graph=True. Evaluation: 100-step
rollouts on held-out initial states with Euler, symplectic Euler and leapfrog:
  - prediction MSE over the 100 steps (normalised q, p), passive (a = 0) and actuated;
  - σ_H: std over time of H_phi along the zero-action rollout (Table 10's definition);
  - the true energy's std over the predicted states (J), the physically meaningful drift.
Both the general H_phi(q, p) and the separable T(p) + V(q) are fitted.

    python bench/hamiltonian_fit.py            # ~8 min on 1 core
    python bench/hamiltonian_fit.py --quick    # smoke run (~1 min), results not recorded
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from dm_control.suite import acrobot  # noqa: E402

from agents.dreamsac.hamiltonian import InputMatrixNet, InvariantHamiltonian, SeparableHamiltonian  # noqa: E402
from agents.dreamsac.integrators import euler_step, rollout  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
DT = 0.1              # latent step (Table 7)
SUBSTEPS = 10         # 10 × 2 ms = one 20 ms sample
OFFSET = np.array([np.pi, 0.0])   # qpos = q + OFFSET (qpos = 0 is upright in the XML)
METHODS = ("euler", "symplectic_euler", "leapfrog")


# ----------------------------------------------------------------------------- ground truth

class Acrobot:
    def __init__(self):
        xml, assets = acrobot.get_model_and_assets()
        self.m = mujoco.MjModel.from_xml_string(xml, assets)
        self.m.dof_damping[:] = 0.0                    # conservative: H is the true energy
        self.m.opt.timestep = 0.002
        self.m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
        self.m.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
        self.d = mujoco.MjData(self.m)
        self.gear = float(self.m.actuator_gear[0, 0])
        self._M = np.zeros((2, 2))

    def mass(self, q):
        self.d.qpos[:] = q + OFFSET
        mujoco.mj_forward(self.m, self.d)
        mujoco.mj_fullM(self.m, self.d, self._M)
        return self._M.copy()

    def energy(self, q, p):
        M = self.mass(q)                                  # mj_forward also filled energy[0]
        return self.d.energy[0] + 0.5 * p @ np.linalg.solve(M, p)

    def trajectory(self, q0, qd0, u):
        """States (q, p) at len(u) + 1 sample times, and the true energy at each."""
        self.d.qpos[:], self.d.qvel[:] = q0 + OFFSET, qd0
        self.d.ctrl[:] = 0.0
        mujoco.mj_forward(self.m, self.d)
        qs, ps, es = [], [], []

        def record():
            q = self.d.qpos.copy() - OFFSET
            qd = self.d.qvel.copy()
            M = self.mass(q)
            self.d.qvel[:] = qd
            mujoco.mj_forward(self.m, self.d)
            qs.append(q)
            ps.append(M @ qd)
            es.append(self.d.energy.sum())
        record()
        for ut in u:
            self.d.ctrl[:] = ut
            for _ in range(SUBSTEPS):
                mujoco.mj_step(self.m, self.d)
            record()
        return np.array(qs), np.array(ps), np.array(es)


def dataset(sim, n, steps, actuated, rng):
    Q, P, U, E = [], [], [], []
    for _ in range(n):
        q0 = rng.uniform(-1.0, 1.0, 2)
        qd0 = rng.normal(0.0, 0.5, 2)
        u = rng.uniform(-1, 1, (steps, 1)) if actuated else np.zeros((steps, 1))
        q, p, e = sim.trajectory(q0, qd0, u)
        Q.append(q)
        P.append(p)
        U.append(u)
        E.append(e)
    return [np.array(x) for x in (Q, P, U, E)]   # [n, T(+1), ...]


# ----------------------------------------------------------------------------- model

class Model(torch.nn.Module):
    def __init__(self, separable):
        super().__init__()
        cls = SeparableHamiltonian if separable else InvariantHamiltonian
        self.H = cls(slot_dim=2, spatial_dim=0)
        self.g = InputMatrixNet(slot_dim=2, action_dim=1)


def to_slots(x):  # [..., 2] -> [..., 1 slot, 2]
    return torch.as_tensor(x, dtype=torch.float32).unsqueeze(-2)


def fit(model, q, p, u, iters, batch, log_every, seed):
    """One-step Euler loss on all transitions (normalised units), create_graph=True."""
    gen = torch.Generator().manual_seed(seed)
    q0, p0, a = to_slots(q[:, :-1].reshape(-1, 2)), to_slots(p[:, :-1].reshape(-1, 2)), \
        torch.as_tensor(u.reshape(-1, 1), dtype=torch.float32)
    q1, p1 = to_slots(q[:, 1:].reshape(-1, 2)), to_slots(p[:, 1:].reshape(-1, 2))
    # The separable form's kinetic matrix is a handful of scalars that must travel far
    # (M(q)⁻¹ of the acrobot has entries ~10 in these units): give them lr 1e-2.
    kin = [prm for name, prm in model.named_parameters() if name in ("H.c", "H.L_off", "H.c_v")]
    rest = [prm for name, prm in model.named_parameters() if name not in ("H.c", "H.L_off", "H.c_v")]
    opt = torch.optim.Adam([{"params": rest, "lr": 1e-3}] + ([{"params": kin, "lr": 1e-2}] if kin else []))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iters, eta_min=1e-5)
    log = []
    t0 = time.perf_counter()
    for it in range(iters):
        idx = torch.randint(0, q0.shape[0], (batch,), generator=gen)
        qn, pn = euler_step(model.H, model.g, q0[idx], p0[idx], a[idx], DT, create_graph=True)
        # Scaled by 1/Δt²: a regression of the vector field, with the same minimiser.
        loss = ((qn - q1[idx]).pow(2).mean() + (pn - p1[idx]).pow(2).mean()) / DT**2
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if it % log_every == 0 or it == iters - 1:
            log.append((it, loss.item()))
    return log, time.perf_counter() - t0


def evaluate(model, sim, data, scale_q, scale_p, hscale):
    """Rollouts with each integrator: MSE per horizon, σ_H of H_phi, true-energy std."""
    q, p, u, e = data
    qt, pt = torch.as_tensor(q / scale_q, dtype=torch.float32), torch.as_tensor(p / scale_p, dtype=torch.float32)
    acts = torch.as_tensor(u, dtype=torch.float32).transpose(0, 1)          # [T, n, 1]
    passive = not np.any(u)
    out = {}
    for m in METHODS:
        with torch.no_grad():
            qs, ps = rollout(model.H, model.g, to_slots(qt[:, 0]), to_slots(pt[:, 0]),
                             None if passive else acts, steps=acts.shape[0], method=m, dt=DT)
            qs, ps = qs[:, :, 0].transpose(0, 1), ps[:, :, 0].transpose(0, 1)   # [n, T+1, 2]
            err = ((qs - qt).pow(2).mean(-1) + (ps - pt).pow(2).mean(-1)) / 2      # [n, T+1]
            Hs = model.H(qs.unsqueeze(-2), ps.unsqueeze(-2))                      # [n, T+1]
        qp, pp = qs.numpy() * scale_q, ps.numpy() * scale_p
        finite = np.isfinite(qp).all((1, 2)) & np.isfinite(pp).all((1, 2))
        e_pred = np.array([[sim.energy(qp[i, t], pp[i, t]) for t in range(qp.shape[1])]
                           if finite[i] else [np.nan] * qp.shape[1] for i in range(len(qp))])
        out[m] = {
            "mse": float(err[:, 1:].mean()),
            "mse_per_step": err.mean(0).tolist(),
            "sigma_H": float(Hs.std(1).mean()),
            "sigma_H_rel": float(Hs.std(1).mean() / hscale),
            "true_energy_std_J": float(np.nanmean(e_pred.std(1))),
            "true_energy_dev_per_step_J": np.nanmean(np.abs(e_pred - e[:, :1]), 0).tolist(),
            "diverged": int((~finite).sum()),
            "H_per_step": (Hs - Hs[:, :1]).mean(0).tolist(),
            "example": {"q": qp[0].tolist(), "p": pp[0].tolist()},
        }
    return out


def plot(results, truth, path):
    fig, ax = plt.subplots(2, 2, figsize=(11, 8))
    tt = np.arange(len(truth["q"])) * 0.02
    styles = {"euler": "-", "symplectic_euler": ":", "leapfrog": "--"}
    colours = {"general": "C0", "separable": "C1"}
    for form, res in results.items():
        for m in ("euler", "leapfrog"):
            lab = f"{form}, {m}"
            ax[0, 0].semilogy(tt, np.array(res["passive"][m]["mse_per_step"]) + 1e-8,
                              styles[m], color=colours[form], label=lab)
            ax[0, 1].plot(tt, res["passive"][m]["H_per_step"], styles[m], color=colours[form], label=lab)
            ax[1, 0].plot(tt, res["passive"][m]["true_energy_dev_per_step_J"], styles[m],
                          color=colours[form], label=lab)
    ex = results["general"]["passive"]
    ax[1, 1].plot(tt, np.array(truth["q"])[:, 0], "k", lw=2, label="MuJoCo")
    for m in ("euler", "leapfrog"):
        ax[1, 1].plot(tt, np.array(ex[m]["example"]["q"])[:, 0], styles[m], label=f"general, {m}")
    ax[0, 0].set(title="passive rollout: prediction MSE (normalised q, p)", xlabel="t [s]")
    ax[0, 1].set(title="learned H_phi(z_t) - H_phi(z_0), a = 0 (mean)", xlabel="t [s]")
    ax[1, 0].set(title="|true energy - E_0| of predicted states [J] (mean)", xlabel="t [s]")
    ax[1, 1].set(title="example: shoulder angle q1 [rad]", xlabel="t [s]")
    for a_ in ax.flat:
        a_.legend(fontsize=7)
        a_.grid(alpha=0.3)
    fig.suptitle("H_phi fitted to the MuJoCo acrobot (Euler-trained), 100-step rollouts, Δt = 0.1")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--iters", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--forms", nargs="+", default=["general", "separable"], choices=["general", "separable"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    iters = args.iters or (150 if args.quick else 2000)
    n_train, n_eval = (32, 8) if args.quick else (192, 32)

    sim = Acrobot()
    t0 = time.perf_counter()
    train_a = dataset(sim, n_train, 50, True, rng)
    train_p = dataset(sim, n_train // 2, 50, False, rng)
    test_p = dataset(sim, n_eval, 100, False, rng)
    test_a = dataset(sim, n_eval, 100, True, rng)
    t_data = time.perf_counter() - t0
    gt_drift = float(np.max(np.abs(test_p[3] - test_p[3][:, :1]) / np.abs(test_p[3][:, :1])))

    q = np.concatenate([train_a[0], train_p[0]])
    p = np.concatenate([train_a[1], train_p[1]])
    u = np.concatenate([train_a[2], train_p[2]])
    scale_q, scale_p = float(q.std()), float(p.std())     # one scalar each: stays canonical

    results, fit_info = {}, {}
    for form in args.forms:
        torch.manual_seed(args.seed)
        model = Model(separable=form == "separable")
        log, secs = fit(model, q / scale_q, p / scale_p, u, iters, 256, max(1, iters // 10), args.seed)
        with torch.no_grad():
            h0 = model.H(to_slots(test_p[0][:, 0] / scale_q), to_slots(test_p[1][:, 0] / scale_p))
        hscale = float(h0.std())   # spread of H_phi over initial states: σ_H's natural unit
        results[form] = {"passive": evaluate(model, sim, test_p, scale_q, scale_p, hscale),
                         "actuated": evaluate(model, sim, test_a, scale_q, scale_p, hscale)}
        fit_info[form] = {"train_seconds": round(secs, 1), "loss_log": log,
                          "H_phi_spread_over_initial_states": hscale}
        r = results[form]
        print(f"[{form}] fit {secs:.0f}s, final loss {log[-1][1]:.3g}")
        for m in METHODS:
            print(f"  {m:17s} MSE passive {r['passive'][m]['mse']:.4f}  actuated {r['actuated'][m]['mse']:.4f}"
                  f"  σ_H {r['passive'][m]['sigma_H']:.4f} (rel {r['passive'][m]['sigma_H_rel']:.4f})"
                  f"  true-E std {r['passive'][m]['true_energy_std_J']:.3f} J")

    true_e_std = float(test_p[3].std(1).mean())
    summary = {
        "system": "dm_control acrobot, damping 0, RK4 2 ms, sampled every 20 ms = one latent step dt=0.1",
        "ground_truth_max_rel_energy_drift": gt_drift,
        "ground_truth_true_energy_std_J": true_e_std,
        "energy_range_J": [float(test_p[3].min()), float(test_p[3].max())],
        "rest_energy_J": float(sim.energy(np.zeros(2), np.zeros(2))),
        "mean_passive_energy_above_rest_J": float((test_p[3][:, 0] - sim.energy(np.zeros(2), np.zeros(2))).mean()),
        "scales": {"q": scale_q, "p": scale_p},
        "train": {"iters": iters, "batch": 256, "transitions": int(u.size), "loss": "one-step Euler, create_graph"},
        "eval": {"trajectories": n_eval, "horizon": 100},
        "fit": fit_info,
        "results": {f: {k: {m: {kk: vv for kk, vv in v.items() if not isinstance(vv, (list, dict))}
                            for m, v in res.items()} for k, res in r.items()}
                    for f, r in results.items()},
        "seconds_data": round(t_data, 1),
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__, "mujoco": mujoco.__version__, "threads": 1,
        "load_average_1min_at_end": os.getloadavg()[0],
    }
    print(f"ground truth: max relative energy drift {gt_drift:.2e}; data {t_data:.1f}s")
    if args.quick or len(args.forms) < 2:
        return
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "hamiltonian_fit.json").write_text(json.dumps(summary, indent=1))
    plot(results, {"q": test_p[0][0].tolist()}, RESULTS / "hamiltonian_fit.png")
    print("wrote", RESULTS / "hamiltonian_fit.json", RESULTS / "hamiltonian_fit.png")


if __name__ == "__main__":
    main()
