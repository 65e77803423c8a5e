"""Does the ordering NPG(u) > NPG(w) on the crawler depend on the model? (issue 8, "the mechanism", *Model*)

Each variant changes one thing of the default crawler:

    default     the default model and task (control period 0.2 s, measured joint angles, kp 3, friction 1)
    period-0.1  control period 0.1 s (10 physics steps per agent step)
    period-0.4  control period 0.4 s (40 physics steps per agent step)
    stiff       servo stiffness kp 3 → 9 N m/rad, kv 0.2 → 0.2·√3 N m s/rad (the same damping ratio
                ζ = kv / (2√(kp I)): kv ∝ √kp); force limits unchanged
    soft        servo stiffness kp 3 → 1 N m/rad, kv 0.2 → 0.2/√3 N m s/rad (the same damping ratio)
    friction-0.5  tip–floor sliding friction 1 → 0.5 (``crawler_mjcf.build(floor_friction=0.5)``)
    command     observation = the last servo command in place of the measured joint angles, as on
                Kimura's real crawling robots (the task option ``observation=command``)

Model variants are MJCF files written into a temporary directory at run time and passed as the
task option ``model``; nothing is written next to the default model.

Per variant and method (npg-w, npg-u; nac-u if asked for), α is re-tuned on a reduced grid
{c/√10, c, c·√10}, c = the crawler default α × (0.2 s / control period), the other hyper-parameters
at the crawler defaults. The factor keeps α × (reward per step) as it is at 0.2 s: the reward is the
displacement per agent step, so at a given speed it scales with the period, and so do the GPOMDP
gradient and the natural gradient built from it. Every method gets the same budget: the same grid
size, trials, steps and tuning seed. The choice (the best mean final average reward, the last 10 % of
steps, on the tuning seed; runs that diverged or reached an invalid physical state are never chosen)
is then run on a held-out seed, and that run is what the table reports: final average reward ± s.e.
over trials in m/step and m/s (÷ the control period), the greedy controller's speed, and whether
NPG(u) - NPG(w) exceeds twice its standard error.

    python tools/crawler_variants.py [--steps 15000] [--tuning-trials 4] [--eval-trials 8]
        [--tuning-seed 3000] [--eval-seed 4000] [--methods npg-w npg-u] [--variants ...]
        [--out docs/results/crawler_variants.json] [--doc docs/VARIANTS.md]
    python tools/crawler_variants.py --write-models DIR [--variants stiff soft ...]   # the MJCF files only

One training process (workers=1) at a time. The JSON is rewritten after every run; a second call
with the same settings reuses the runs it already holds.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

import crawler_mjcf
import npgpe
import tasks
import npgpe.algorithms
from npgpe.algorithms.registry import ran_with
from npgpe.cli.common import UsageError, setting
from npgpe.training import default_hparams
from npgpe.experiments.stats import mean_se
from npgpe.training import rundir
from tasks import crawler

ROOT = Path(__file__).resolve().parents[1]
TASK = "crawler"
#: α grid factors around the centre: half-decade spacing, as tools/tune_crawler.py
ALPHA_FACTORS = (10 ** -0.5, 1.0, 10 ** 0.5)
#: The servo gains of the default model (crawler_mjcf/crawler.xml): kp N m/rad, kv N m s/rad.
DEFAULT_KP, DEFAULT_KV = 3.0, 0.2


def _variant(description: str, options: dict | None = None, kp: float | None = None,
             floor_friction: float | None = None) -> dict:
    return {"description": description, "options": dict(options or {}), "kp": kp, "floor_friction": floor_friction}


VARIANTS = {
    "default": _variant("the default crawler: 0.2 s period, measured joint angles, kp 3, tip friction 1"),
    "period-0.1": _variant("control period 0.1 s", {"control_period": 0.1}),
    "period-0.4": _variant("control period 0.4 s", {"control_period": 0.4}),
    "stiff": _variant("servo kp 3 → 9 N m/rad, kv 0.2 → 0.346 N m s/rad (kv ∝ √kp: same damping ratio)", kp=9.0),
    "soft": _variant("servo kp 3 → 1 N m/rad, kv 0.2 → 0.115 N m s/rad (kv ∝ √kp: same damping ratio)", kp=1.0),
    "friction-0.5": _variant("tip–floor sliding friction 1 → 0.5", floor_friction=0.5),
    "command": _variant("observation = the last servo command (Kimura's robots)", {"observation": "command"}),
}


# ----------------------------------------------------------------------------- variants

def servo_damping(kp: float) -> float:
    """kv for stiffness kp at the default damping ratio: ζ = kv / (2√(kp I)) fixed ⇒ kv = kv₀ √(kp / kp₀)."""
    return DEFAULT_KV * math.sqrt(kp / DEFAULT_KP)


def variant_xml(kp: float | None = None, floor_friction: float | None = None) -> str:
    """MJCF text of the default crawler with every position servo's kp (and kv, :func:`servo_damping`)
    replaced, and/or the tip–floor friction changed (``crawler_mjcf.build``)."""
    xml = crawler_mjcf.build(floor_friction=floor_friction)
    if kp is None:
        return xml
    root = ET.fromstring(xml)
    servos = root.findall("./actuator/position")
    for servo in servos:
        if float(servo.get("kp")) != DEFAULT_KP or float(servo.get("kv")) != DEFAULT_KV:
            raise ValueError(f"servo {servo.get('name')!r} does not have the default gains kp {DEFAULT_KP}, "
                             f"kv {DEFAULT_KV}")
        servo.set("kp", repr(float(kp)))
        servo.set("kv", repr(servo_damping(kp)))
    root.insert(0, ET.Comment(f" Variant: every position servo kp {DEFAULT_KP} -> {kp}, kv {DEFAULT_KV} -> "
                              f"{servo_damping(kp)} (the same damping ratio). "))
    return ET.tostring(root, encoding="unicode")


def task_options(name: str, model_dir: Path) -> dict:
    """The task options of variant ``name``; a model variant's MJCF file is written into ``model_dir``."""
    variant = VARIANTS[name]
    options = dict(variant["options"])
    if variant["kp"] is not None or variant["floor_friction"] is not None:
        path = model_dir / f"{name}.xml"
        path.write_text(variant_xml(kp=variant["kp"], floor_friction=variant["floor_friction"]))
        options["model"] = str(path)
    return options


def control_period(name: str) -> float:
    return float(VARIANTS[name]["options"].get("control_period", crawler.CONTROL_PERIOD))


def alpha_grid(method: str, variant: str) -> list[float]:
    """{c/√10, c, c·√10}, c = the crawler default α × (0.2 s / the variant's control period)."""
    centre = default_hparams(method, TASK)["alpha"] * crawler.CONTROL_PERIOD / control_period(variant)
    return [float(f"{centre * f:.3g}") if f != 1.0 else float(f"{centre:.4g}") for f in ALPHA_FACTORS]


# ----------------------------------------------------------------------------- runs

def train(method: str, variant: str, alpha: float, seed: int, trials: int, steps: int, model_dir: Path,
          fixed: dict | None = None) -> dict:
    """One ``npgpe.train`` run, summarised (no machine paths: the variant is named, not its file);
    ``fixed``: the method's other hyper-parameters set by --set."""
    config = {"task": TASK, "learner": method, "steps": steps, "trials": trials, "seed": seed, "workers": 1,
              "hparams": {**(fixed or {}), "alpha": alpha}, "task_kwargs": task_options(variant, model_dir)}
    started = time.perf_counter()
    result = npgpe.train(config)
    period = control_period(variant)
    final = np.asarray(result["final_average_reward_per_trial"], dtype=float)
    greedy = np.asarray(result["greedy_average_reward_per_trial"], dtype=float)
    stopped = bool(result["diverged"]) or bool(result["invalid_physics"])
    return {
        "variant": variant, "method": method, "alpha": alpha, "seed": seed, "trials": trials, "steps": steps,
        "hparams": result["hparams"], "stopped": stopped,
        "stop_reason": result.get("stop_reason") or (str(result["invalid_physics"]) if result["invalid_physics"] else None),
        "final_average_reward": mean_se(final), "final_speed_m_per_s": mean_se(final / period),
        "greedy_average_reward": mean_se(greedy), "greedy_speed_m_per_s": mean_se(greedy / period),
        "per_trial_final": final.tolist(), "per_trial_greedy": greedy.tolist(),
        "wall_seconds": time.perf_counter() - started,
    }


def choose(rows: list[dict]) -> dict | None:
    """The tuning run with the highest mean final average reward among those that ran to the end."""
    usable = [r for r in rows if not r["stopped"] and math.isfinite(r["final_average_reward"]["mean"])]
    return max(usable, key=lambda r: r["final_average_reward"]["mean"]) if usable else None


def ordering(evaluation: dict) -> str:
    """NPG(u) vs NPG(w) on the held-out seed: which is higher, by more than 2 s.e. of the difference."""
    if "npg-u" not in evaluation or "npg-w" not in evaluation:
        return "n/a"
    u, w = evaluation["npg-u"]["final_average_reward"], evaluation["npg-w"]["final_average_reward"]
    difference = u["mean"] - w["mean"]
    se = math.hypot(u["se"], w["se"])
    if not math.isfinite(difference) or not math.isfinite(se):
        return "n/a"
    if abs(difference) <= 2 * se:
        return f"no clear order ({difference:+.4f} ± {se:.4f})"
    return f"{'NPG(u) > NPG(w)' if difference > 0 else 'NPG(w) > NPG(u)'} ({difference:+.4f} ± {se:.4f})"


# ----------------------------------------------------------------------------- report

METHOD_NAMES = {"npg-w": "NPG(w)", "npg-u": "NPG(u)", "nac-u": "NAC(u)"}
TABLE_START = "<!-- table: tools/crawler_variants.py writes from here -->"
TABLE_END = "<!-- end of the table -->"


def _pm(x: dict, digits: int = 4) -> str:
    return f"{x['mean']:.{digits}f} ± {x['se']:.{digits}f}" if math.isfinite(x["mean"]) else "—"


def table(report: dict) -> str:
    """The markdown table (variant × method) of the held-out runs, with the tuning grid beside it."""
    budget = report["budget"]
    lines = [f"Held-out seed {budget['eval_seed']}, {budget['eval_trials']} trials × {budget['steps']} steps per "
             f"cell; α tuned on seed {budget['tuning_seed']}, {budget['tuning_trials']} trials × "
             f"{budget['steps']} steps per grid point, {len(ALPHA_FACTORS)} points per method and variant. "
             "Final = the exploring policy's average reward over the last 10 % of steps; greedy = the mean "
             f"controller's speed over {report['greedy_steps']} steps after training. ± = s.e. over trials.", "",
             "| variant | method | α grid (tuning final, m/step) | tuned α | final (m/step) | final (m/s) "
             "| greedy (m/s) | NPG(u) − NPG(w) |",
             "|---|---|---|---|---|---|---|---|"]
    for variant in report["variants"]:
        evaluation = report["evaluation"].get(variant, {})
        verdict = ordering(evaluation)
        for method in report["methods"]:
            tuning = [r for r in report["tuning"] if r["variant"] == variant and r["method"] == method]
            grid = ", ".join(f"{r['alpha']:g}: " + ("stopped" if r["stopped"] else
                                                     f"{r['final_average_reward']['mean']:.4f}")
                             for r in sorted(tuning, key=lambda r: r["alpha"]))
            row = evaluation.get(method)
            cells = ([f"{row['alpha']:g}", _pm(row["final_average_reward"]), _pm(row["final_speed_m_per_s"], 3),
                      _pm(row["greedy_speed_m_per_s"], 3)] if row else ["—"] * 4)
            lines.append(f"| {variant} | {METHOD_NAMES.get(method, method)} | {grid} | " + " | ".join(cells)
                         + f" | {verdict if method == report['methods'][0] else ''} |")
    lines += ["", "Variants: " + "; ".join(f"**{v}** {VARIANTS[v]['description']}" for v in report["variants"]) + "."]
    return "\n".join(lines)


def write_doc(path: Path, report: dict) -> None:
    """Replace the table between the markers of ``path`` (a new file gets a heading and the markers)."""
    block = f"{TABLE_START}\n{table(report)}\n{TABLE_END}"
    if path.exists() and TABLE_START in (text := path.read_text()) and TABLE_END in text:
        head, rest = text.split(TABLE_START, 1)
        text = head + block + rest.split(TABLE_END, 1)[1]
    else:
        text = f"# Crawler variants: does NPG(u) > NPG(w) depend on the model?\n\n`{report['command']}`\n\n{block}\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def write_json(path: Path, report: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rundir.write_json(path, report)


# ----------------------------------------------------------------------------- main

def parse(argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=15000)
    parser.add_argument("--tuning-trials", type=int, default=4)
    parser.add_argument("--eval-trials", type=int, default=8)
    parser.add_argument("--tuning-seed", type=int, default=3000)
    parser.add_argument("--eval-seed", type=int, default=4000)
    parser.add_argument("--methods", nargs="+", default=["npg-w", "npg-u"])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS))
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "crawler_variants.json")
    parser.add_argument("--doc", type=Path, default=ROOT / "docs" / "VARIANTS.md")
    parser.add_argument("--set", action="append", default=[], metavar="METHOD:KEY=VALUE",
                        help="a hyper-parameter of METHOD for all its runs (e.g. npg-u:fisher_rate=0)")
    parser.add_argument("--write-models", type=Path, metavar="DIR",
                        help="write the variants' MJCF files into DIR, print their task options as JSON, and exit")
    args = parser.parse_args(argv)
    for name in ("steps", "tuning_trials", "eval_trials"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.tuning_seed == args.eval_seed:
        raise UsageError(f"--eval-seed must differ from --tuning-seed (both {args.eval_seed}): the reported "
                         "runs must be held out from the tuning")
    unknown = sorted(set(args.variants) - set(VARIANTS))
    if unknown:
        raise UsageError(f"unknown variant {unknown[0]!r}; known: {', '.join(VARIANTS)}")
    known = npgpe.learner_names()
    for method in args.methods:
        if method not in known:
            raise UsageError(f"unknown method {method!r}; known: {', '.join(known)}")
    args.fixed = {m: {} for m in args.methods}
    for item in args.set:
        method, sep, assignment = item.partition(":")
        if not sep or method not in args.methods:
            raise UsageError(f"--set {item!r}: expected METHOD:KEY=VALUE with METHOD among --methods")
        try:
            key, value = setting(assignment)
            if key == "alpha":  # each run's α is a point of the study's grid (alpha_grid)
                raise ValueError("the step α is the study's grid, not a --set")
            npgpe.algorithms.learner_class(method).Hparams(**{**default_hparams(method, TASK), key: value})
        except (argparse.ArgumentTypeError, TypeError, ValueError) as error:
            raise UsageError(f"--set {item!r}: {error}") from None
        args.fixed[method][key] = value
    return args


def planned_hparams(method: str, alpha: float, fixed: dict) -> dict:
    """The hyper-parameters a run of ``method`` at ``alpha`` trains with: the crawler's defaults, --set, α."""
    return {**default_hparams(method, TASK), **fixed, "alpha": alpha}


def _same_run(a: dict, b: dict) -> bool:
    """Whether stored row ``a`` is the run ``b`` asks for: the same variant, method, α, seed, trials and steps,
    and the same hyper-parameters (an option added since the row was stored, absent there, at the learner's
    own default: what the row ran with), so a row of other defaults is run again, not reused."""
    keys = ("variant", "method", "alpha", "seed", "trials", "steps")
    if not all(a[k] == b[k] for k in keys):
        return False
    return ran_with(b["method"], a.get("hparams", {})) == ran_with(b["method"], b["hparams"])


def main(argv=None) -> int:
    try:
        args = parse(argv)
    except UsageError as error:
        print(f"crawler_variants: {error}", file=sys.stderr)
        return 2
    if args.write_models is not None:  # what would be run, without running it
        args.write_models.mkdir(parents=True, exist_ok=True)
        print(json.dumps({v: task_options(v, args.write_models) for v in args.variants}, indent=1))
        return 0
    started = time.perf_counter()
    budget = {"steps": args.steps, "tuning_trials": args.tuning_trials, "eval_trials": args.eval_trials,
              "tuning_seed": args.tuning_seed, "eval_seed": args.eval_seed,
              "grid_points_per_method_and_variant": len(ALPHA_FACTORS)}
    previous = []
    if args.out.exists():
        try:
            stored = json.loads(args.out.read_text())
            previous = stored.get("tuning", []) + [r for v in stored.get("evaluation", {}).values() for r in v.values()]
        except (OSError, ValueError, AttributeError):
            previous = []
    report = {
        "description": "issue 8, the mechanism, Model: NPG(u) vs NPG(w) per crawler variant, alpha re-tuned per "
                       "variant on a reduced grid with an equal budget per method, reported on a held-out seed",
        "command": "python tools/crawler_variants.py " + " ".join(
            (" ".join(f"--set {x}" for x in v) if k == "set" else
             f"--{k.replace('_', '-')} {' '.join(v) if isinstance(v, list) else v}")
            for k, v in vars(args).items() if k not in ("out", "doc", "write_models", "fixed") and v != []),
        "budget": budget, "methods": args.methods, "variants": args.variants,
        "variant_descriptions": {v: VARIANTS[v]["description"] for v in args.variants},
        "control_periods": {v: control_period(v) for v in args.variants},
        "alpha_grids": {v: {m: alpha_grid(m, v) for m in args.methods} for v in args.variants},
        "fixed_hparams": {m: {k: x for k, x in planned_hparams(m, 0.0, args.fixed[m]).items() if k != "alpha"}
                          for m in args.methods},
        "greedy_steps": tasks.get(TASK).greedy_steps,
        "tuning": [], "choice": {}, "evaluation": {},
        "machine": platform.processor() or platform.machine(),
    }
    def run(method, variant, alpha, seed, trials, model_dir):
        wanted = {"variant": variant, "method": method, "alpha": alpha, "seed": seed, "trials": trials,
                  "steps": args.steps, "hparams": planned_hparams(method, alpha, args.fixed[method])}
        for row in previous:
            if _same_run(row, wanted):
                return row
        row = train(method, variant, alpha, seed, trials, args.steps, model_dir, args.fixed[method])
        print(f"{variant:12s} {method:6s} α={alpha:<8g} seed={seed} final={_pm(row['final_average_reward'])} m/step "
              f"greedy={_pm(row['greedy_speed_m_per_s'], 3)} m/s{' STOPPED' if row['stopped'] else ''} "
              f"({row['wall_seconds']:.0f}s)", flush=True)
        return row

    with tempfile.TemporaryDirectory(prefix="crawler-variants-") as tmp:
        model_dir = Path(tmp)
        for variant in args.variants:
            for method in args.methods:
                rows = []
                for alpha in alpha_grid(method, variant):
                    rows.append(run(method, variant, alpha, args.tuning_seed, args.tuning_trials, model_dir))
                    report["tuning"].append(rows[-1])
                    write_json(args.out, report)
                best = choose(rows)
                report["choice"].setdefault(variant, {})[method] = None if best is None else best["alpha"]
                if best is not None:
                    row = run(method, variant, best["alpha"], args.eval_seed, args.eval_trials, model_dir)
                    report["evaluation"].setdefault(variant, {})[method] = row
                write_json(args.out, report)
            print(f"{variant}: {ordering(report['evaluation'].get(variant, {}))}", flush=True)
    report["ordering"] = {v: ordering(report["evaluation"].get(v, {})) for v in args.variants}
    report["total_wall_seconds"] = time.perf_counter() - started
    report["sum_of_run_wall_seconds"] = sum(r["wall_seconds"] for r in report["tuning"]) + sum(
        r["wall_seconds"] for v in report["evaluation"].values() for r in v.values())
    write_json(args.out, report)
    write_doc(args.doc, report)
    print(f"total wall {report['total_wall_seconds']:.0f}s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
