"""The numbers the docs quote from runs, checked against the files that hold them.

Every number the README (and the other docs named in ``docs/results/quoted.toml``) quotes from a
run is registered there beside the file under docs/results/ that a command regenerates, and this
tool checks that the doc still says what the file holds:

    [[quote]]
    doc = "README.md"
    text = "ends at w = {−0.590} ± {0.006} against the Riccati optimum {−0.588}"
    file = "docs/results/fig2_lqr.json"
    values = ["methods/npg-w/final_gain/mean", "methods/npg-w/final_gain/se", "optimal_gain"]

The doc must contain ``text`` with its braces removed (line breaks and runs of spaces count as one
space, so a text may cross the doc's line wrapping), and each ``{number}`` must equal its value to
the digits quoted: |value − number| ≤ half a unit of the number's last digit. A value is a path
into the JSON file (keys and list indices separated by ``/``; ``*`` takes every item of a list),
optionally as ``len(path)``, ``sum(path)``, ``mean(path)``, ``median(path)`` or ``se(path)`` (the
standard error, std with ddof = 1 over √N) and times a constant (``path * 5``: m/step to m/s at
0.2 s a step). ``file`` may be a list of files; then the path starts at the list (``*/cells/...``).
``module = "tasks.crawler"`` instead of ``file`` reads module attributes (constants of the code).

``[[cited]]`` entries (doc, text, source) register numbers from papers and other projects: not
checked against a file, but accounted for. For each doc listed in ``complete``, every decimal number
and every ± of its prose (code and link targets left out) must lie inside a quote or a cited text,
so a number quoted from a run cannot be added without its file.

    python tools/doc_numbers.py            # exit 1, one line per problem, if any
    python tools/doc_numbers.py --suggest DOC LINE FILE.json   # paths of FILE that match LINE's numbers
"""

from __future__ import annotations

import importlib
import json
import math
import re
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REGISTRY = ROOT / "docs" / "results" / "quoted.toml"

#: A quoted number: optional sign (ASCII or U+2212), digits with optional thousands separated by a
#: space, a thin space or a comma, optional decimals, optional exponent.
NUMBER = r"[−-]?\d{1,3}(?:[  ,]\d{3})+(?:\.\d+)?(?:e[−+-]?\d+)?|[−-]?\d+(?:\.\d+)?(?:e[−+-]?\d+)?"
PLACEHOLDER = re.compile(r"\{(" + NUMBER + r")\}")
#: What the coverage check counts as a number quoted from a run: a decimal number, or a ±.
PROSE_NUMBER = re.compile(r"(?<![\w.])[−-]?\d+\.\d+|±")
VALUE = re.compile(r"^(?:(?P<function>len|sum|mean|median|se)\((?P<inner>[^()]+)\)|(?P<path>[^()]+?))"
                   r"(?:\s+\*\s+(?P<scale>[-+0-9.e]+))?$")
FUNCTIONS = {"len": len, "sum": math.fsum, "mean": lambda v: math.fsum(v) / len(v),
             "median": lambda v: float(np.median(v)), "se": lambda v: float(np.std(v, ddof=1) / math.sqrt(len(v)))}


@dataclass(frozen=True)
class Problem:
    doc: str
    text: str
    message: str

    def __str__(self) -> str:
        return f"{self.doc}: {self.message} (in “{self.text}”)"


def parse_number(text: str) -> tuple[float, float]:
    """The value of a quoted number and half a unit of its last significant digit."""
    plain = text.replace("−", "-").replace(" ", "").replace(" ", "").replace(",", "")
    mantissa, _, exponent = plain.lower().partition("e")
    whole, point, fraction = mantissa.partition(".")
    # an integer's trailing zeros are not significant ("5 540" is to the nearest 10, "3388" to 1)
    digits = -len(fraction) if point else len(whole) - len(whole.rstrip("0")) if whole.strip("-0") else 0
    return float(plain), 0.5 * 10.0 ** (int(exponent or 0) + digits)


def shown(text: str) -> str:
    """A registered text as the doc shows it: its placeholders' braces removed."""
    return PLACEHOLDER.sub(lambda m: m.group(1), text)


def walk(node, parts: list[str]):
    """The node a path names; a ``*`` part maps the rest of the path over a list (flattened)."""
    if not parts:
        return node
    part, rest = parts[0], parts[1:]
    if part == "*":
        found = [walk(item, rest) for item in node]
        return [x for item in found for x in (item if isinstance(item, list) else [item])]
    if isinstance(node, (list, tuple)):
        return walk(node[int(part)], rest)
    return walk(node[part] if isinstance(node, dict) else getattr(node, part), rest)


def resolve(data, spec: str) -> float:
    """The number a value spec names in ``data`` (parsed JSON, a list of them, or a module)."""
    m = VALUE.match(spec.strip())
    if m is None:
        raise ValueError(f"value {spec!r} is not PATH or FUNCTION(PATH), times an optional constant")
    node = walk(data, (m.group("inner") or m.group("path")).strip().split("/"))
    if m.group("function"):
        node = FUNCTIONS[m.group("function")](node if m.group("function") == "len" else [float(v) for v in node])
    if isinstance(node, bool) or not isinstance(node, (int, float)):
        raise ValueError(f"value {spec!r} is {type(node).__name__}, not a number")
    return float(node) * (float(m.group("scale")) if m.group("scale") else 1.0)


def load_source(root: Path, entry: dict, loaded: dict):
    """The module or parsed JSON file(s) of ``entry``, each file read once per check (``loaded``)."""
    if "module" in entry:
        return importlib.import_module(entry["module"])

    def read(name: str):
        if name not in loaded:
            loaded[name] = json.loads((root / name).read_text())
        return loaded[name]

    files = entry["file"]
    return [read(f) for f in files] if isinstance(files, list) else read(files)


def squeeze(text: str) -> tuple[str, list[int]]:
    """``text`` with each run of whitespace as one space, and each kept character's offset in ``text``."""
    kept, offsets = [], []
    for m in re.finditer(r"\s+|\S", text):
        kept.append(" " if m.group(0).isspace() else m.group(0))
        offsets.append(m.start())
    return "".join(kept), offsets


def spans(squeezed: tuple[str, list[int]], text: str) -> list[tuple[int, int]]:
    """Where ``text`` (whitespace squeezed) occurs in a doc, given as ``squeeze(doc)``, as offsets into the doc."""
    flat, offsets = squeezed
    needle, found = squeeze(text)[0].strip(), []
    start = flat.find(needle) if needle else -1
    while start >= 0:
        found.append((offsets[start], offsets[start + len(needle) - 1] + 1))
        start = flat.find(needle, start + 1)
    return found


def check_quote(root: Path, entry: dict, squeezed: dict[str, tuple[str, list[int]]], loaded: dict) -> list[Problem]:
    doc, text = entry["doc"], entry["text"]
    if not spans(squeezed[doc], shown(text)):
        return [Problem(doc, text, "text not found in the doc")]
    quoted = PLACEHOLDER.findall(text)
    values = entry.get("values", [])
    if len(quoted) != len(values):
        return [Problem(doc, text, f"{len(quoted)} numbers in braces but {len(values)} values")]
    try:
        source = load_source(root, entry, loaded)
    except (OSError, ValueError, ImportError) as error:
        return [Problem(doc, text, f"cannot read {entry.get('file') or entry.get('module')}: {error}")]
    problems = []
    for number, spec in zip(quoted, values):
        try:
            value = resolve(source, spec)
        except (KeyError, IndexError, AttributeError, TypeError, ValueError) as error:
            problems.append(Problem(doc, text, f"{spec}: {type(error).__name__}: {error}"))
            continue
        target, half_unit = parse_number(number)
        if not abs(value - target) <= half_unit * (1 + 1e-9):
            problems.append(Problem(doc, text, f"quotes {number} but {entry.get('file') or entry.get('module')} "
                                               f"has {spec} = {value:.6g}"))
    return problems


def prose(markdown: str) -> str:
    """The doc with code (fenced and inline) and link targets blanked, offsets kept."""
    blank = lambda m: re.sub(r"[^\n]", " ", m.group(0))  # noqa: E731 - one-line helper
    markdown = re.sub(r"```.*?```", blank, markdown, flags=re.S)
    markdown = re.sub(r"`[^`\n]*`", blank, markdown)
    return re.sub(r"\]\([^)\s]*\)", blank, markdown)


def uncovered(markdown: str, texts: list[str]) -> list[tuple[int, str]]:
    """(line, number) of each decimal number or ± of the prose outside every registered text."""
    squeezed = squeeze(markdown)
    covered = [span for text in texts for span in spans(squeezed, text)]
    found = []
    for m in PROSE_NUMBER.finditer(prose(markdown)):
        if not any(a <= m.start() and m.end() <= b for a, b in covered):
            found.append((markdown.count("\n", 0, m.start()) + 1, m.group(0)))
    return found


def check(root: Path = ROOT, registry: Path | None = None, table: dict | None = None) -> list[Problem]:
    """Every problem of the registry (``table``, else read from ``registry``) against the docs under ``root``."""
    if table is None:
        table = tomllib.loads((registry or root / "docs" / "results" / "quoted.toml").read_text())
    quotes, cited = table.get("quote", []), table.get("cited", [])
    names = {e["doc"] for e in quotes + cited} | set(table.get("complete", []))
    docs = {name: (root / name).read_text() for name in names}
    squeezed, loaded = {name: squeeze(text) for name, text in docs.items()}, {}
    problems = [p for entry in quotes for p in check_quote(root, entry, squeezed, loaded)]
    for entry in cited:
        if not spans(squeezed[entry["doc"]], shown(entry["text"])):
            problems.append(Problem(entry["doc"], entry["text"], "cited text not found in the doc"))
    for name in table.get("complete", []):
        texts = [shown(e["text"]) for e in quotes + cited if e["doc"] == name]
        for line, number in uncovered(docs[name], texts):
            problems.append(Problem(name, f"line {line}", f"{number} is quoted without a registered source"))
    return problems


def leaves(node, prefix: str = ""):
    """(path, number) of every number in a parsed JSON document."""
    if isinstance(node, dict):
        for key, value in node.items():
            yield from leaves(value, f"{prefix}{key}/")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from leaves(value, f"{prefix}{i}/")
    elif isinstance(node, (int, float)) and not isinstance(node, bool):
        yield prefix[:-1], float(node)


def suggest(doc: Path, line: int, source: Path) -> list[tuple[str, list[str]]]:
    """Each number on ``line`` of ``doc``, with the paths of ``source`` whose value it quotes: an aid to
    registering a quote (the right path is the reader's choice; a number can match by chance)."""
    text = doc.read_text().splitlines()[line - 1]
    numbers = re.findall(r"(?<![\w.])(?:" + NUMBER + r")(?![\w.])", text)
    found = list(leaves(json.loads(source.read_text())))
    out = []
    for number in numbers:
        target, half = parse_number(number)
        out.append((number, [p for p, v in found if abs(v - target) <= half * (1 + 1e-9)]))
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) == 4 and argv[0] == "--suggest" and argv[2].isdigit():
        for number, paths in suggest(Path(argv[1]), int(argv[2]), Path(argv[3])):
            print(f"{number}: {', '.join(paths[:6]) or '-'}{' ...' if len(paths) > 6 else ''}")
        return 0
    if argv:
        print(__doc__.strip().splitlines()[0], file=sys.stderr)
        print("usage: python tools/doc_numbers.py [--suggest DOC LINE FILE.json]", file=sys.stderr)
        return 2
    sys.path.insert(0, str(ROOT))
    try:
        table = tomllib.loads(REGISTRY.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        name = REGISTRY.relative_to(ROOT) if REGISTRY.is_relative_to(ROOT) else REGISTRY
        print(f"error: {name}: {e}", file=sys.stderr)
        return 2
    problems = check(table=table)
    for problem in problems:
        print(problem)
    count = sum(len(PLACEHOLDER.findall(e["text"])) for e in table.get("quote", []))
    print(f"{count} quoted numbers in {len(table.get('quote', []))} quotes checked; {len(problems)} problems",
          file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
