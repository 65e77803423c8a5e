"""tools/leaderboard_change.py: ranks and their change, on hand-made reports whose answers are known."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

import leaderboard_change as lc  # noqa: E402
from npgpe.experiments.leaderboard import BEGIN  # noqa: E402

HEADER = ("| method | runs | IQM [95% CI] | mean [95% CI] | P(npg-w > method) [95% CI] | diverged | stuck (< 0.05) |\n"
          "|---|---|---|---|---|---|---|\n")


def _report(budget_rows: dict[tuple[int, str], dict[str, list[tuple[str, float]]]]) -> str:
    text = ["## Results", "", "Bench: tasks a, b; something: else.", ""]
    for (budget, score), scopes in budget_rows.items():
        text += [f"### Budget {budget}, {score} score", "", "The final average reward, normalised.", ""]
        for scope, rows in scopes.items():
            text.append("All tasks together (a, b; stratified bootstrap over runs within each task):"
                        if scope == lc.ALL else f"{scope}:")
            text.append("")
            text.append(HEADER + "\n".join(f"| {m} | 20 | {v:.3f} [{v - 0.1:.3f}, {v + 0.1:.3f}] | 0.5 [0.4, 0.6] | "
                                           f"0.5 [0.4, 0.6] | 0 | 0 |" for m, v in rows))
            text.append("")
    text += ["### Learning curves", "", "| method | x |", "|---|---|", "| npg-w | 1.000 [0.9, 1.1] |"]
    return "\n".join(text)


BEFORE = _report({(20000, "final"): {lc.ALL: [("npg-u", 0.8), ("snes", 0.6), ("npg-w", 0.35)],
                                     "crawler": [("npg-u", 0.7), ("npg-w", 0.2)]},
                  (100000, "final"): {lc.ALL: [("snes", 0.9)]}})
AFTER = _report({(20000, "final"): {lc.ALL: [("npg-u", 0.82), ("npg-w", 0.6), ("snes", 0.6), ("sac", 0.1)],
                                    "crawler": [("npg-w", 0.75), ("npg-u", 0.7)]},
                 (20000, "greedy"): {lc.ALL: [("npg-u", 0.5)]}})


def test_tables_are_read_per_budget_score_and_scope_and_nothing_else():
    tables = lc.read_tables(BEFORE)
    assert set(tables) == {(20000, "final", lc.ALL), (20000, "final", "crawler"), (100000, "final", lc.ALL)}
    assert tables[(20000, "final", lc.ALL)]["npg-w"] == (0.35, 0.25, 0.45)
    assert list(tables[(20000, "final", "crawler")]) == ["npg-u", "npg-w"]  # not the learning curves' table


def test_ranks_share_the_better_rank_on_ties_and_changes_are_signed_up_positive():
    assert lc.ranks({"a": (0.6,), "b": (0.6,), "c": (0.9,), "d": (0.1,)}) == {"c": 1, "a": 2, "b": 2, "d": 4}
    changes = lc.change(lc.read_tables(BEFORE), lc.read_tables(AFTER))
    assert [(c["budget"], c["score"], c["scope"]) for c in changes] == [(20000, "final", lc.ALL),
                                                                       (20000, "final", "crawler")]
    rows = {r["method"]: r for r in changes[0]["rows"]}
    assert (rows["npg-w"]["rank_before"], rows["npg-w"]["rank_after"], rows["npg-w"]["rank_change"]) == (3, 2, 1)
    assert (rows["snes"]["rank_before"], rows["snes"]["rank_after"], rows["snes"]["rank_change"]) == (2, 2, 0)
    assert rows["sac"]["before"] is None and rows["sac"]["rank_change"] is None and rows["sac"]["rank_after"] == 4
    crawler = {r["method"]: r["rank_change"] for r in changes[1]["rows"]}
    assert crawler == {"npg-w": 1, "npg-u": -1}
    text = lc.markdown(changes)
    assert "| npg-w | 0.350 (3) | 0.600 (2) | +1 |" in text and "| sac | – | 0.100 (4) | – |" in text


def test_a_method_added_at_the_top_moves_no_one():
    before = {(1, "final", lc.ALL): {"a": (0.8, 0, 0), "b": (0.6, 0, 0)}}
    after = {(1, "final", lc.ALL): {"new": (0.9, 0, 0), "a": (0.85, 0, 0), "b": (0.5, 0, 0)}}
    rows = {r["method"]: r for r in lc.change(before, after)[0]["rows"]}
    assert (rows["a"]["rank_before"], rows["a"]["rank_after"], rows["a"]["rank_change"]) == (1, 2, 0)
    assert rows["b"]["rank_change"] == 0 and rows["new"]["rank_change"] is None


def test_a_doc_is_read_from_the_report_marker_on(tmp_path):
    prose = "### Budget 20000, final score\n\nAll tasks together:\n\n" + HEADER + "| npg-w | 20 | 9.000 [8.0, 10.0] |"
    doc = f"# A page\n\n{prose}\n\n{BEGIN}\n{AFTER}\n"
    assert lc.read_tables(doc)[(20000, "final", lc.ALL)]["npg-w"] == (0.6, 0.5, 0.7)


def test_the_command_writes_its_json_and_bad_input_is_one_line_and_status_2(tmp_path):
    before, after, out = tmp_path / "before.md", tmp_path / "after.md", tmp_path / "change.json"
    before.write_text(BEFORE)
    after.write_text(AFTER)
    tool = [sys.executable, str(ROOT / "tools" / "leaderboard_change.py")]
    done = subprocess.run([*tool, str(before), str(after), "--out-json", str(out)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "| npg-w | 0.350 (3) | 0.600 (2) | +1 |" in done.stdout
    assert json.loads(out.read_text())["tables"][0]["rows"][0]["method"] == "npg-u"
    (tmp_path / "empty.md").write_text("# nothing\n")
    for args, word in (([str(tmp_path / "missing.md"), str(after)], "missing.md"),
                       ([str(tmp_path / "empty.md"), str(after)], "no leaderboard tables"),
                       ([str(before), str(before).replace("before", "after"), "--out-json", str(tmp_path)], "cannot write")):
        done = subprocess.run([*tool, *args], capture_output=True, text=True)
        assert done.returncode == 2 and word in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert "Traceback" not in done.stderr
