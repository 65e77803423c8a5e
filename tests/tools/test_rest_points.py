"""tools/rest_points.py: the rest points q* = σ(A q* + b) of the crawler's controller, checked against a
one-dimensional reduction of the same equations and a finite-difference Jacobian; the physics check
against the run's own greedy speed and a controller whose only rest point is stable."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import npgpe

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("rest_points", ROOT / "tools" / "rest_points.py")
rest_points = importlib.util.module_from_spec(spec)
spec.loader.exec_module(rest_points)


def _sigma(z):
    return 1.0 / (1.0 + np.exp(-z))


def _roots_by_reduction(w: np.ndarray) -> list[np.ndarray]:
    """m = 2, in the activations z = A q + b: the first equation gives q2 from z1,
    q2 = (z1 − a11 σ(z1) − b1) / a12, the second z2 = a21 σ(z1) + a22 q2 + b2, and the rest points are the
    roots of g(z1) = σ(z2) − q2 (none with q2 outside (0, 1), where σ cannot reach): its sign changes
    along z1, refined by bisection."""
    (a11, a12, b1), (a21, a22, b2) = w.reshape(2, 3)

    def q2_of(z1):
        return (z1 - a11 * _sigma(z1) - b1) / a12

    def g(z1):
        q2 = q2_of(z1)
        return _sigma(a21 * _sigma(z1) + a22 * q2 + b2) - q2

    bound = abs(a11) + abs(a12) + abs(b1)
    z1 = np.linspace(-bound - 1, bound + 1, 400_001)  # z1 = a11 q1 + a12 q2 + b1 is bounded
    v = g(z1)
    roots = []
    for i in np.flatnonzero(np.sign(v[:-1]) != np.sign(v[1:])):
        lo, hi = z1[i], z1[i + 1]
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if np.sign(g(mid)) == np.sign(g(lo)) else (lo, mid)
        roots.append(np.array([_sigma(lo), q2_of(lo)]))
    return roots


@pytest.mark.parametrize("seed", range(12))
def test_rest_points_equal_an_independent_reduction(seed):
    rng = np.random.default_rng(seed)
    w = rng.normal(0.0, [8.0, 8.0, 4.0, 8.0, 8.0, 4.0])  # the size of trained crawler weights
    found = rest_points.rest_points(w, 2)
    expected = _roots_by_reduction(w)
    assert len(found) == len(expected) >= 1, (found, expected)
    for point, q in zip(found, sorted(expected, key=tuple)):
        assert np.allclose(point["q"], q, atol=1e-7)


def test_several_rest_points_are_all_found():
    # self-exciting units (a_ii = 12, b_i = −6): three rest points per axis, nine in all
    w = np.array([12.0, 0.0, -6.0, 0.0, 12.0, -6.0])
    found = rest_points.rest_points(w, 2)
    assert len(found) == 9
    assert sum(p["stable"] for p in found) == 4  # the corners; the centre and the edges' middles are not


@pytest.mark.parametrize("m, seed", [(2, 0), (2, 5), (3, 1), (3, 7)])
def test_eigenvalues_are_those_of_the_maps_finite_difference_jacobian(m, seed):
    rng = np.random.default_rng(100 + seed)
    w = rng.normal(0.0, 6.0, m * (m + 1))
    a, b = w.reshape(m, m + 1)[:, :m], w.reshape(m, m + 1)[:, m]
    for point in rest_points.rest_points(w, m, grid=5):
        q = np.array(point["q"])
        assert np.allclose(_sigma(a @ q + b), q, atol=1e-10)
        h = 1e-6
        jac = np.column_stack([(_sigma(a @ (q + h * e) + b) - _sigma(a @ (q - h * e) + b)) / (2 * h)
                               for e in np.eye(m)])
        eig = np.linalg.eigvals(jac)
        got = np.array([complex(re, im) for re, im in point["eigenvalues"]])
        assert np.allclose(sorted(abs(eig)), sorted(abs(got)), rtol=1e-5, atol=1e-8)
        assert point["rho"] == pytest.approx(max(abs(eig)), rel=1e-5, abs=1e-8)
        assert point["stable"] == (max(abs(eig)) < 1)


def _tool(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "tools" / "rest_points.py"), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def test_physics_from_reset_is_the_runs_greedy_speed_and_a_constant_controller_stays(tmp_path):
    result = npgpe.train({"task": "crawler", "learner": "npg-u", "steps": 300, "trials": 2, "seed": 3,
                          "greedy_steps": 60}, out=tmp_path / "run")
    out = _tool(str(tmp_path / "run"), "--steps", "60", "--count", "60", "--grid", "11",
                "--out", str(tmp_path / "r.json"))
    assert out.returncode == 0, out.stderr
    import json
    thetas = json.loads((tmp_path / "r.json").read_text())["thetas"]
    for k, theta in enumerate(thetas):
        assert theta["from_reset"] == pytest.approx(result["greedy_average_reward_per_trial"][k], rel=1e-9, abs=1e-12)
        assert len(theta["rest_points"]) >= 1
    # a constant controller (A = 0): its one rest point is its output, with J = 0; the robot stays there
    q0 = np.array([0.3, 0.7])
    w = np.array([0.0, 0.0, np.log(q0[0] / (1 - q0[0])), 0.0, 0.0, np.log(q0[1] / (1 - q0[1]))])
    (point,) = rest_points.rest_points(w, 2)
    assert np.allclose(point["q"], q0) and point["rho"] == 0.0 and point["stable"]
    speed, motion = rest_points.rest_speeds("crawler", [(w, q0)], 0, 10, 50, 50)
    assert abs(speed[0]) < 1e-4 and motion[0] < rest_points.STILL_JOINTS / 10


@pytest.mark.parametrize("args, words", [(["--count", "0"], "--count"), ([], "does not exist")])
def test_bad_input_is_one_line(tmp_path, args, words):
    out = _tool(str(tmp_path / "missing"), *args)
    assert out.returncode == 2 and words in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr


@pytest.mark.parametrize("seed", range(6))
def test_measured_rest_points_with_an_ideal_servo_are_the_exact_ones(seed):
    # a servo map that is the identity (bilinear interpolation reproduces it exactly): the lattice search
    # on u = ψ(T(u)) with finite-difference T' must find what Newton's method on z = A σ(z) + b finds
    w = np.random.default_rng(50 + seed).normal(0.0, [8.0, 8.0, 4.0, 8.0, 8.0, 4.0])
    g = np.linspace(0.0, 1.0, 21)
    identity = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1)
    exact = rest_points.rest_points(w, 2)
    measured = rest_points.rest_points_measured(w, identity)
    assert len(measured) == len(exact) >= 1
    for m, e in zip(measured, exact):
        assert np.allclose(m["u"], e["q"], atol=1e-8) and np.allclose(m["q"], e["q"], atol=1e-8)
        assert m["rho"] == pytest.approx(e["rho"], rel=1e-5) and m["stable"] == e["stable"]


@pytest.mark.parametrize("seed", range(6))
def test_measured_rest_points_with_an_affine_servo_are_those_of_the_composed_controller(seed):
    # T(u) = M u + c (bilinear interpolation reproduces it exactly), M not symmetric: u* = σ(A T(u*) + b)
    # is the ideal-servo rest point of A' = A M, b' = A c + b, and J = diag(u(1 − u)) A M, so an
    # exchanged product (M A, or Mᵀ) or a wrong one-sided difference at the edges would show
    rng = np.random.default_rng(70 + seed)
    w = rng.normal(0.0, [8.0, 8.0, 4.0, 8.0, 8.0, 4.0])
    m_matrix = np.array([[0.85, 0.1], [-0.05, 0.7]]) + rng.normal(0.0, 0.05, (2, 2))
    c = np.array([0.05, -0.02])
    g = np.linspace(0.0, 1.0, 21)
    lattice = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1)
    table = lattice @ m_matrix.T + c
    a, b = w.reshape(2, 3)[:, :2], w.reshape(2, 3)[:, 2]
    composed = np.column_stack([a @ m_matrix, a @ c + b]).ravel()
    exact = rest_points.rest_points(composed, 2)
    measured = rest_points.rest_points_measured(w, table)
    assert len(measured) == len(exact) >= 1
    for got, e in zip(measured, exact):
        assert np.allclose(got["u"], e["q"], atol=1e-8)
        assert np.allclose(got["q"], m_matrix @ np.array(e["q"]) + c, atol=1e-8)
        expected = np.array(e["q"]) * (1 - np.array(e["q"]))
        eig = np.linalg.eigvals(expected[:, None] * (a @ m_matrix))
        assert np.allclose(sorted(np.abs(eig)), sorted(np.hypot(*np.array(got["eigenvalues"]).T)), rtol=1e-5,
                           atol=1e-9)


def test_summary_counts_each_theta_once_by_its_rest_points_and_its_start():
    def theta(label, rhos, motion, speed, final):
        return {"label": label, "from_reset_motion": motion, "from_reset": speed, "final": final,
                "rest_points": [{"rho": r, "stable": r < 1} for r in rhos]}
    thetas = [theta("a", [0.2], 0.0, 0.0, 0.07), theta("b", [0.1, 3.0], 0.5, 0.05, 0.06),  # stable: rests, starts
              theta("c", [2.0], 0.6, 0.06, 0.05), theta("d", [1.1], 0.0, 0.0, 0.04),  # unstable: starts, rests
              theta("e", [1.5], 0.3, -0.003, 0.03)]  # unstable, shuffles: starts without crawling
    out = rest_points.summary(thetas, 0.2)
    assert (out["stable_rests"], out["stable_starts"], out["unstable_starts"], out["unstable_rests"]) == (1, 1, 2, 1)
    assert (out["stable_crawls"], out["stable_does_not_crawl"], out["unstable_crawls"],
            out["unstable_does_not_crawl"]) == (1, 1, 1, 2)
    assert out["unstable_that_rest"] == [["d", 1.1]] and [x[0] for x in out["unstable_that_do_not_crawl"]] == ["d", "e"]
    assert [q["with_stable_rest_point"] for q in out["final_quartiles"]] == [0, 0, 1, 1]


def test_frozen_falls_and_optimum_files_are_read(tmp_path):
    import json
    q0 = np.array([0.3, 0.7])
    constant = [0.0, 0.0, float(np.log(q0[0] / (1 - q0[0]))), 0.0, 0.0, float(np.log(q0[1] / (1 - q0[1])))]
    frozen = {"trial": 5, "thetas": [{"held": "theta(100)", "stopped": 2, "stopped_in_window": [1, None, 3],
                                      "theta": constant + [0.1, 0.0, 0.1]}]}
    (tmp_path / "frozen.json").write_text(json.dumps(frozen))
    out = _tool(str(tmp_path / "frozen.json"), "--grid", "11", "--steps", "40", "--count", "20",
                "--out", str(tmp_path / "f.json"))
    assert out.returncode == 0, out.stderr
    (t,) = json.loads((tmp_path / "f.json").read_text())["thetas"]
    assert t["label"] == "trial 5, theta(100)" and t["stopped"] == "2 of 3"
    (point,) = t["rest_points"]
    assert point["stable"] and point["rho"] == pytest.approx(0.0, abs=1e-9) and point["stays"]
    (tmp_path / "optimum.json").write_text(json.dumps({"best_params": constant}))
    out = _tool(str(tmp_path / "optimum.json"), "--grid", "11", "--steps", "40", "--count", "20")
    assert out.returncode == 0 and out.stdout.startswith("optimum: "), out.stderr
    (tmp_path / "other.json").write_text(json.dumps([1, 2]))
    out = _tool(str(tmp_path / "other.json"))
    assert out.returncode == 2 and "neither" in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_bias_sweep_lowers_a_saturated_shoulder_until_its_rest_point_is_unstable():
    # identity servo; shoulder u1 = σ(−12 q1 + b1), elbow constant: J's eigenvalues are −12 q1(1 − q1) and 0,
    # with q1 solving logit(q1) + 12 q1 = b1. From b1 = 14 (q1 ≈ 0.93, |J| < 1) the first step of the
    # sweep that makes 12 q1(1 − q1) > 1 is b1 = 13
    g = np.linspace(0.0, 1.0, 21)
    identity = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1)
    w = np.array([-12.0, 0.0, 14.0, 0.0, 0.0, 0.0])

    def radius(b1):
        lo, hi = 0.5, 1.0 - 1e-12  # logit(q) + 12 q is increasing in q
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if np.log(mid / (1 - mid)) + 12 * mid < b1 else (lo, mid)
        return 12 * lo * (1 - lo)

    assert radius(14.0) < 1 and radius(13.5) < 1 < radius(13.0)
    result = rest_points.bias_sweep(w, identity)
    assert result["bias_change"] == -1.0
    assert result["rho"] == pytest.approx(radius(13.0), rel=1e-6)
    assert rest_points.bias_sweep(np.array([0.0, 0.0, 8.0, 0.0, 0.0, 0.0]), identity) == {"bias_change": None}
    assert rest_points.bias_sweep(np.array([-12.0, 0.0, 6.0, 0.0, 0.0, 0.0]), identity) is None  # none stable
