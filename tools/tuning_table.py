"""The edge report of a tuning: each method's choice per task, whether each tuned axis ended interior, at
a stated bound or with its extension rounds spent, beside an older table's choice.

    python tools/tuning_table.py runs/tune/hparams.json [--old docs/results/leaderboard_hparams.json] \
        [--out-json docs/results/tuning_edges.json]

A table written before the extension rounds existed (no ``axes``) gets its edges from its own grid: an
axis is at an edge when the chosen value is the grid's smallest or largest along it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _short(hparams: dict) -> str:
    return ", ".join(f"{k} = {v:g}" if isinstance(v, (int, float)) else f"{k} = {v}" for k, v in sorted(hparams.items()))


def old_edges(entry: dict) -> dict[str, str]:
    """Per axis of an entry without ``axes``: 'edge' when the choice is the smallest or largest value the
    entry's grid holds along that axis, else 'interior'."""
    points = [json.loads(key) for key in entry.get("grid", {})]
    edges = {}
    for key, value in entry.get("hparams", {}).items():
        along = sorted({p[key] for p in points if key in p})
        edges[key] = "edge" if along and value in (along[0], along[-1]) else "interior"
    return edges


def rows(new: dict, old: dict | None) -> list[dict]:
    out = []
    for task, methods in new["tasks"].items():
        for method, entry in methods.items():
            was = (old or {}).get("tasks", {}).get(task, {}).get(method)
            score = next((v for k, v in entry.items() if k.endswith("_lower_quartile")), None)
            out.append({"task": task, "method": method, "hparams": entry.get("hparams", {}),
                        "axes": entry.get("axes", {}), "lower_quartile": score, "points": len(entry.get("grid", {})),
                        "old_hparams": None if was is None else was.get("hparams", {}),
                        "old_axes": None if was is None else (was.get("axes") or old_edges(was))})
    return out


def counts(table: list[dict], key: str) -> dict[str, int]:
    found: dict[str, int] = {}
    for row in table:
        for state in (row[key] or {}).values():
            found[state] = found.get(state, 0) + 1
    return dict(sorted(found.items()))


def markdown(table: list[dict]) -> str:
    lines = ["| task | method | chosen now | its axes | points | lower quartile | chosen before | its edges then |",
             "|---|---|---|---|---|---|---|---|"]
    for r in table:
        axes = ", ".join(f"{k}: {v}" for k, v in r["axes"].items())
        then = "" if r["old_axes"] is None else ", ".join(f"{k}: {v}" for k, v in r["old_axes"].items())
        score = "" if r["lower_quartile"] is None else f"{r['lower_quartile']:.4g}"
        lines.append(f"| {r['task']} | {r['method']} | {_short(r['hparams'])} | {axes} | {r['points']} | {score} | "
                     f"{'' if r['old_hparams'] is None else _short(r['old_hparams'])} | {then} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("table", type=Path, help="a tuning's hparams.json")
    parser.add_argument("--old", type=Path, help="an older table of the same tasks, for the 'before' columns")
    parser.add_argument("--out-json", type=Path)
    args = parser.parse_args(argv)
    try:
        new = json.loads(args.table.read_text())
        old = json.loads(args.old.read_text()) if args.old else None
        if not isinstance(new, dict) or not isinstance(new.get("tasks"), dict):
            raise ValueError(f"{args.table}: not a tuning table (no 'tasks' object)")
        if old is not None and (not isinstance(old, dict) or not isinstance(old.get("tasks"), dict)):
            raise ValueError(f"{args.old}: not a tuning table (no 'tasks' object)")
        table = rows(new, old)
    except (OSError, ValueError, AttributeError, TypeError) as error:
        print(f"tuning_table: error: {error}", file=sys.stderr)
        return 2
    print(markdown(table))
    summary = {"now": counts(table, "axes"), "before": counts(table, "old_axes")}
    print(f"\naxes now: {summary['now']}; before: {summary['before']}")
    if args.out_json:
        from npgpe.training import write_json

        write_json(args.out_json, {"table": str(args.table), "old": None if args.old is None else str(args.old),
                                   "rows": table, "summary": summary})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
