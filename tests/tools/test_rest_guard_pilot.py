"""tools/rest_guard_pilot.py: a guard move leaves every rest point of the controller with ρ ≥ ρ_min, checked
with the exact ideal-servo solver (``rest_points.rest_points``, Newton in the activations), not the measured-map
search the guard itself uses; the smallest move is taken, and none where none is needed."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

import npgpe  # noqa: F401

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))
spec = importlib.util.spec_from_file_location("rest_guard_pilot", ROOT / "tools" / "rest_guard_pilot.py")
guard = importlib.util.module_from_spec(spec)
spec.loader.exec_module(guard)
import rest_points  # noqa: E402

G = np.linspace(0.0, 1.0, 51)
IDENTITY = np.stack(np.meshgrid(G, G, indexing="ij"), axis=-1)  # an ideal servo: T(u) = u


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("moves", [(2, 5), tuple(range(6))])
def test_a_move_leaves_no_rest_point_below_rho_min_by_the_exact_solver(seed, moves):
    rng = np.random.default_rng(seed)
    w = rng.normal(0.0, 1.0, 6)  # low gains: a single stable rest point
    assert any(p["stable"] for p in rest_points.rest_points(w, 2))
    delta, after = guard.guard_move(w, IDENTITY, 1.5, moves)
    if delta is None:  # then no allowed single-weight change of STEPS leaves every rest point unstable enough
        for step in (guard.STEPS[0], 1.0, guard.STEPS[-1]):
            for index in moves:
                for sign in (-1.0, 1.0):
                    trial = w.copy()
                    trial[index] += sign * step
                    assert min(p["rho"] for p in rest_points.rest_points(trial, 2)) < 1.5 + 1e-6
        return
    assert np.count_nonzero(delta) == 1 and np.flatnonzero(delta)[0] in moves
    exact = rest_points.rest_points(w + delta, 2)
    assert exact and min(p["rho"] for p in exact) >= 1.5 - 1e-6
    assert after == pytest.approx(min(p["rho"] for p in exact), rel=1e-4)
    smaller = [s for s in guard.STEPS if s < abs(delta[np.flatnonzero(delta)[0]])]
    for step in smaller:  # no smaller step of any allowed weight would do
        for index in moves:
            for sign in (-1.0, 1.0):
                trial = w.copy()
                trial[index] += sign * step
                assert min(p["rho"] for p in rest_points.rest_points(trial, 2)) < 1.5 + 1e-6


def test_no_move_where_every_rest_point_is_unstable_enough():
    w = np.array([-12.0, 0.0, 6.0, 0.0, -12.0, 6.0])  # u_i = σ(−12 q_i + 6): the rest point q = ½, ρ = 3
    assert min(p["rho"] for p in rest_points.rest_points(w, 2)) == pytest.approx(3.0, rel=1e-9)
    delta, after = guard.guard_move(w, IDENTITY, 1.5)
    assert delta is not None and not delta.any() and after == pytest.approx(3.0, rel=1e-4)


def test_a_saturated_shoulder_is_moved_by_its_bias_to_the_smallest_change_that_does():
    # u1 = σ(−12 q1 + 14), the elbow constant: the rest point's ρ = 12 q1(1 − q1) is 0.69 (q1 near 1); the
    # bias lowered by 2 gives σ(−12 q1 + 12), ρ = 1.50; by 1.5, ρ < 1.5 (the exact solver says both)
    w = np.array([-12.0, 0.0, 14.0, 0.0, 0.0, 0.0])
    delta, after = guard.guard_move(w, IDENTITY, 1.5)
    assert delta.tolist() == [0.0, 0.0, -2.0, 0.0, 0.0, 0.0]
    assert min(p["rho"] for p in rest_points.rest_points(w + delta, 2)) == pytest.approx(after, rel=1e-4)
    assert after >= 1.5
    lower = w.copy()
    lower[2] -= 1.5
    assert rest_points.rest_points(lower, 2)[0]["rho"] < 1.5
