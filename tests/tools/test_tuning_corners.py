"""tools/tuning_corners.py: the farthest points a tuning reaches, and the check run at them."""

from __future__ import annotations

import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

import tuning_corners  # noqa: E402


def test_the_farthest_points_are_three_lattice_steps_out_on_one_axis():
    """CMA-ES on Hopper (n = 33): σ₀ = 0.5 × (√10)^k and λ = λ₀ 2^k with λ₀ = 4 + ⌊3 ln 33⌋ = 14 (rounded
    to the grid's 4 digits and to integers, halves up): k = ±3 on one axis, ±1 on the other. λ = 112 is
    what a tuning can ask for there."""
    lam = 4 + math.floor(3 * math.log(33))
    sigma = {k: float(f"{0.5 * 10 ** (k / 2):.4g}") for k in (-3, -1, 1, 3)}
    population = {k: math.floor(lam * 2.0 ** k + 0.5) for k in (-3, -1, 1, 3)}
    expected = {(sigma[a], population[b]) for a in (-3, 3) for b in (-1, 1)} | {
        (sigma[a], population[b]) for a in (-1, 1) for b in (-3, 3)}
    got = tuning_corners.corners("cma-es", "hopper")
    assert len(got) == 8 and {(p["init_std"], p["population"]) for p in got} == expected
    assert max(p["population"] for p in got) == 112


def test_a_farthest_point_beyond_a_bound_is_the_last_lattice_point_within_it():
    from npgpe.experiments.tuning import Axis

    axis = Axis("population", 10, 2.0, 2, 160, integer=True)  # 10 × 2^-3 = 1.25 rounds to 1, below 2
    assert tuning_corners._within(axis, -3) == 3 and tuning_corners._within(axis, 3) == 80


def test_every_corner_of_a_learner_checks_out(capsys):
    assert tuning_corners.main(["--task", "lqr", "--methods", "npg-w", "--steps", "300"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert sum(line.endswith(": ok") for line in lines) == 8 and lines[-1] == "0 point(s) failed"
