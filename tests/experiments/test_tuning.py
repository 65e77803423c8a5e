"""The tuning's grid, its extension rounds and its choice (npgpe.experiments.tuning) on hand-made
scores, each against what the rule says, worked out by hand."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from npgpe.experiments import bench, tuning
from npgpe.training import controller_for, default_hparams


@pytest.mark.parametrize("task", ["swimmer", "hopper"])
def test_an_episodic_task_tunes_step_and_exploration_not_the_horizon(task):
    """On a suite task a candidate is one whole episode, so H would tune nothing."""
    for method in bench.all_methods():
        grid = bench.tuning_grid(method, task)
        assert len(grid) == 9 and "horizon" not in grid[0], (method, grid[0])
        defaults = default_hparams(method, task)
        first, second = tuning.axes(method, task)
        if method in tuning.TUNED_STEP:
            assert (first.key, second.key) == (tuning.TUNED_STEP[method], tuning.EXPLORATION[method])
        if second.key == "population":  # λ₀ = 4 + ⌊3 ln n⌋ (Wierstra et al. 2014; Hansen's CMA-ES)
            base = 4 + math.floor(3 * math.log(controller_for(task).n_params))
            assert second.values == (math.floor(base / 2 + 0.5), base, 2 * base)
        else:
            assert grid[4] == {k: pytest.approx(defaults[k], rel=1e-3) for k in grid[4]}


def test_extension_adds_the_missing_neighbours_of_the_best_and_marks_the_axes():
    # npg-w on the LQR: init_std (0.25, 0.5, 1) × alpha (0.0006325, 0.002, 0.006325)
    grid = bench.tuning_grid("npg-w", "lqr")
    centre = grid[4]
    new, status = tuning.extension("npg-w", "lqr", centre, grid)
    assert new == [] and status == {"init_std": "interior", "alpha": "interior"}
    corner = {"init_std": 1.0, "alpha": 0.006325}
    new, status = tuning.extension("npg-w", "lqr", corner, grid)
    assert new == [{"init_std": 2.0, "alpha": 0.006325}, {"init_std": 1.0, "alpha": 0.02}]
    assert status == {"init_std": "edge", "alpha": "edge"}
    # an extension point that became the best: its line along the other axis holds only itself
    far = {"init_std": 2.0, "alpha": 0.006325}
    new, status = tuning.extension("npg-w", "lqr", far, grid + [far])
    assert new == [{"init_std": 4.0, "alpha": 0.006325}, {"init_std": 2.0, "alpha": 0.002},
                   {"init_std": 2.0, "alpha": 0.02}]


def test_an_extension_stops_at_the_stated_bound():
    # H on a continuing task stays within [10, 1000]: from H = 12 the next shorter, 6, is beyond it
    axis = tuning.axes("ars", "lqr")[0]
    assert axis.key == "horizon" and axis.neighbours(12) == (None, 24) and axis.neighbours(800) == (400, None)
    step = bench.TUNED_STEP["ars"]
    best = {"horizon": 12, step: 0.02}
    new, status = tuning.extension("ars", "lqr", best, [best, {"horizon": 24, step: 0.02}])
    assert status["horizon"] == "edge: bound" and {"horizon": 6, step: 0.02} not in new


def test_the_choice_is_the_best_lower_quartile_and_a_missing_score_is_the_worst():
    lucky = {"scores": [10.0, 10.0, 0.0, 0.0], "eligible": True}  # mean 5, lower quartile 0
    steady = {"scores": [3.0, 3.0, 3.0, 4.0], "eligible": True}  # mean 3.25, lower quartile 3
    assert tuning.select([lucky, steady]) == 1
    assert tuning.lower_quartile([0.0, 10.0]) == 2.5  # a quarter of the way from the lower to the upper
    # a trial without a score (NaN) is the worst of all trials here (−1), not left out
    gap = {"scores": [5.0, 5.0, 5.0, math.nan], "eligible": True}  # as [5, 5, 5, −1]: quartile 3.5
    low = {"scores": [-1.0, 3.2, 3.2, 3.2], "eligible": True}  # quartile 2.15
    assert tuning.lower_quartile([5, 5, 5, -1]) == pytest.approx(np.quantile([5, 5, 5, -1], 0.25)) == 3.5
    assert tuning.select([low, gap]) == 1
    assert tuning.select([low, {"scores": [5.0, 5.0, math.nan, math.nan], "eligible": True}]) == 0  # as 5, 5, −1, −1
    # a diverged point is never chosen, however good its numbers; none eligible: None
    assert tuning.select([{"scores": [99.0], "eligible": False}, steady]) == 1
    assert tuning.select([{"scores": [99.0], "eligible": False}]) is None


def test_choose_reads_each_trial_from_its_run_and_a_trial_without_a_score_is_the_worst(tmp_path):
    """The rule through ``bench.choose``, on result.json files as a tuning writes them: a point whose
    fourth trial has no score (an episodic trial in which no episode ended) counts it as the worst
    trial of the tuning (−5 here), so its lower quartile is −5 + ¾ (5 + 5) = 2.5 and it wins over the
    points whose trials all score 1, and over the one whose mean (2) is higher than theirs but whose
    two worst trials are −5."""

    grid = bench.tuning_grid("npg-w", "lqr")
    per_trial = {4: [5.0, 5.0, 5.0, math.nan], 0: [9.0, 9.0, -5.0, -5.0]}
    rows = []
    for i, point in enumerate(grid):
        scores = per_trial.get(i, [1.0, 1.0, 1.0, 1.0])
        cell = tmp_path / "cells" / f"c{i}"
        cell.mkdir(parents=True)
        (cell / "result.json").write_text(json.dumps({"final_average_reward_per_trial": scores}))
        rows.append({"task": "lqr", "learner": "npg-w", "status": "done", "diverged": False,
                     "final_average_reward": float(np.mean(scores)), "hparams": json.dumps(point),
                     "run_dir": f"cells/c{i}"})
    entry = bench.choose(rows, budget=500, trials=4, out=tmp_path)["tasks"]["lqr"]["npg-w"]
    assert entry["hparams"] == grid[4] and entry["tuning_final_lower_quartile"] == pytest.approx(2.5)
    assert entry["axes"] == {"init_std": "interior", "alpha": "interior"}
    # without the run directories only each row's mean is known: the NaN point is then no choice, and
    # the point of mean 2 (trials 9, 9, −5, −5) wins
    fallback = bench.choose(rows, budget=500, trials=4)["tasks"]["lqr"]["npg-w"]
    assert fallback["hparams"] == grid[0]


def test_an_integer_axis_stays_on_its_lattice():
    """λ₀ = 17 (HalfCheetah, n = 102): the grid 9, 17, 34; 9's neighbours are 4 and 17 (not 18), so a
    best at 9 adds only 4, outward."""
    axis = tuning.axes("cma-es", "halfcheetah")[1]
    assert axis.key == "population" and axis.values == (9, 17, 34)
    assert axis.neighbours(9) == (4, 17) and axis.neighbours(34) == (17, 68)
    best = {"init_std": 0.5, "population": 9}
    new, status = tuning.extension("cma-es", "halfcheetah", best, bench.tuning_grid("cma-es", "halfcheetah"))
    assert new == [{"init_std": 0.5, "population": 4}] and status == {"init_std": "interior", "population": "edge"}


def test_the_reduced_grid_tunes_the_step_alone_around_a_choice():
    """Around a choice made at another budget: three lattice points of the step (the same lattice as the
    3 × 3 grid's, so 0.006325's neighbours are 0.002 and 0.02), the other axis held at its choice."""
    chosen = {"init_std": 1.0, "alpha": 0.006325}
    assert bench.tuning_grid("npg-w", "lqr", chosen) == [{"init_std": 1.0, "alpha": a} for a in (0.002, 0.006325, 0.02)]
    # an episodic method on a continuing task: H held, its step tuned
    step = tuning.TUNED_STEP["ars"]
    default = default_hparams("ars", "lqr")[step]
    points = bench.tuning_grid("ars", "lqr", {"horizon": 400, step: default})
    assert [p["horizon"] for p in points] == [400] * 3
    assert [p[step] for p in points] == pytest.approx([default * 10 ** -0.5, default, default * 10 ** 0.5], rel=1e-3)
    # on the suite the step is the first axis and the exploration (here λ) is held
    points = bench.tuning_grid("cma-es", "halfcheetah", {"init_std": 0.5, "population": 34})
    assert {p["population"] for p in points} == {34} and len(points) == 3
    # a method the table leaves out: the reduced grid around its defaults (the 3 × 3 grid's middle column)
    assert bench.tuning_grid("npg-w", "lqr", {}) == bench.tuning_grid("npg-w", "lqr")[3:6]


def test_the_reduced_grid_extends_along_the_step_and_refuses_values_beyond_the_bounds():
    chosen = {"init_std": 1.0, "alpha": 0.006325}
    tried = bench.tuning_grid("npg-w", "lqr", chosen)
    top = {"init_std": 1.0, "alpha": 0.02}
    new, status = tuning.extension("npg-w", "lqr", top, tried, chosen)
    assert new == [{"init_std": 1.0, "alpha": 0.06325}] and status == {"alpha": "edge"}
    new, status = tuning.extension("npg-w", "lqr", chosen, tried, chosen)
    assert new == [] and status == {"alpha": "interior"}
    default = default_hparams("npg-w", "lqr")["alpha"]
    for bad in ({"alpha": -1.0}, {"alpha": default * 1e3}, {"init_std": "wide"}, {"alpha": True}):
        with pytest.raises(ValueError, match="bounds"):
            bench.tuning_grid("npg-w", "lqr", bad)


def test_choose_around_a_table_marks_the_held_axis_and_keeps_its_value():
    chosen = {"init_std": 1.0, "alpha": 0.006325}
    grid = bench.tuning_grid("npg-w", "lqr", chosen)
    means = [1.0, 3.0, 2.0]
    rows = [{"task": "lqr", "learner": "npg-w", "status": "done", "diverged": False, "final_average_reward": m,
             "hparams": json.dumps(p)} for p, m in zip(grid, means)]
    table = bench.choose(rows, budget=500, trials=1, around={"lqr": {"npg-w": chosen}}, around_source="t.json")
    entry = table["tasks"]["lqr"]["npg-w"]
    assert entry["hparams"] == grid[1] and entry["axes"] == {"alpha": "interior", "init_std": "held"}
    assert table["tuning"]["around"] == "t.json" and "reduced grid" in table["description"]
    assert "around" not in bench.choose(rows, budget=500, trials=1)["tuning"]


def test_a_lattice_value_rounded_onto_a_bound_lies_within_it():
    """Two decades below the default, the lattice value rounded to 4 digits may fall a hair below the
    float bound (vpg-u on the LQR: 3e-07 against 3.0000000000000004e-07); it is within it."""
    step = next(a for a in tuning.axes("vpg-u", "lqr") if a.key == "alpha")
    bound = step.at(-4)
    assert bound == pytest.approx(step.low, rel=1e-9) and step.contains(bound)
    assert not step.contains(step.low * 0.99) and step.neighbours(bound)[0] is None
    held = bench.tuning_grid("vpg-u", "lqr", {"alpha": bound, "init_std": default_hparams("vpg-u", "lqr")["init_std"]})
    assert [p["alpha"] for p in held] == [bound, step.at(-3)]  # the one below is beyond the bound


def test_a_method_the_table_leaves_out_is_held_at_its_default_and_says_so():
    grid = bench.tuning_grid("npg-w", "lqr", {})
    rows = [{"task": "lqr", "learner": "npg-w", "status": "done", "diverged": False, "final_average_reward": m,
             "hparams": json.dumps(p)} for p, m in zip(grid, [1.0, 3.0, 2.0])]
    entry = bench.choose(rows, budget=500, trials=1, around={"lqr": {}}, around_source="t.json")["tasks"]["lqr"]["npg-w"]
    assert entry["axes"]["init_std"] == "held: default"
