"""tools/doc_numbers.py: every number the README quotes from a run equals its file, and the checker
catches a number that moved, a text that changed and a number quoted without a source."""

from __future__ import annotations

import json
import math
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

import doc_numbers  # noqa: E402
import readme_demo  # noqa: E402


def test_the_docs_quote_what_their_files_hold():
    problems = doc_numbers.check()
    assert problems == [], "\n".join(map(str, problems))


def test_the_tool_exits_0_on_the_repository_and_counts_what_it_checked():
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "doc_numbers.py")], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "0 problems" in done.stderr


def test_a_malformed_registry_is_one_line_and_status_2(tmp_path, monkeypatch, capsys):
    bad = tmp_path / "quoted.toml"
    bad.write_text('[[quote]]\ntext = "a line\nbroken"\n')
    monkeypatch.setattr(doc_numbers, "REGISTRY", bad)
    assert doc_numbers.main([]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "quoted.toml" in err and "Traceback" not in err
    monkeypatch.setattr(doc_numbers, "REGISTRY", tmp_path / "missing.toml")
    assert doc_numbers.main([]) == 2
    assert "missing.toml" in capsys.readouterr().err


def _registry(tmp_path: Path, doc: str, quotes: str, data: dict, complete: bool = True) -> Path:
    (tmp_path / "DOC.md").write_text(doc)
    (tmp_path / "r.json").write_text(json.dumps(data))
    registry = tmp_path / "quoted.toml"
    registry.write_text(('complete = ["DOC.md"]\n' if complete else "") + quotes)
    return registry


QUOTE = '[[quote]]\ndoc = "DOC.md"\ntext = "speed {0.052} m at {12 600} steps"\nfile = "r.json"\nvalues = ["a/0", "b"]\n'


@pytest.mark.parametrize("value, holds", [(0.0524, True), (0.05249, True), (0.0516, True), (0.0526, False),
                                          (0.0514, False), (float("nan"), False)])
def test_a_quoted_number_holds_to_half_a_unit_of_its_last_digit(tmp_path, value, holds):
    registry = _registry(tmp_path, "The speed 0.052 m at 12 600 steps.\n", QUOTE, {"a": [value], "b": 12600})
    problems = doc_numbers.check(tmp_path, registry)
    assert (problems == []) is holds, problems
    if not holds:
        assert "quotes 0.052" in str(problems[0]) and "a/0" in str(problems[0])


def test_a_text_across_a_line_break_is_found_and_a_changed_text_is_a_problem(tmp_path):
    registry = _registry(tmp_path, "The speed 0.052\nm at 12 600 steps.\n", QUOTE, {"a": [0.052], "b": 12600})
    assert doc_numbers.check(tmp_path, registry) == []
    registry = _registry(tmp_path, "The speed 0.052 m after 12 600 steps.\n", QUOTE, {"a": [0.052], "b": 12600})
    assert [p.message for p in doc_numbers.check(tmp_path, registry)][0] == "text not found in the doc"


def test_a_number_outside_every_registered_text_is_reported_but_code_and_cited_numbers_are_not(tmp_path):
    doc = ("The speed 0.052 m at 12 600 steps.\n\nAlso 3.5 ± 0.1 here, `x = 0.75` and\n\n```\ny = 2.5\n```\n"
           "and a paper's 4398 ± 320.\n")
    cited = '[[cited]]\ndoc = "DOC.md"\ntext = "a paper\'s 4398 ± 320"\nsource = "a paper"\n'
    problems = doc_numbers.check(tmp_path, _registry(tmp_path, doc, QUOTE + cited, {"a": [0.052], "b": 12600}))
    assert sorted(p.message for p in problems) == sorted(
        [f"{n} is quoted without a registered source" for n in ("3.5", "±", "0.1")])
    assert all(p.text == "line 3" for p in problems)
    not_complete = _registry(tmp_path, doc, QUOTE + cited, {"a": [0.052], "b": 12600}, complete=False)
    assert doc_numbers.check(tmp_path, not_complete) == []


def test_missing_keys_files_and_counts_are_named(tmp_path):
    registry = _registry(tmp_path, "The speed 0.052 m at 12 600 steps.\n", QUOTE, {"a": [0.052]})
    assert "b: KeyError" in str(doc_numbers.check(tmp_path, registry)[0])
    registry = _registry(tmp_path, "The speed 0.052 m at 12 600 steps.\n", QUOTE.replace('"r.json"', '"gone.json"'), {})
    assert "cannot read gone.json" in str(doc_numbers.check(tmp_path, registry)[0])
    registry = _registry(tmp_path, "The speed 0.052 m at 12 600 steps.\n", QUOTE.replace(', "b"]', "]"),
                         {"a": [0.052]})
    assert "2 numbers in braces but 1 values" in str(doc_numbers.check(tmp_path, registry)[0])


def test_values_and_their_functions_against_an_independent_computation():
    data = [{"cells": [{"g": 0.1}, {"g": 0.4}]}, {"cells": [{"g": 0.25}, {"g": 0.05}, {"g": 0.3}]}]
    g = [0.1, 0.4, 0.25, 0.05, 0.3]
    assert doc_numbers.resolve(data, "len(*/cells/*/g)") == 5
    assert math.isclose(doc_numbers.resolve(data, "mean(*/cells/*/g) * 5"), statistics.fmean(g) * 5)
    assert math.isclose(doc_numbers.resolve(data, "se(*/cells/*/g)"), statistics.stdev(g) / math.sqrt(5))
    assert math.isclose(doc_numbers.resolve(data, "median(*/cells/*/g)"), statistics.median(g))
    assert doc_numbers.resolve(data, "1/cells/2/g") == 0.3
    assert doc_numbers.resolve({"r": (-0.04, 0.25)}, "r/1") == 0.25
    with pytest.raises(ValueError, match="not a number"):
        doc_numbers.resolve({"a": "text"}, "a")


@pytest.mark.parametrize("text, value, half", [("0.052", 0.052, 5e-4), ("−0.590", -0.59, 5e-4), ("12 600", 12600, 50),
                                               ("3388", 3388, 0.5), ("5 540", 5540, 5), ("0", 0, 0.5), ("−40", -40, 5),
                                               ("1.21e+03", 1210, 5), ("2.5e-3", 0.0025, 5e-5), ("20.0", 20, 0.05)])
def test_parse_number(text, value, half):
    parsed, half_unit = doc_numbers.parse_number(text)
    assert math.isclose(parsed, value) and math.isclose(half_unit, half)


def test_the_demo_tool_reads_the_readmes_first_command():
    words = readme_demo.readme_command(ROOT / "README.md")
    first_line = (ROOT / "README.md").read_text().split("```bash\n", 1)[1].splitlines()[0]
    assert first_line.endswith(" ".join(words))
    assert words[:2] == ["npgpe", "train"]
    stored = json.loads((ROOT / "docs" / "results" / "readme_demo.json").read_text())
    assert stored["command"] == " ".join(words), "docs/results/readme_demo.json is of another command: regenerate it"
