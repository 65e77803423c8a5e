"""How a leaderboard's ranking moved between two reports of `npgpe bench --report`.

Reads the results section of each markdown file (a whole report, or a doc holding one between the report's
markers), and for every budget × score × table that both hold (all tasks together, and each task) prints each
method's IQM and rank before and after, and the change of rank (+ up, − down) among the methods both tables hold,
so that a method only one of them has (shown with "–" on the other side) moves no one. Ranks are by IQM
(higher first), ties sharing the better rank.

    python tools/leaderboard_change.py docs/results/leaderboard_before.md docs/LEADERBOARD.md \
        --out-json docs/results/leaderboard_change.json
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from npgpe.cli.common import Parser, UsageError, write_out_json
from npgpe.experiments.leaderboard import BEGIN

ALL = "all tasks"
_BUDGET = re.compile(r"^### Budget (\d+), (final|greedy) score\s*$")
_SCOPE = re.compile(r"^(All tasks together|[A-Za-z0-9_:./-]+:)")
_IQM = re.compile(r"^(-?[0-9.]+) \[(-?[0-9.]+), (-?[0-9.]+)\]$")


def read_tables(text: str) -> dict[tuple[int, str, str], dict[str, tuple[float, float, float]]]:
    """(budget, score, scope) → method → (IQM, CI low, CI high), from a report's markdown. Scope is
    :data:`ALL` for the aggregate table, else the task's name."""
    if BEGIN in text:
        text = text[text.index(BEGIN):]
    tables: dict[tuple[int, str, str], dict[str, tuple[float, float, float]]] = {}
    section = scope = None
    for line in text.splitlines():
        heading = _BUDGET.match(line)
        if heading:
            section, scope = (int(heading.group(1)), heading.group(2)), None
            continue
        if line.startswith("#"):
            section = scope = None
            continue
        if section is None:
            continue
        named = _SCOPE.match(line)
        if named and not line.startswith("|"):
            scope = ALL if named.group(1) == "All tasks together" else named.group(1)[:-1]
            continue
        if scope is None or not line.startswith("| ") or line.startswith("| method") or line.startswith("|---"):
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 3:
            continue
        value = _IQM.match(cells[2])
        if value is None:
            raise ValueError(f"a table row's IQM is not 'x [lo, hi]': {line!r}")
        tables.setdefault((*section, scope), {})[cells[0]] = tuple(float(v) for v in value.groups())
    return tables


def ranks(table: dict[str, tuple[float, float, float]]) -> dict[str, int]:
    """Rank by IQM, 1 the highest; equal IQMs share the better rank."""
    values = sorted((v[0] for v in table.values()), reverse=True)
    return {method: values.index(v[0]) + 1 for method, v in table.items()}


def change(before: dict, after: dict) -> list[dict]:
    """One entry per table both hold: its rows (method, IQM and rank before and after, rank change)."""
    out = []
    for key in [k for k in after if k in before]:
        old, new = before[key], after[key]
        old_rank, new_rank = ranks(old), ranks(new)
        # the change: of the ranks among the methods both tables hold, so that a method added or dropped
        # (SAC, PPO's crawler3 rows) moves no one
        both = [m for m in old if m in new]
        old_common, new_common = ranks({m: old[m] for m in both}), ranks({m: new[m] for m in both})
        methods = sorted(set(old) | set(new), key=lambda m: (new_rank.get(m, len(new) + 1), m))
        rows = [{"method": m, "before": old.get(m, (None,))[0], "rank_before": old_rank.get(m),
                 "after": new.get(m, (None,))[0], "rank_after": new_rank.get(m),
                 "rank_change": old_common[m] - new_common[m] if m in old_common else None} for m in methods]
        out.append({"budget": key[0], "score": key[1], "scope": key[2], "rows": rows})
    return out


def markdown(changes: list[dict]) -> str:
    lines = []
    for entry in changes:
        lines += [f"Budget {entry['budget']}, {entry['score']} score, {entry['scope']}:", "",
                  "| method | IQM before (rank) | IQM after (rank) | rank change among the methods in both |",
                  "|---|---|---|---|"]
        for row in entry["rows"]:
            before = "–" if row["before"] is None else f"{row['before']:.3f} ({row['rank_before']})"
            after = "–" if row["after"] is None else f"{row['after']:.3f} ({row['rank_after']})"
            moved = "–" if row["rank_change"] is None else f"{row['rank_change']:+d}" if row["rank_change"] else "0"
            lines.append(f"| {row['method']} | {before} | {after} | {moved} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="leaderboard_change.py", description=__doc__.splitlines()[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument("--out-json", type=Path)
    try:
        args = parser.parse_args(argv)
        tables = []
        for path in (args.before, args.after):
            try:
                tables.append(read_tables(path.read_text()))
            except OSError as error:
                raise UsageError(f"cannot read {path}: {error.strerror or error}") from None
            except ValueError as error:
                raise UsageError(f"{path}: {error}") from None
            if not tables[-1]:
                raise UsageError(f"{path}: no leaderboard tables there (### Budget N, final|greedy score)")
        changes = change(*tables)
        if not changes:
            raise UsageError(f"{args.before} and {args.after} share no budget, score and table")
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(markdown(changes))
    if args.out_json:
        return write_out_json(args.out_json, {"before": str(args.before), "after": str(args.after), "tables": changes})
    return 0


if __name__ == "__main__":
    sys.exit(main())
