"""``ood-suite``: inspect the catalog (``list``) and look at an env (``show``)."""
from __future__ import annotations

import argparse
import json
import sys

from ood_suite import catalog


def catalog_rows() -> list[dict]:
    rows = []
    for e in catalog.ENTRIES:
        info, var = e.task_info, catalog.VARIANTS[e.variant]
        rows.append({"id": e.env_id, "task": e.task, "variant": e.variant,
                     "family": info.family, "axis": var.axis,
                     "shift": {k: list(v) if isinstance(v, tuple) else v
                               for k, v in e.kwargs.items()},
                     "train_id": e.train_id, "source": e.source,
                     "source_note": catalog.source(e.task, e.variant)[1],
                     "inert": e.inert, "inert_kind": e.inert_kind})
    return rows


def _table(rows: list[dict]) -> str:
    cols = ("id", "family", "axis", "shift", "train_id", "source", "inert")
    cells = [[r["id"], r["family"], r["axis"], json.dumps(r["shift"]), r["train_id"],
              r["source"], r["inert_kind"] or ""] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    line = lambda vals: "  ".join(v.ljust(w) for v, w in zip(vals, widths)).rstrip()
    return "\n".join([line(cols), line(["-" * w for w in widths]), *map(line, cells)])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ood-suite", description=__doc__)
    sub = parser.add_subparsers(dest="cmd", required=True)
    p_list = sub.add_parser("list", help="the registered task x variant IDs")
    p_list.add_argument("--json", action="store_true", help="machine-readable output")
    p_list.add_argument("--task", help="only this task")
    p_list.add_argument("--variant", help="only this variant")
    p_show = sub.add_parser("show", help="reset an env and print its context")
    p_show.add_argument("env_id")
    p_show.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    if args.cmd == "list":
        for name, valid in (("task", catalog.TASKS), ("variant", catalog.VARIANTS)):
            value = getattr(args, name)
            if value is not None and value not in valid:
                parser.exit(2, f"ood-suite: unknown {name} {value!r}; valid: "
                               f"{', '.join(valid)}\n")
        rows = [r for r in catalog_rows()
                if args.task in (None, r["task"]) and args.variant in (None, r["variant"])]
        if args.json:
            print(json.dumps(rows, indent=1))
            return 0
        print(_table(rows))
        print(f"\n{len(rows)} environments. source: paper = the supplementary names this "
              f"task x variant; paper-variant = its variant, no task named (the tasks are "
              f"ours); suite = our extension. inert: exact (provably no effect) or measured "
              f"(python -m ood_suite.inertness); inert envs stay out of the OOD aggregates.")
        print("\nSettings:")
        for what, src, note in catalog.SETTINGS:
            print(f"  [{src}] {what} ({note})")
        return 0

    import gymnasium as gym
    import ood_suite  # noqa: F401  (registers the IDs)
    try:
        catalog.entry(args.env_id)
    except KeyError as err:
        parser.exit(2, f"ood-suite: {err.args[0]}\n")
    env = gym.make(args.env_id)
    _, info = env.reset(seed=args.seed)
    print(json.dumps(info["context"], indent=1, default=str))
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
