"""DreamerV3 agents for the evaluator: the backbone plus pluggable reward streams.

Registered (``ood_suite.agents`` entry points): ``dreamerv3`` (extrinsic reward only;
under the oracle protocol, trained from scratch on the target, it is the oracle; the
alias ``oracle`` is the same agent), ``dreamerv3-rnd``, ``dreamerv3-icm``,
``dreamerv3-p2e`` (the exploration baselines of supplementary §9.2, on the same backbone
and the same latent features).

Phases (``begin_phase``):

- ``pretrain`` — reward-free. The world model learns from pixels (no reward loss); the
  actor learns in imagination from the intrinsic streams only (each with its own critic
  and return normaliser). Plain ``dreamerv3`` has no intrinsic stream: it trains its world
  model and keeps its initial (random, std ≈ 0.9) policy.
- ``adapt_a`` — in-distribution adaptation (Opt A): the world model is frozen, actor and
  critics are re-initialised and trained on the extrinsic reward.
- ``adapt_b`` — OOD adaptation (Opt B): the encoder (CNN and the posterior path of the
  dynamics) is frozen; the rest of the world model (dynamics, decoder, continue head) is
  fine-tuned at 1e-5; actor and critics are re-initialised and trained on the extrinsic
  reward.
- ``scratch`` — plain DreamerV3 on the extrinsic reward (the oracle protocol).
  Intrinsic streams keep weight ``scratch_intr_weight`` (0 by default).
- ``evaluate`` — no learning (``train`` returns ``{}``). Mode "eval" is deterministic:
  the posterior's mode and the actor's mode (DreamerV3 samples the latent even in eval;
  the evaluator's contract asks for a deterministic policy). Mode "explore" samples both.

The reward head after reward-free pretraining (a decision, documented): pretraining has
no reward, so the reward head is untrained (its zero-initialised output predicts 0) and a
frozen world model could not tell the actor anything about the task. In both adaptation
options the reward head therefore keeps learning at ``lr_model`` on the adaptation data,
from the frozen (stop-gradient) features in Opt A, alongside the fine-tuned dynamics in
Opt B. Nothing else of a frozen part moves.
"""
from __future__ import annotations

import zlib
from typing import Any, Callable, Mapping

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
from torch.profiler import record_function

from ood_suite.evaluator.agent import (ADAPT_A, ADAPT_B, EVALUATE, PRETRAIN, SCRATCH,
                                       Agent)
from ood_suite.evaluator.budgets import AGENT_FIELDS

from .behavior import Behavior
from .config import BUDGETS, resolve_config
from .rssm import detach_state, flatten_state
from .runtime import autocast, resolve_device
from .streams import Imagined, ReplayContext, RewardStream
from .world_model import WorldModel, model_image, preprocess

__all__ = ["DreamerAgent", "host_metrics", "DreamerV3", "DreamerV3RND", "DreamerV3ICM", "DreamerV3P2E",
           "Oracle", "STREAMS", "register_stream"]


def _make_rnd(agent: "DreamerAgent") -> RewardStream:
    from agents.explore import RND
    return RND(agent.image_shape, agent.wm.dynamics.feat_dim, agent.cfg)


def _make_icm(agent: "DreamerAgent") -> RewardStream:
    from agents.explore import ICM
    return ICM(agent.wm.dynamics.feat_dim, agent.action_dim, agent.cfg)


def _make_p2e(agent: "DreamerAgent") -> RewardStream:
    from agents.explore import Plan2Explore
    dyn = agent.wm.dynamics
    probe = dyn.initial(1)
    return Plan2Explore(dyn.deter(probe).shape[-1], dyn.stoch(probe).shape[-1],
                        agent.action_dim, agent.cfg)


#: name → factory(agent) of the reward streams that ``config["streams"]`` can name.
STREAMS: dict[str, Callable[["DreamerAgent"], RewardStream]] = {
    "rnd": _make_rnd, "icm": _make_icm, "p2e": _make_p2e,
}


def register_stream(name: str, factory: Callable[["DreamerAgent"], RewardStream]) -> None:
    """Make a new reward stream nameable in ``config["streams"]`` (e.g. DreamSAC's |ΔH|)."""
    STREAMS[name] = factory


def _image_shape(space: gym.Space) -> tuple[int, int, int]:
    if isinstance(space, gym.spaces.Dict):
        space = space.spaces.get("pixels", space.spaces.get("image"))
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 3:
        raise ValueError(f"DreamerV3 needs pixel observations [H, W, C], got {space}")
    return tuple(int(d) for d in space.shape)  # type: ignore[return-value]


def _pixels(obs: Any) -> np.ndarray:
    if isinstance(obs, Mapping):
        obs = obs.get("pixels", obs.get("image"))
    return np.asarray(obs)


class DreamerAgent(Agent):
    """DreamerV3 (2023) with a list of intrinsic reward streams (see the module docstring)."""

    name = "dreamerv3"
    obs_mode = "pixels"
    needs_replay = True
    # part of every stored result's key. 2: imagined continue = the head's mode.
    version = "2"
    #: intrinsic streams of this agent class (names in :data:`STREAMS`)
    default_streams: tuple[str, ...] = ()
    #: the behaviour learner class and the config resolver (a variant plugs its own)
    behavior_class = Behavior
    resolve_config = staticmethod(resolve_config)

    @classmethod
    def default_config(cls, budget: str) -> dict[str, Any]:
        """The preset's config, less the budget's agent fields (learning rates, clip): the
        budget sets those, and the config resolved from the job's (``resolve_config``)
        reads them."""
        if budget not in BUDGETS:
            raise ValueError(f"unknown budget {budget!r}; expected one of {sorted(BUDGETS)}")
        return {k: v for k, v in cls.resolve_config(None, budget).items()
                if k not in AGENT_FIELDS}

    @classmethod
    def prepare_config(cls, config: Mapping[str, Any]) -> dict[str, Any]:
        """The job's config, unchanged, once ``resolve_config`` accepts it: a bad value
        (``--set max_std=0.05``, ``deter="256"``) is then a usage error while the grid is
        planned, not a failed job after others have run."""
        cls.resolve_config(config)
        return dict(config)

    def __init__(self, observation_space: gym.Space, action_space: gym.spaces.Box,
                 config: Mapping[str, Any] | None = None, seed: int = 0):
        cfg = self.resolve_config(config)
        super().__init__(observation_space, action_space, cfg, seed)
        self.cfg = cfg
        if cfg["threads"]:
            torch.set_num_threads(int(cfg["threads"]))
        self.device = resolve_device(cfg["device"])
        self.precision = cfg["precision"]
        autocast(self.device, self.precision)     # an unknown precision fails here, not later
        self.image_shape = _image_shape(observation_space)
        if not isinstance(action_space, gym.spaces.Box):
            raise ValueError(f"{type(self).__name__} supports continuous (Box) actions only")
        self.action_dim = int(np.prod(action_space.shape))
        self.updates = 0
        self._behavior_phase: str | None = None
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(int(seed))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            self.wm = self.build_world_model().to(self.device)
            names = cfg["streams"] if cfg["streams"] is not None else self.stream_names()
            self.streams = nn.ModuleList([self.build_stream(n) for n in names]).to(self.device)
            self.behavior = self.behavior_class(self.wm.dynamics.feat_dim, self.action_dim,
                                                ["extr"] + [s.name for s in self.streams],
                                                cfg).to(self.device)
        self.wm_opt = self._make_wm_opt()
        self._share_generator()

    # -- construction hooks (DreamSAC overrides these) ----------------------------------
    def stream_names(self) -> tuple[str, ...]:
        """Intrinsic streams when ``config["streams"]`` is None."""
        return self.default_streams

    def build_world_model(self) -> WorldModel:
        """The world model; override to pass another ``dynamics``/``encoder``/``extra_losses``."""
        return WorldModel(self.image_shape, self.action_dim, self.cfg)

    def build_stream(self, name: str) -> RewardStream:
        if name == "extr":
            raise ValueError("'extr' is the built-in extrinsic stream")
        if name not in STREAMS:
            raise ValueError(f"unknown reward stream {name!r}; known: {sorted(STREAMS)}")
        return STREAMS[name](self)

    def _make_wm_opt(self) -> torch.optim.Optimizer:
        groups = self.wm.param_groups()
        return torch.optim.Adam(
            [{"params": groups[k], "name": k, "lr": self.cfg["lr_world_model"]}
             for k in ("encoder", "dynamics", "reward")],
            lr=self.cfg["lr_world_model"], eps=self.cfg["eps_model"], fused=True)

    def _share_generator(self) -> None:
        for module in (self.wm, self.behavior, self.streams):
            for m in module.modules():
                if hasattr(m, "generator"):
                    m.generator = self.generator

    # -- phases ------------------------------------------------------------------------
    def stream_weights(self) -> dict[str, float]:
        """Weight of every reward stream in the current phase (override to anneal)."""
        cfg = self.cfg
        phase = self.phase or SCRATCH
        intr = {s.name: float(cfg["stream_weights"].get(s.name, cfg["intr_weight"]))
                for s in self.streams}
        if phase == PRETRAIN:
            return {"extr": 0.0, **intr}
        if phase in (ADAPT_A, ADAPT_B):
            return {"extr": float(cfg["extr_weight"]), **{k: 0.0 for k in intr}}
        if phase == SCRATCH:
            scale = float(cfg["scratch_intr_weight"])
            return {"extr": float(cfg["extr_weight"]), **{k: scale * w for k, w in intr.items()}}
        return {k: 0.0 for k in ["extr", *intr]}

    def begin_phase(self, phase: str, **info: Any) -> None:
        super().begin_phase(phase, **info)
        if (phase in (ADAPT_A, ADAPT_B) and self.cfg["reinit_behavior_on_adapt"]
                and self._behavior_phase != phase):
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(self.seed) * 1000 + zlib.crc32(phase.encode()) % 1000)
                self.behavior.reset()
                self.behavior.to(self.device)
            self._share_generator()
        if phase != EVALUATE:
            self._behavior_phase = phase
        self._apply_freezing()

    def resume_phase(self, phase: str, **info: Any) -> None:
        """After :meth:`load` of a mid-phase checkpoint: keep every loaded network."""
        super().resume_phase(phase, **info)
        if phase != EVALUATE:
            self._behavior_phase = phase
        self._apply_freezing()

    def _apply_freezing(self) -> None:
        phase = self.phase or SCRATCH
        groups = self.wm.param_groups()
        train = {"encoder": True, "dynamics": True, "reward": True}
        lrs = {"encoder": self.cfg["lr_world_model"], "dynamics": self.cfg["lr_world_model"],
               "reward": self.cfg["lr_world_model"]}
        if phase == ADAPT_A:
            train.update(encoder=False, dynamics=False)
        elif phase == ADAPT_B:
            train.update(encoder=False)
            lrs["dynamics"] = self.cfg["lr_dynamics_finetune"]
        for name, params in groups.items():
            for p in params:
                p.requires_grad_(train[name])
        for group in self.wm_opt.param_groups:
            group["lr"] = lrs[group["name"]] if train[group["name"]] else 0.0

    # -- acting ------------------------------------------------------------------------
    def initial_state(self, batch_size: int) -> Any:
        with torch.no_grad():
            latent = self.wm.dynamics.initial(batch_size)
        return {"latent": {k: v.clone() for k, v in latent.items()},
                "action": torch.zeros(batch_size, self.action_dim, device=self.device)}

    @torch.no_grad()
    def policy(self, obs: Any, is_first: np.ndarray, state: Any, mode: str
               ) -> tuple[np.ndarray, Any]:
        pixels = _pixels(obs)
        if pixels.ndim == 3:
            pixels = pixels[None]
        b = pixels.shape[0]
        if state is None:
            state = self.initial_state(b)
        image = model_image(torch.as_tensor(pixels, device=self.device))
        first = torch.as_tensor(np.asarray(is_first, dtype=bool).reshape(b), device=self.device)
        embed = self.wm.embed(image)
        explore = mode == "explore"
        # "eval" is a deterministic function of the observations: posterior mode, actor mode
        latent = self.wm.dynamics.obs_step(state["latent"], state["action"], embed, first,
                                           sample=explore)
        feat = self.wm.dynamics.feat(latent)
        action = self.behavior.act(feat, explore=explore).clamp(-1.0, 1.0)
        out = action.cpu().numpy().astype(np.float32)
        out = out.reshape(b, *self.action_space.shape)
        return out, {"latent": latent, "action": action}

    # -- learning ----------------------------------------------------------------------
    def train(self, batch: Mapping[str, np.ndarray]) -> dict[str, float]:
        """One update. Its metrics stay on the device until the update is done: one host
        synchronisation per call (:func:`host_metrics`), none inside the update."""
        phase = self.phase or SCRATCH
        if phase == EVALUATE:
            return {}
        with autocast(self.device, self.precision):
            metrics = self._update(batch, phase)
        return host_metrics(metrics)

    def _update(self, batch: Mapping[str, np.ndarray], phase: str) -> dict[str, Any]:
        data = preprocess(batch, self.device)
        needs_reward = phase in (ADAPT_A, ADAPT_B, SCRATCH)
        if needs_reward and "reward" not in data:
            raise ValueError(f"phase {phase!r} trains on the extrinsic reward, "
                             "but the batch has no 'reward'")
        if phase == PRETRAIN:
            data.pop("reward", None)      # reward-free, whatever the batch carries
        metrics: dict[str, Any] = {}
        with record_function("dreamer/world_model"):
            post = self._train_world_model(data, phase, metrics)
        post = detach_state(post)
        feat = self.wm.dynamics.feat(post)
        weights = self.stream_weights()
        ctx = ReplayContext(image=data["image"], action=data["action"],
                            is_first=data["is_first"], post=post, feat=feat,
                            dynamics=self.wm.dynamics, step=self.updates)
        for stream in self.streams:
            if weights.get(stream.name, 0.0) > 0:
                with record_function(f"dreamer/stream_{stream.name}"):
                    metrics.update(stream.update(ctx))
        with record_function("dreamer/behavior"):
            metrics.update(self._train_behavior(post, data["cont"], weights))
        self.updates += 1
        return metrics

    def _train_world_model(self, data: dict, phase: str, metrics: dict) -> dict:
        clip = self.cfg["grad_clip"]
        if phase == ADAPT_A:
            with torch.no_grad():
                post, _, _ = self.wm.observe(data)
            feat = self.wm.dynamics.feat(post)
            loss = self.wm.reward_loss(feat, data["reward"]).mean()
            params = self.wm.param_groups()["reward"]
            metrics["reward_loss"] = loss.detach()
        else:
            embed = None
            if phase == ADAPT_B:
                with torch.no_grad():
                    embed = self.wm.embed(data["image"])
            loss, post, wm_metrics = self.wm.loss(data, embed)
            metrics.update(wm_metrics)
            params = [p for p in self.wm.parameters() if p.requires_grad]
        self.wm_opt.zero_grad(set_to_none=True)
        loss.backward()
        metrics["model_grad_norm"] = nn.utils.clip_grad_norm_(params, clip)
        self.wm_opt.step()
        return post

    def _train_behavior(self, post: dict, cont: torch.Tensor, weights: dict
                        ) -> dict[str, float]:
        if not any(w > 0 for w in weights.values()):
            return {}
        start = flatten_state(post)
        start_cont = cont.reshape(-1)
        n = start_cont.shape[0]
        k = self.cfg["imag_starts"]
        if k and k < n:
            idx = torch.randperm(n, generator=self.generator, device=self.device)[:k]
            start = {key: v[idx] for key, v in start.items()}
            start_cont = start_cont[idx]
        rewards: dict[str, Callable] = {"extr": lambda traj: self.wm.reward(traj.feat[1:])}
        for stream in self.streams:
            rewards[stream.name] = stream.reward
        dyn = self.wm.dynamics

        def make_traj(t: dict) -> Imagined:
            return Imagined(state=t["state"], feat=t["feat"], action=t["action"], dynamics=dyn)

        return self.behavior.update(self.wm, start, start_cont, rewards, weights, make_traj,
                                    self.actor_regularizer)

    def actor_regularizer(self, traj: Imagined) -> torch.Tensor | None:
        """Extra actor loss on the imagined trajectory (None: none); DreamSAC overrides it
        with its action smoothness λ_s‖a_t - a_{t-1}‖²."""
        return None

    # -- checkpoints -------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "format": 1, "name": self.name, "config": self.cfg, "seed": self.seed,
            "phase": self.phase, "behavior_phase": self._behavior_phase,
            "updates": self.updates,
            "wm": self.wm.state_dict(), "wm_opt": self.wm_opt.state_dict(),
            "behavior": self.behavior.state_dict(),
            "actor_opt": self.behavior.actor_opt.state_dict(),
            "critic_opt": self.behavior.critic_opt.state_dict(),
            "streams": {s.name: {"module": s.state_dict(),
                                 "opts": {k: o.state_dict() for k, o in s.optimizers().items()},
                                 "extra": s.extra_state()} for s in self.streams},
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("format") != 1:
            raise ValueError("not a DreamerV3 checkpoint of format 1")
        self.wm.load_state_dict(state["wm"])
        self.behavior.load_state_dict(state["behavior"])
        self.behavior.actor_opt.load_state_dict(state["actor_opt"])
        self.behavior.critic_opt.load_state_dict(state["critic_opt"])
        for s in self.streams:
            saved = state["streams"][s.name]
            s.load_state_dict(saved["module"])
            for k, o in s.optimizers().items():
                o.load_state_dict(saved["opts"][k])
            s.load_extra_state(saved["extra"])
        self.phase = state["phase"]
        self._behavior_phase = state["behavior_phase"]
        self.updates = int(state["updates"])
        self._apply_freezing()
        # after freezing (which rewrites the lr of the groups) restore the optimiser
        self.wm_opt.load_state_dict(state["wm_opt"])
        self.generator.set_state(state["generator"].cpu())

    def save(self, path: str) -> None:
        torch.save(self.state_dict(), path)

    def load(self, path: str) -> None:
        # on the CPU: modules and optimisers copy their tensors to the device themselves,
        # and a generator's state must stay a CPU byte tensor. weights_only: a checkpoint
        # is data (tensors, numbers, strings), never code run by whoever loads it.
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:
            why = " ".join(str(e).split())[:300]
            raise ValueError(f"{path}: not a loadable {type(self).__name__} checkpoint "
                             f"({type(e).__name__}: {why})") from None
        self.load_state_dict(state)


def host_metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    """Metrics (tensors or numbers) → floats, with one device-to-host copy for all.

    Each tensor goes through float64, so a value is exactly what ``float(t)`` gives."""
    keys = [k for k, v in metrics.items() if isinstance(v, torch.Tensor)]
    out = {k: float(v) for k, v in metrics.items() if k not in keys}
    if keys:
        values = torch.stack([metrics[k].detach().reshape(()).to(torch.float64)
                              for k in keys]).tolist()
        out.update(zip(keys, values))
    return {k: out[k] for k in metrics}


class DreamerV3(DreamerAgent):
    """Plain DreamerV3: extrinsic reward only (the oracle under the oracle protocol)."""
    name = "dreamerv3"


class Oracle(DreamerV3):
    """``--agent oracle``: DreamerV3, run by default under the oracle protocol."""
    name = "oracle"
    default_protocol = "oracle"


class DreamerV3RND(DreamerAgent):
    """DreamerV3 + RND: reward-free pretraining on random network distillation of pixels."""
    name = "dreamerv3-rnd"
    default_streams = ("rnd",)


class DreamerV3ICM(DreamerAgent):
    """DreamerV3 + ICM: pretraining on the forward-model error in the latent features."""
    name = "dreamerv3-icm"
    default_streams = ("icm",)


class DreamerV3P2E(DreamerAgent):
    """DreamerV3 + Plan2Explore: pretraining on the disagreement of a latent ensemble."""
    name = "dreamerv3-p2e"
    default_streams = ("p2e",)
