"""Table 10 (§10): Euler vs leapfrog at inference, pre-trained DreamSAC on Acrobot.

Two parts, both with the usual resume rule:

1. one evaluator job per seed of the table's seeds that pre-trains a model: ``dreamsac``
   on ``OOD/AcrobotSwingup-Train-v0`` under ``zeroshot-a`` (each seed is one model);
2. one measurement job per model (its config hash covers the model job's key, not the
   job's directory: a moved checkout keeps its measurements): it loads the job's last
   good checkpoint, records ``episodes`` rollouts of ``horizon + 1`` frames from the env
   (random actions for the prediction MSE, zero actions for the energy drift) and asks
   the agent, once per integrator, for ``integrator_report(frames, actions, integrator,
   horizon)`` → ``{"mse": ..., "sigma_h": ...}``: the open-loop prediction MSE of the
   frames over the horizon from the first posterior state, and σ_H, the standard
   deviation of H_φ(z_t) along the model's own zero-action rollout. An agent may provide
   that method itself; otherwise :func:`integrator_report` here computes it from the
   DreamSAC world model (``wm.embed``, ``wm.dynamics.observe`` / ``img_step(...,
   integrator)`` / ``energy`` / ``feat``, ``wm.decoder``), in the model's image scale
   (obs/255 − 0.5).

Cells: mean over models (seeds) with a 95 % stratified-bootstrap interval (at most the
range of the models with fewer than 5 seeds; the header says so).
"""
from __future__ import annotations

import json
import os
from typing import Any, Mapping

from ood_suite.evaluator.runner import job_dir

from leaderboard import render as R
from leaderboard import stats as S
from leaderboard.common import Context, paper_lookup
from leaderboard.grid import Cell, Measurement, agent_class, agent_unavailable

NAME = "table10"
TITLE = "Table 10 — inference integrator on Acrobot (H = 100): prediction MSE and σ_H"
AGENT = "dreamsac"
ENV = "OOD/AcrobotSwingup-Train-v0"
INTEGRATORS = (("Euler", "euler"), ("Leapfrog", "leapfrog"))
METRICS = (("Prediction MSE (H=100)", "mse"), ("Energy drift sigma_H", "sigma_h"))
HORIZON = 100
EPISODES = {"smoke": 2, "cpu": 8, "paper": 16}
HOOK = "integrator_report"


def cells(ctx: Context) -> list[Cell]:
    # the reward-free pretrained model: adaptation A would not change the world model
    # (it freezes p_phi and q_phi), so the job stops after pretraining
    return [Cell("model", "pretrained", AGENT, ENV, "zeroshot-a", (("adapt_steps", 0),))]


def _blocked(rc, ctx: Context, job) -> str | None:
    why = agent_unavailable(AGENT)
    if why:
        return why
    cls = agent_class(AGENT)
    if not hasattr(cls, HOOK) and not hasattr(cls, "build_world_model"):
        return f"the {AGENT} agent has neither {HOOK}() nor a world model to read"
    row = ctx.store.get(job.key)
    if row is None or row["status"] != "done":
        return "its pre-trained model job is not done"
    return None


def measurements(ctx: Context, resolved) -> list[Measurement]:
    rc = resolved[0]
    if rc.reason:
        return [Measurement(NAME, f"integrators-s{s}", "leaderboard.table10:measure",
                            ctx.budget, s, {}, (), rc.reason) for s in ctx.seeds]
    out = []
    for job in rc.jobs:
        cfg = {"job_key": job.key_str, "env": ENV, "horizon": HORIZON,
               "episodes": EPISODES.get(ctx.budget, 2), "seed": job.request.seed,
               "integrators": [k for _, k in INTEGRATORS]}
        where = {"job_dir": os.path.abspath(job_dir(ctx.runs_dir, job))}
        out.append(Measurement(NAME, f"integrators-s{job.request.seed}",
                               "leaderboard.table10:measure", ctx.budget, job.request.seed,
                               cfg, (AGENT,), _blocked(rc, ctx, job), where))
    return out


def measure(config: Mapping[str, Any]) -> dict[str, Any]:
    import gymnasium as gym
    import numpy as np
    import ood_suite  # noqa: F401
    from ood_suite.evaluator import EVALUATE, protocols as P
    from ood_suite.evaluator.checkpoint import Checkpoints
    with open(os.path.join(config["job_dir"], "job.json")) as f:
        job = P.Job.from_dict(json.load(f))
    found = Checkpoints(os.path.join(config["job_dir"], "ckpt"), config["job_dir"]).latest_good()
    if found is None:
        raise RuntimeError(f"no good checkpoint in {config['job_dir']}")
    # the env exactly as the model job built it (image size, action repeat, obs mode)
    from ood_suite.evaluator.runner import env_kwargs_for
    env = gym.make(config["env"], **env_kwargs_for(config["env"], job.config, job.request.env_id))
    h, n = int(config["horizon"]), int(config["episodes"])
    rng = np.random.default_rng(int(config["seed"]))
    agent = agent_class(AGENT)(env.observation_space, env.action_space, dict(job.config),
                               int(config["seed"]))
    agent.load(os.path.join(found[0], "agent"))
    agent.begin_phase(EVALUATE, episodes=n, env_id=config["env"], num_envs=1)
    rolls = {}
    for kind in ("random", "zero"):
        frames, actions = [], []
        for e in range(n):
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
            fs, acts = [obs], []
            for _ in range(h):
                a = (rng.uniform(-1, 1, env.action_space.shape) if kind == "random"
                     else np.zeros(env.action_space.shape)).astype(np.float32)
                obs, *_ = env.step(a)
                fs.append(obs)
                acts.append(a)
            frames.append(np.stack(fs))
            actions.append(np.stack(acts))
        rolls[kind] = (np.stack(frames), np.stack(actions))
    env.close()
    out = {}
    report = (getattr(agent, HOOK) if hasattr(agent, HOOK)
              else lambda f, a, **kw: integrator_report(agent, f, a, **kw))
    curves = {}
    for integ in config["integrators"]:
        rand = report(*rolls["random"], integrator=integ, horizon=h)
        zero = report(*rolls["zero"], integrator=integ, horizon=h)
        out[integ] = {"mse": float(rand["mse"]), "sigma_h": float(zero["sigma_h"])}
        if "energy" in rand and "energy" in zero:     # Figure 3b: the first rollout of each
            curves[integ] = {"zero": zero["energy"], "random": rand["energy"]}
    return {"checkpoint": os.path.basename(found[0]), **out, "energy_curves": curves}


def integrator_report(agent, frames, actions, *, integrator: str, horizon: int
                      ) -> dict[str, float]:
    """Open-loop prediction MSE over ``horizon`` steps from the first frame's posterior,
    σ_H (std over time of H_φ along the rollout, mean over rollouts) and ``energy``, H_φ
    along the first rollout (``horizon + 1`` values, for Figure 3b)."""
    import numpy as np
    import torch
    from agents.dreamer.world_model import model_image
    wm = agent.wm
    dev = next(wm.parameters()).device
    img = model_image(torch.as_tensor(np.asarray(frames), device=dev))
    act = torch.as_tensor(np.asarray(actions), dtype=torch.float32, device=dev)
    n = img.shape[0]
    # no_grad: a measurement, nothing backpropagates (the integrators switch grad mode
    # on locally for H_phi's derivatives, and build no graph of them)
    with torch.no_grad():
        embed = wm.embed(img[:, 0]).detach()
        # the posterior mean, not a sample: every integrator starts from the same state
        state = wm.dynamics.obs_step(wm.dynamics.initial(n), torch.zeros_like(act[:, 0]),
                                     embed, torch.ones(n, dtype=torch.bool, device=dev),
                                     sample=False)
        state = {k: v.detach() for k, v in state.items()}
        errs, energies = [], [wm.dynamics.energy(state).detach().reshape(n)]
        for t in range(horizon):
            state = wm.dynamics.img_step(state, act[:, t], integrator)
            # tensors only: a leapfrog step also returns its cache (recomputed if dropped)
            state = {k: v.detach() for k, v in state.items() if isinstance(v, torch.Tensor)}
            pred = wm.decoder(wm.dynamics.feat(state)).detach()
            errs.append(((pred - img[:, t + 1]) ** 2).mean().item())
            energies.append(wm.dynamics.energy(state).detach().reshape(n))
    e = torch.stack(energies, 1)
    return {"mse": float(np.mean(errs)), "sigma_h": float(e.std(1).mean().item()),
            "energy": [float(v) for v in e[0]]}


def render(ctx: Context, resolved, measurements_: list[Measurement]) -> R.TableOutput:
    vals: dict = {(m, i): [] for _, m in METRICS for _, i in INTEGRATORS}
    reasons, curves = [], {}
    for meas in measurements_:
        why = meas.unavailable()
        row = None if why else ctx.mstore.get(meas.key)
        if why:
            reasons.append(why)
        elif row is None or row["status"] != "done":
            reasons.append("not measured yet" if row is None else
                           f"measurement {row['status']}: "
                           f"{str(row.get('error') or '').strip()[-160:]}")
        else:
            for _, i in INTEGRATORS:
                for _, m in METRICS:
                    vals[(m, i)].append(row["result"][i][m])
            if not curves and row["result"].get("energy_curves"):
                curves = {"seed": meas.seed, "by_integrator": row["result"]["energy_curves"]}
    reason = "; ".join(sorted(set(reasons))) or None
    headers = ["metric"]
    for lab, _ in INTEGRATORS:
        headers += [f"{lab} inference (ours)", f"{lab} (paper: Table 10)"]
    body, labels, ours, paper = [], [], [], []
    for mlab, m in METRICS:
        line = [mlab + " (↓)"]
        for ilab, i in INTEGRATORS:
            est = S.cell_estimate(vals[(m, i)], reps=ctx.reps)
            txt = R.fmt_est(est, ".3g", missing_reason=reason, expected_n=len(ctx.seeds))
            if est is not None and reason:     # some models measured: say why not the rest
                txt += f" (others: {reason})"
            line.append(txt)
            e = paper_lookup(NAME, row=mlab, col=ilab)
            line.append(R.fmt_paper(e))
            labels.append(f"{mlab} {ilab}")
            ours.append(est)
            paper.append(e["value"] if e else None)
        body.append(line)
    notes = [f"Measurement jobs: one pre-trained `{AGENT}` model per seed "
             f"(`{ENV}`, zeroshot-a stopped after the reward-free pretraining: "
             f"adapt_steps=0), {EPISODES.get(ctx.budget, 2)} rollouts of H = "
             f"{HORIZON} steps per measurement; interval over models. Units: the MSE is "
             f"per pixel on the model's image scale (obs/255 − 0.5); σ_H is in the units of "
             f"the learned H_φ, which has no fixed scale — compare the two integrators "
             f"within a row, not our numbers with the paper's."]
    md = (R.header(TITLE, ctx.budget, ctx.seeds, notes, ctx.overrides) + "\n"
          + R.markdown_table(headers, body))
    figs = [R.bar_figure(ctx.fig(f"{NAME}.png"), f"{TITLE} (budget {ctx.budget})", labels,
                         ours, paper, ylabel="value (lower is better)",
                         paper_label="paper: Table 10", ours_label=R.ours_label(len(ctx.seeds)))]
    if curves:
        figs.append(energy_figure(ctx.fig(f"{NAME}_fig3b.png"), curves, ctx.budget))
        md += ("\n\nFigure 3b (second figure): H_φ along one zero-action and one random-action "
               f"open-loop rollout of the model of training seed {curves['seed']}, per integrator.\n")
    return R.TableOutput(NAME, md + "\n", figs, {"reason": reason})


def energy_figure(path: str, curves: Mapping[str, Any], budget: str) -> str:
    """The paper's Figure 3b: H_φ(z_t) along a zero-action and a random-action rollout."""
    plt = R._plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), dpi=120, sharey=False)
    styles = {"leapfrog": "-", "euler": "--"}
    for ax, kind in zip(axes, ("zero", "random")):
        for integ, c in curves["by_integrator"].items():
            h = c[kind]
            ax.plot(range(len(h)), h, styles.get(integ, ":"), label=integ)
        ax.set_title(f"{kind}-action rollout")
        ax.set_xlabel("imagined step t")
        ax.set_ylabel("H_φ(z_t)")
        ax.legend(fontsize=8)
    fig.suptitle(f"Figure 3b — H_φ along open-loop rollouts, AcrobotSwingup, budget "
                 f"{budget}, seed {curves['seed']}", fontsize=9)
    return R.save_figure(fig, path, dpi=120)
