"""Table 8 (§9.2): exploration bonuses on one Hamiltonian backbone, WalkerWalk-UnseenGravity.

The paper re-implements ICM and Plan2Explore on DreamSAC's own backbone (Hamiltonian
prior, same encoder and hyperparameters) and compares them with symmetry exploration.
Here that is the ``dreamsac`` agent with its exploration-bonus switch ``exploration``
(``icm``, ``p2e``; the default ``symmetry`` is DreamSAC's own RND → |ΔH| annealing). Extra, clearly labelled context rows run the plain DreamerV3
backbone's ICM and Plan2Explore agents (no Hamiltonian): not the paper's setting, so they
have no paper value.

Paper inconsistency: §9.2's text introduces the comparison on GymFetch Heavy Block, its
Table 8 and the sentence after it say Walker-walk Unseen Gravity (1× → 1.5×). We run the
table's env.

Every configuration runs under both readings of the seed's adaptation protocol, each
labelled: zero-shot (``zeroshot-a``) and Opt B (``fewshot-b``, Algorithm 1 lines 19–21).
"""
from __future__ import annotations

from leaderboard import sweep
from leaderboard.common import PROTOCOL_AMBIGUITY, camera_note

NAME = "table8"
TITLE = "Table 8 — exploration bonus on the Hamiltonian backbone (WalkerWalk-UnseenGravity)"
ENV = "OOD/WalkerWalk-UnseenGravity-v0"
BONUS_KEY = "exploration"
PROTOCOLS = (("zero-shot", "zeroshot-a"), ("Opt B", "fewshot-b"))
#: (paper row, agent, overrides, note); the paper's Table 8 has no context rows
_CONFIGS = (
    ("ICM", "dreamsac", ((BONUS_KEY, "icm"),), ""),
    ("Plan2Explore", "dreamsac", ((BONUS_KEY, "p2e"),), ""),
    ("Symmetry (DreamSAC)", "dreamsac", (), "DreamSAC's default bonus"),
    ("context: DreamerV3+ICM, plain backbone", "dreamerv3-icm", (),
     "not the paper's setting (no Hamiltonian prior)"),
    ("context: DreamerV3+Plan2Explore, plain backbone", "dreamerv3-p2e", (),
     "not the paper's setting (no Hamiltonian prior)"),
)
#: both protocol readings of a configuration read the paper's one row for it
ROWS = tuple(sweep.Row(f"{base} · {plabel}", agent, ov, proto, note, paper_row=base)
             for base, agent, ov, note in _CONFIGS for plabel, proto in PROTOCOLS)
COLUMNS = (sweep.EnvColumn("WalkerWalk-UnseenGravity", ENV, "paper: Table 8 (§9.2)", None),)
NOTES = ("Paper inconsistency, shown not hidden: §9.2's text announces the comparison on "
         "GymFetch Heavy Block; Table 8's caption and the text after it say DMC Walker-walk "
         "Unseen Gravity. We run the caption's env.",
         "The two 'context' rows are the DreamerV3 backbone's own ICM / Plan2Explore agents, "
         "without the Hamiltonian prior: they are not what the paper's Table 8 measures.",
         PROTOCOL_AMBIGUITY)

cells, measurements, render = sweep.table(NAME, TITLE, ROWS, COLUMNS, NOTES,
                            notes_of=lambda resolved: (camera_note(resolved),))
