"""Policy weights: the acting part of a trained DreamerV3-family agent, in one safe file.

A full checkpoint (``DreamerAgent.state_dict()``, as the evaluator saves it) holds the
whole learner: world model with decoder and heads, critics, optimisers, generators. To
*act*, an agent needs only three modules — the image encoder, the RSSM (the GRU and the
posterior path filter the observations; its prior path gives the initial state) and the
actor. :func:`export_policy` writes those, with the config that rebuilds them and a
provenance record, to a file that :func:`load_policy` reads back with
``torch.load(..., weights_only=True)`` only: loading never runs pickled code.

File layout (a plain dict of str / int / float / list / dict / tensors)::

    {"format": "ood-suite/dreamer-policy", "format_version": 1,
     "spec": {"image_shape": [H, W, C], "action_shape": [...], "dtype": "float32",
              "config": {the size keys of agents.dreamer.config}},
     "provenance": {"agent", "agent_version", "env", "budget", "seed", "env_steps",
                    "command", "commit", "source_sha256"},
     "encoder": {...}, "dynamics": {...}, "actor": {...}}   # the modules' state_dicts

Every way a file can be unusable — missing, not a torch file, truncated, a foreign
object, another format version, tensors that do not fit the config — raises
:class:`WeightsError`, with a one-line message.

Size: the ``small`` preset's policy on WalkerWalk (6 actions) is 2.41 M parameters,
9.66 MB in float32, under the 10 MB a committed file may take, so float32 is the default.
``dtype="float16"`` halves it but is not exact: the posterior's mode is an argmax over
categorical classes, and rounding can flip it (tests/test_pretrained.py measures both).

Command line (the export of a finished job, with the command and commit that made it)::

    python -m agents.dreamer.weights JOB_DIR_OR_CHECKPOINT OUT.pt \\
        --command "ood-eval --agent oracle ..." --commit GIT_SHA
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
from typing import Any, Mapping

import numpy as np
import torch
import torch.nn as nn

from ood_suite.evaluator.replay import sha256_file

from .behavior import Actor
from .nets import ConvEncoder
from .rssm import RSSM, State
from .world_model import model_image

__all__ = ["FORMAT", "FORMAT_VERSION", "SIZE_KEYS", "WeightsError", "PolicyNet",
           "export_policy", "load_policy", "read_checkpoint", "policy_nbytes"]

FORMAT = "ood-suite/dreamer-policy"
FORMAT_VERSION = 1
#: config keys that fix the three modules' shapes and their acting (nothing else is kept)
SIZE_KEYS = ("depth", "deter", "hidden", "stoch", "classes", "unimix", "units", "layers",
             "actor_min_std", "actor_max_std")
#: checkpoint names whose world model is the stock ConvEncoder + RSSM (DreamSAC is not)
FAMILY = ("dreamerv3", "oracle", "dreamerv3-rnd", "dreamerv3-icm", "dreamerv3-p2e")
MODULES = ("encoder", "dynamics", "actor")
DTYPES = {"float32": torch.float32, "float16": torch.float16}


class WeightsError(ValueError):
    """An unusable policy weights file or checkpoint (always a one-line message)."""


def _one_line(text: str, limit: int = 300) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


class PolicyNet(nn.Module):
    """Encoder → RSSM posterior → actor: DreamerAgent's ``policy`` in ``eval`` mode.

    ``act`` computes what ``DreamerAgent.policy(..., mode="eval")`` computes, op for op
    (posterior mode, actor mode, clamp), so an exported agent acts exactly as the full one.
    """

    def __init__(self, image_shape: tuple[int, int, int], action_dim: int,
                 cfg: Mapping[str, Any]):
        super().__init__()
        h, w, c = image_shape
        if h != w:
            raise WeightsError(f"square images expected, got {tuple(image_shape)}")
        self.encoder = ConvEncoder(int(cfg["depth"]), h, channels=c)
        self.dynamics = RSSM(self.encoder.out_dim, action_dim, deter=int(cfg["deter"]),
                             hidden=int(cfg["hidden"]), stoch=int(cfg["stoch"]),
                             classes=int(cfg["classes"]), unimix=float(cfg["unimix"]))
        self.actor = Actor(self.dynamics.feat_dim, action_dim, int(cfg["units"]),
                           int(cfg["layers"]), float(cfg["actor_min_std"]),
                           float(cfg["actor_max_std"]))
        self.action_dim = action_dim

    @torch.no_grad()
    def initial_state(self, batch_size: int) -> dict[str, Any]:
        latent = self.dynamics.initial(batch_size)
        device = self.dynamics.initial_deter.device
        return {"latent": {k: v.clone() for k, v in latent.items()},
                "action": torch.zeros(batch_size, self.action_dim, device=device)}

    @torch.no_grad()
    def act(self, pixels: torch.Tensor, is_first: torch.Tensor, state: Mapping[str, Any]
            ) -> tuple[torch.Tensor, dict[str, Any]]:
        """uint8 pixels ``[B, H, W, C]``, bool ``is_first [B]`` → actions ``[B, A]``, state."""
        image = model_image(pixels)
        lead = image.shape[:-3]
        embed = self.encoder(image.reshape(-1, *image.shape[-3:])).reshape(*lead, -1)
        latent: State = self.dynamics.obs_step(state["latent"], state["action"], embed,
                                               is_first, sample=False)
        feat = self.dynamics.feat(latent)
        action = self.actor(feat).mode().clamp(-1.0, 1.0)
        return action, {"latent": latent, "action": action}


# -- reading a full checkpoint -------------------------------------------------------------
def _newest_checkpoint(job_dir: str) -> str:
    """The newest checkpoint of a job dir whose agent file matches its manifest. Only that
    file is checked (a finished job has deleted the replay files that mid-stage manifests
    list), and nothing is renamed: unlike ``Checkpoints.latest_good`` this is read-only."""
    root = os.path.join(job_dir, "ckpt")
    names = sorted(n for n in os.listdir(root) if n.startswith("ckpt-")) \
        if os.path.isdir(root) else []
    for name in reversed(names):
        path = os.path.join(root, name)
        try:
            with open(os.path.join(path, "MANIFEST.json")) as f:
                size, sha = json.load(f)["files"]["agent"]
            agent = os.path.join(path, "agent")
            if os.path.getsize(agent) == size and sha256_file(agent) == sha:
                return path
        except (OSError, ValueError, KeyError, TypeError):
            pass
    raise WeightsError(f"{job_dir}: no checkpoint under ckpt/ whose agent file verifies")


def _job_facts(ckpt_dir: str) -> dict[str, Any]:
    """Provenance a job dir records: agent, env, budget, seed, agent version, env steps."""
    facts: dict[str, Any] = {}
    job_file = os.path.join(os.path.dirname(os.path.dirname(ckpt_dir)), "job.json")
    if os.path.isfile(job_file):
        with open(job_file) as f:
            job = json.load(f)
        facts.update(agent=job.get("agent"), env=job.get("env"), budget=job.get("budget"),
                     seed=job.get("seed"))
        m = re.search(r"agent (\S+)", job.get("code_version", ""))
        if m:
            facts["agent_version"] = m.group(1)
    runner = os.path.join(ckpt_dir, "runner.json")
    if os.path.isfile(runner):
        with open(runner) as f:
            rs = json.load(f)
        k = int(rs["stage"])
        done = rs["phases"][:k + 1] if rs["end"] else rs["phases"][:k]
        facts["env_steps"] = int(sum(p["env_steps"] for p in done)
                                 + (0 if rs["end"] else rs["stage_state"]["env_steps"]))
    return facts


def read_checkpoint(source: str) -> tuple[dict[str, Any], dict[str, Any], str]:
    """(state_dict, facts from the job dir, path of the agent file) of a job dir, a
    checkpoint dir or an agent file. Loaded with ``weights_only=True``."""
    if os.path.isdir(source):
        ckpt = source if os.path.isfile(os.path.join(source, "agent")) \
            else _newest_checkpoint(source)
        facts, path = _job_facts(ckpt), os.path.join(ckpt, "agent")
    elif os.path.isfile(source):
        facts, path = {}, source
    else:
        raise WeightsError(f"{source}: no such file or directory")
    state = _torch_load(path)
    if not isinstance(state, Mapping) or state.get("format") != 1 or "wm" not in state:
        raise WeightsError(f"{path}: not a DreamerV3 checkpoint of format 1 "
                           "(DreamerAgent.state_dict())")
    return dict(state), facts, path


def _torch_load(path: str) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise WeightsError(f"{path}: no such file") from None
    except Exception as e:  # truncated zip, foreign pickle, not a torch file at all
        raise WeightsError(f"{path}: not a loadable weights-only torch file "
                           f"({type(e).__name__}: {_one_line(e, 160)})") from None


def _sub_state(state: Mapping[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


# -- export / load -------------------------------------------------------------------------
def export_policy(source: str, out: str, *, command: str, commit: str,
                  dtype: str = "float32", **provenance: Any) -> dict[str, Any]:
    """Write the policy weights of checkpoint ``source`` (job dir, checkpoint dir or
    agent file) to ``out``; returns the header (spec, provenance) and the file size.

    ``provenance`` keys (``agent``, ``agent_version``, ``env``, ``budget``, ``seed``,
    ``env_steps``) override what the job dir records; each must be known one way or the
    other, so the file always says what made it.
    """
    if dtype not in DTYPES:
        raise WeightsError(f"dtype {dtype!r}; expected one of {sorted(DTYPES)}")
    state, facts, path = read_checkpoint(source)
    cfg = state["config"]
    name = state.get("name")
    if name not in FAMILY:
        raise WeightsError(f"{path}: agent {name!r} is not of the DreamerV3 family with the "
                           f"stock encoder and RSSM ({', '.join(FAMILY)})")
    wm, behavior = state["wm"], state["behavior"]
    modules = {"encoder": _sub_state(wm, "encoder."), "dynamics": _sub_state(wm, "dynamics."),
               "actor": _sub_state(behavior, "actor.")}
    head = modules["actor"].get("net.head.weight")
    if head is None:
        raise WeightsError(f"{path}: the checkpoint's actor has no output layer")
    image_shape = _image_shape_of(modules["encoder"])
    action_dim = int(head.shape[0]) // 2      # the actor outputs a mean and a std per action
    prov = {**{"agent": name}, **{k: v for k, v in facts.items() if v is not None},
            **{k: v for k, v in provenance.items() if v is not None}}
    prov.update(command=str(command), commit=str(commit), source_sha256=sha256_file(path))
    missing = [k for k in ("agent", "agent_version", "env", "budget", "seed", "env_steps")
               if k not in prov]
    if missing:
        raise WeightsError(f"{source}: provenance lacks {', '.join(missing)} (not in a job "
                           f"dir: give them as arguments)")
    header = {"format": FORMAT, "format_version": FORMAT_VERSION,
              "spec": {"image_shape": list(image_shape), "action_shape": [action_dim],
                       "dtype": dtype, "config": {k: cfg[k] for k in SIZE_KEYS}},
              "provenance": prov}
    # rebuild and load first: a checkpoint whose tensors do not fit is refused here, not
    # when someone loads the exported file
    net = _build(header, modules, out)
    payload = dict(header)
    for key in MODULES:
        payload[key] = {k: v.detach().to(DTYPES[dtype]).clone()
                        for k, v in getattr(net, key).state_dict().items()}
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    tmp = f"{out}.tmp-{os.getpid()}"
    torch.save(payload, tmp)
    os.replace(tmp, out)
    return {**header, "bytes": os.path.getsize(out)}


def _image_shape_of(encoder_state: Mapping[str, torch.Tensor]) -> tuple[int, int, int]:
    """(H, W, C): C from the first conv, H from the number of stride-2 stages (to 4×4)."""
    convs = sorted(int(k.split(".")[1]) for k in encoder_state if k.endswith(".weight")
                   and encoder_state[k].ndim == 4)
    if not convs:
        raise WeightsError("the checkpoint's encoder has no convolutions")
    channels = int(encoder_state[f"net.{convs[0]}.weight"].shape[1])
    size = 4 * 2 ** len(convs)
    return size, size, channels


def _build(header: Mapping[str, Any], modules: Mapping[str, Mapping[str, torch.Tensor]],
           where: str) -> PolicyNet:
    spec = header["spec"]
    try:
        image_shape = tuple(int(d) for d in spec["image_shape"])
        action_dim = int(np.prod(spec["action_shape"]))
        net = PolicyNet(image_shape, action_dim, spec["config"])  # type: ignore[arg-type]
    except WeightsError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise WeightsError(f"{where}: bad spec ({type(e).__name__}: {_one_line(e, 160)})"
                           ) from None
    for key in MODULES:
        tensors = modules.get(key)
        if not isinstance(tensors, Mapping) or not all(
                isinstance(v, torch.Tensor) and v.is_floating_point() for v in tensors.values()):
            raise WeightsError(f"{where}: {key!r} is not a dict of floating-point tensors")
        try:
            getattr(net, key).load_state_dict({k: v.to(torch.float32) for k, v in
                                               tensors.items()})
        except RuntimeError as e:
            raise WeightsError(f"{where}: the {key} tensors do not fit the config "
                               f"({_one_line(e, 200)})") from None
    return net.eval()


def load_policy(path: str, device: str | torch.device = "cpu"
                ) -> tuple[PolicyNet, dict[str, Any]]:
    """(PolicyNet in float32, eval mode, on ``device``; header with spec and provenance).

    Reads with ``torch.load(..., weights_only=True)``: no pickled code runs.
    """
    obj = _torch_load(path)
    if not isinstance(obj, Mapping) or obj.get("format") != FORMAT:
        raise WeightsError(f"{path}: not an ood-suite policy weights file (no "
                           f"format={FORMAT!r}); export one with agents.dreamer.weights")
    if obj.get("format_version") != FORMAT_VERSION:
        raise WeightsError(f"{path}: format version {obj.get('format_version')!r}; this "
                           f"code reads version {FORMAT_VERSION}")
    for key in ("spec", "provenance"):
        if not isinstance(obj.get(key), Mapping):
            raise WeightsError(f"{path}: no {key!r} record")
    header = {k: obj[k] for k in ("format", "format_version", "spec", "provenance")}
    net = _build(header, obj, path)
    return net.to(device), header


def policy_nbytes(config: Mapping[str, Any], image_shape: tuple[int, int, int],
                  action_dim: int, dtype: str = "float32") -> int:
    """Bytes of the tensors an export of this config holds (the file adds a few kB)."""
    net = PolicyNet(image_shape, action_dim, config)
    item = torch.empty((), dtype=DTYPES[dtype]).element_size()
    return sum(v.numel() * item for m in MODULES for v in getattr(net, m).state_dict().values())


# -- command line ----------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m agents.dreamer.weights",
        description="Export the policy weights (encoder, RSSM, actor) of a DreamerV3-family "
                    "checkpoint: a job dir (its newest verified checkpoint), a checkpoint "
                    "dir or an agent file.")
    p.add_argument("source", help="job dir, checkpoint dir or agent checkpoint file")
    p.add_argument("out", help="the weights file to write (e.g. agents/weights/NAME.pt)")
    p.add_argument("--command", required=True, help="the command that trained the agent")
    p.add_argument("--commit", required=True, help="the git commit it ran at")
    p.add_argument("--dtype", choices=sorted(DTYPES), default="float32")
    p.add_argument("--max-mb", type=float, default=10.0,
                   help="refuse to write a file over this many MB (default 10)")
    for key in ("agent", "agent-version", "env", "budget"):
        p.add_argument(f"--{key}", default=None, help="override the job dir's record")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--env-steps", type=int, default=None)
    a = p.parse_args(argv)
    try:
        info = export_policy(a.source, a.out, command=a.command, commit=a.commit,
                             dtype=a.dtype, agent=a.agent, agent_version=a.agent_version,
                             env=a.env, budget=a.budget, seed=a.seed, env_steps=a.env_steps)
    except WeightsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    mb = info["bytes"] / 1e6
    if mb > a.max_mb:
        os.remove(a.out)
        print(f"error: {a.out} would be {mb:.2f} MB > {a.max_mb:g} MB (try --dtype float16)",
              file=sys.stderr)
        return 2
    print(f"wrote {a.out}: {mb:.2f} MB, {info['spec']['dtype']}; provenance "
          f"{json.dumps(info['provenance'], sort_keys=True)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
