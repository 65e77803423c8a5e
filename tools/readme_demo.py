"""The README's main job, run as the README writes it, and the numbers the README quotes from it.

Reads the training command from the README's first code block (the part after its last ``&&``),
runs it with ``--out`` pointed at ``--run`` (or, with ``--no-train``, reads a run already there),
and writes what the README says of that run to ``--out-json``: each trial's final average reward
(last 10 % of the steps, m per 0.2 s step, while exploring), its greedy speed from rest (the run's
own greedy evaluation, 500 steps, in m/s), and the greedy speed once moving (tools/greedy_start.py's
100 steps of noise of std 0.1 first). tools/doc_numbers.py checks the README against that file; the
slow test tests/tools/test_readme_demo.py reruns the demo and checks the file.

    python tools/readme_demo.py [--run runs/demo] [--no-train] [--out-json docs/results/readme_demo.json]
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import tasks  # noqa: E402
from greedy_start import speeds  # noqa: E402
from npgpe.training import load_run, write_json  # noqa: E402

#: tools/greedy_start.py's defaults: 100 noisy steps (std 0.1), then 600 greedy ones, the last 400 counted.
KICK_STEPS, KICK_STD, STEPS, COUNT = 100, 0.1, 600, 400
#: The README's claim (issue: "every trial crawling, each greedy ≥ 0.15 m/s").
CRAWLING_M_PER_S = 0.15


def readme_command(readme: Path) -> list[str]:
    """The README's main job: the first code block's first line, after its last ``&&``."""
    block = re.search(r"```bash\n(.*?)```", readme.read_text(), flags=re.S)
    if block is None:
        raise ValueError(f"{readme} has no bash code block")
    words = shlex.split(block.group(1).splitlines()[0].rsplit("&&", 1)[-1])
    if words[:2] != ["npgpe", "train"] or "--out" not in words:
        raise ValueError(f"{readme}'s first command is not an `npgpe train ... --out DIR`")
    return words


def summary(run_dir: Path, command: list[str]) -> dict:
    run = load_run(run_dir)
    result = run.result
    period = tasks.get(run.config.task).control_period
    params = np.asarray(result["final_mean_params"], dtype=float)
    moving = speeds(run.config.task, params, run.config.seed, KICK_STEPS, KICK_STD, STEPS, COUNT)
    greedy = [g / period for g in result["greedy_average_reward_per_trial"]]
    return {
        "description": "the README's main job (its first command); final = average reward over the last 10 % "
                       "of the steps while exploring, m per 0.2 s step; greedy = the run's greedy evaluation "
                       f"from rest ({result['greedy_steps']} steps), m/s; greedy_once_moving = tools/greedy_start.py "
                       f"({KICK_STEPS} steps of noise std {KICK_STD}, then {STEPS} greedy, the last {COUNT}), m/s",
        "command": " ".join(command),
        "config": run.config.to_json(),
        "versions": result.get("versions"),
        "final_m_per_step": result["final_average_reward_per_trial"],
        "greedy_m_per_s": greedy,
        "greedy_once_moving_m_per_s": moving.tolist(),
        "trials_crawling_greedy": int(sum(g >= CRAWLING_M_PER_S for g in greedy)),
        "crawling_threshold_m_per_s": CRAWLING_M_PER_S,
        "empirical_optimum_m_per_step": tasks.get(run.config.task).reference["empirical_optimum"],
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=ROOT / "runs" / "demo")
    parser.add_argument("--no-train", action="store_true", help="read the run already in --run")
    parser.add_argument("--out-json", type=Path, default=ROOT / "docs" / "results" / "readme_demo.json")
    args = parser.parse_args(argv)
    try:
        command = readme_command(ROOT / "README.md")
        run_command = [*command]
        run_command[command.index("--out") + 1] = str(args.run)
        if not args.no_train:
            done = subprocess.run(run_command, cwd=ROOT)
            if done.returncode != 0:
                raise ValueError(f"the README's command exited {done.returncode}")
        payload = summary(args.run, command)
    except (ValueError, OSError) as error:
        print(f"readme_demo: error: {error}", file=sys.stderr)
        return 2
    write_json(args.out_json, payload)
    print(f"final m/step {np.round(payload['final_m_per_step'], 3).tolist()}, greedy m/s "
          f"{np.round(payload['greedy_m_per_s'], 2).tolist()}, once moving "
          f"{np.round(payload['greedy_once_moving_m_per_s'], 2).tolist()} -> {args.out_json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
