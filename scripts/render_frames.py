"""Render a grid of every task's Train and UnseenView frames (and the Fetch object
variants) to docs/frames.png: look at it after any change to cameras or shifts.

    python scripts/render_frames.py [--size 128] [--out docs/frames.png]
"""
from __future__ import annotations

import argparse

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import ood_suite  # noqa: E402,F401
from ood_suite import catalog  # noqa: E402

COLUMNS = [("Train", {}), ("UnseenView", {"azimuth_range": (45.0, 45.0)}),
           ("UnseenView", {"azimuth_range": (90.0, 90.0)})]
EXTRA = {"FetchPush": ["UnseenObject", "HeavyBlock"], "FetchSlide": ["UnseenObject"],
         "FetchReach": ["UnseenGoal"], "ReacherHard": ["UnseenGoal"]}


def frame(env_id: str, size: int, seed: int, **kwargs):
    env = gym.make(env_id, size=size, **kwargs)
    obs, info = env.reset(seed=seed)
    env.close()
    return obs, info["context"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs/frames.png")
    args = ap.parse_args()
    tasks = list(catalog.TASKS)
    ncol = len(COLUMNS) + 2
    fig, axes = plt.subplots(len(tasks), ncol, figsize=(1.6 * ncol, 1.6 * len(tasks)))
    for r, task in enumerate(tasks):
        cells = [(f"OOD/{task}-{v}-v0", kw, "Train" if v == "Train" else
                  f"az {kw['azimuth_range'][0]:.0f}°") for v, kw in COLUMNS]
        cells += [(f"OOD/{task}-{v}-v0", {}, v) for v in EXTRA.get(task, [])]
        for c in range(ncol):
            ax = axes[r, c]
            ax.axis("off")
            if c >= len(cells):
                continue
            env_id, kw, title = cells[c]
            img, _ = frame(env_id, args.size, args.seed, **kw)
            ax.imshow(img)
            ax.set_title(title, fontsize=7)
        axes[r, 0].text(-0.08, 0.5, task, transform=axes[r, 0].transAxes, rotation=90,
                        va="center", ha="right", fontsize=7)
    fig.suptitle(f"OOD suite frames ({args.size}x{args.size}, seed {args.seed})", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.985))
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
