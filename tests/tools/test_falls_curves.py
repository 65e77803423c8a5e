"""tools/falls_curves.py: the curves of crawler_falls measurements side by side, checked against a direct
computation on hand-made parts, and its bad input answered in one line."""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

import falls_curves  # noqa: E402


def _measurement(folder: Path, learner: str, curves: np.ndarray, greedy: list[float], part_size: int = 2,
                 falls: int = 0) -> Path:
    """A crawler_falls --out folder: config.json, parts of ``part_size`` trials (written out of order), summary.json."""
    folder.mkdir(parents=True)
    trials = list(range(curves.shape[0]))
    (folder / "config.json").write_text(json.dumps({"trials": trials, "part_size": part_size}))
    for first in reversed(range(0, len(trials), part_size)):
        chunk = trials[first:first + part_size]
        np.savez(folder / f"part-{first:04d}.npz", trials=np.array(chunk), window_reward=curves[chunk])
    final = curves[:, -1:].mean(1).tolist()
    (folder / "summary.json").write_text(json.dumps({
        "learner": learner, "hparams": {"alpha": 0.1}, "seed": 7, "window": 1000,
        "final_average_reward": {"per_trial": final}, "greedy_reward": {"per_trial": greedy},
        "falls": [{"trial": i} for i in range(falls)]}))
    return folder


def test_means_crossings_and_t_against_a_direct_computation(tmp_path):
    rng = np.random.default_rng(0)
    steps = np.arange(1, 11)
    slow = 0.005 * steps + rng.normal(0, 0.002, (5, 10))          # rises, passes `fast` at window 7
    fast = 0.03 + 0.0 * steps + rng.normal(0, 0.0005, (5, 10))
    a = _measurement(tmp_path / "a", "npg-w", slow, [0.05, 0.04, 0.06, 0.05, 0.055], falls=0)
    b = _measurement(tmp_path / "b", "npg-u", fast, [0.03, 0.0, 0.04, 0.03, 0.02], falls=2)
    out = tmp_path / "c.json"
    assert falls_curves.main([str(a), str(b), "--at", "2000,10000", "--out-json", str(out),
                              "--figure", str(tmp_path / "f.png")]) == 0
    result = json.loads(out.read_text())
    w = result["learners"]["npg-w"]
    column = slow[:, 1]
    assert w["window_reward_at"]["2000"]["mean"] == pytest.approx(statistics.mean(column))
    assert w["window_reward_at"]["2000"]["se"] == pytest.approx(statistics.stdev(column) / 5 ** 0.5)
    assert result["learners"]["npg-u"]["falls"] == 2
    assert result["learners"]["npg-u"]["greedy"]["median"] == pytest.approx(0.03)
    mean_slow, mean_fast = slow.mean(0), fast.mean(0)
    last_below = max(i for i in range(10) if mean_slow[i] <= mean_fast[i])
    pair = next(p for p in result["pairs"] if p["a"] == "npg-w" and p["b"] == "npg-u")
    assert pair["passes_for_good_at_step"] == 1000 * (last_below + 2)
    assert next(p for p in result["pairs"] if p["a"] == "npg-u")["passes_for_good_at_step"] is None
    g1, g2 = [0.05, 0.04, 0.06, 0.05, 0.055], [0.03, 0.0, 0.04, 0.03, 0.02]
    welch = (statistics.mean(g1) - statistics.mean(g2)) / (statistics.variance(g1) / 5 + statistics.variance(g2) / 5) ** 0.5
    assert pair["greedy_welch_t"] == pytest.approx(welch)
    assert (tmp_path / "f.png").stat().st_size > 1000


def test_passes_for_good_is_the_last_crossing_not_the_first():
    steps = np.array([10, 20, 30, 40, 50])
    a = np.array([0.0, 2.0, 0.0, 2.0, 2.0])
    b = np.ones(5)
    assert falls_curves.passes_for_good(a, b, steps) == 40
    assert falls_curves.passes_for_good(b + 1, b, steps) == 10
    assert falls_curves.passes_for_good(a[::-1], b, steps) is None


def test_an_unfinished_measurement_a_missing_folder_and_an_absent_step_are_one_line_errors(tmp_path, capsys):
    curves = np.zeros((4, 10))
    part = _measurement(tmp_path / "p", "nac-u", curves, [0.0] * 4)
    (part / "part-0002.npz").unlink()
    assert falls_curves.main([str(part)]) == 2
    assert "1 of 2 parts" in capsys.readouterr().err
    assert falls_curves.main([str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err
    whole = _measurement(tmp_path / "w", "nac-u", curves, [0.0] * 4)
    assert falls_curves.main([str(whole), "--at", "2500"]) == 2
    err = capsys.readouterr().err
    assert "2500" in err and len(err.strip().splitlines()) == 1


def test_the_committed_fig4_comparison_is_what_its_command_computes_from_the_committed_runs(tmp_path):
    folders = [ROOT / "docs/results/falls" / f"tuned100k-{name}-4747" for name in ("npg-w", "npg-u", "nac-u")]
    out = tmp_path / "again.json"
    assert falls_curves.main([*map(str, folders), "--out-json", str(out)]) == 0
    assert json.loads(out.read_text()) == json.loads((ROOT / "docs/results/fig4_tuned100k_curves.json").read_text())
