"""Leaderboard: regenerate the DreamSAC paper's Tables 2, 5, 8, 9, 10 and 11 from stored results.

    python -m leaderboard TABLE [TABLE ...] --budget B [--results PATH] [--backend local|ray]

Modules: ``grid`` (a table's job grid -> evaluator jobs and measurement jobs; runs only
the missing ones), ``stats`` (rliable wrappers), ``render`` (Markdown, PNG, the paper's
values from ``paper_values.json``), ``common`` / ``sweep`` (shared table code) and one
module per table: ``table2``, ``table5``, ``table8``, ``table9``, ``table10``, ``table11``.
"""
