"""tools/tuning_corners.py: the farthest points a tuning reaches, and the check run at them."""

from __future__ import annotations

import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

import tuning_corners  # noqa: E402


def test_the_corners_are_three_lattice_steps_out_within_the_bounds():
    """CMA-ES on Hopper (n = 33): σ₀ = 0.5 × (√10)^±3, and λ = λ₀ 2^±3 with λ₀ = 4 + ⌊3 ln 33⌋ = 14, the
    lower one (1.75) held at the bound λ = 2: the population of 112 is what a tuning can ask for."""
    lam = 4 + math.floor(3 * math.log(33))
    got = tuning_corners.corners("cma-es", "hopper")
    assert {(p["init_std"], p["population"]) for p in got} == {
        (float(f"{0.5 * 10 ** s:.4g}"), pop) for s in (-1.5, 1.5) for pop in (2, lam * 8)}  # 4 digits, as the grid


def test_every_corner_of_a_learner_checks_out(capsys):
    assert tuning_corners.main(["--task", "lqr", "--methods", "npg-w", "--steps", "300"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert sum(line.endswith(": ok") for line in lines) == 4 and lines[-1] == "0 corner(s) failed"
