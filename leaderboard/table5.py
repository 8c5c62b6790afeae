"""Table 5 (§6.3): sensitivity to the InfoNCE temperature τ, DreamSAC on ReacherHard-UnseenView.

The paper's caption says Reacher Hard (Unseen View), mean over 5 seeds; its text says the
sweep is on 'FetchPush New View'. We run the caption's task; both readings are recorded
in paper_values.json and shown below the table. τ reaches the agent as the config
override ``tau`` (a different τ is a different config hash, hence a different job);
τ = 0.07 is DreamSAC's default, so that row is the same job as Table 2's DreamSAC cell.
"""
from __future__ import annotations

from leaderboard import sweep

NAME = "table5"
TITLE = "Table 5 — InfoNCE temperature τ (DreamSAC, ReacherHard-UnseenView)"
ENV = "OOD/ReacherHard-UnseenView-v0"
TAUS = (0.05, 0.07, 0.1, 0.2, 0.5)
ROWS = tuple(sweep.Row(f"tau={t:g}", "dreamsac", (("tau", t),), "zeroshot-a",
                       "paper's choice" if t == 0.07 else "") for t in TAUS)
COLUMNS = (sweep.EnvColumn("ReacherHard-UnseenView", ENV,
                           "paper: Table 5 (caption: Reacher Hard Unseen View)", None),)
NOTES = ("Paper inconsistency, shown not hidden: Table 5's caption names Reacher Hard "
         "(Unseen View) while §6.3's text says the sensitivity analysis is on 'FetchPush New "
         "View'. The paper prints one set of numbers; we run the caption's env.",)

cells, measurements, render = sweep.table(NAME, TITLE, ROWS, COLUMNS, NOTES)
