"""Table 9 (§9.3): action-smoothness weight λ_s ∈ {0, 0.01, 0.1} for DreamSAC.

The paper prints two inconsistent versions: the text of §9.3 (Reacher-Hard: 306.5 /
321.9 / 152.4) and Table 9 itself (Walker-walk: 967.43 / 996.50 / 921.66). We run both
envs and pair each with the version that names it. The paper names no variant: for
Reacher-Hard we run Unseen View (its λ_s = 0.01 value equals Table 5's τ = 0.07 one on
that env); for Walker-walk we run Train (values near the DMC maximum read as
in-distribution). λ_s reaches the agent as the override ``lambda_s``; 0.01 is its default.
"""
from __future__ import annotations

from leaderboard import sweep

NAME = "table9"
TITLE = "Table 9 — action smoothness λ_s (DreamSAC)"
LAMBDAS = (0.0, 0.01, 0.1)
ROWS = tuple(sweep.Row(f"lambda_s={v:g}", "dreamsac", (("lambda_s", v),), "zeroshot-a",
                       "paper's choice" if v == 0.01 else "") for v in LAMBDAS)
COLUMNS = (
    sweep.EnvColumn("ReacherHard-UnseenView", "OOD/ReacherHard-UnseenView-v0",
                    "paper version 1: §9.3 text (Reacher-Hard)", {"version": "text"}),
    sweep.EnvColumn("WalkerWalk-Train", "OOD/WalkerWalk-Train-v0",
                    "paper version 2: Table 9 (Walker-walk)", {"version": "table"}),
)
NOTES = ("Paper inconsistency, shown not hidden: §9.3's text reports the λ_s ablation on "
         "Reacher-Hard (306.5 / 321.9 / 152.4) and cites Table 9, whose caption says "
         "Walker-walk (967.43 / 996.50 / 921.66). Both are printed, each beside our run on "
         "the env it names.",)

cells, measurements, render = sweep.table(NAME, TITLE, ROWS, COLUMNS, NOTES)
