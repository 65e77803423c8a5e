"""The cost model behind ``npgpe list --task``: the ladder's numbers at its rungs, a log-log line
between them, checked by leaving a rung out, and the listing that shows it."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from npgpe.cli import main
from npgpe.training import cost_model

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"
LADDER = json.loads((RESULTS / "cost_ladder.json").read_text())["rows"]
#: The GPOMDP learners measured again side by side, the numpy path and the compiled kernels.
NUMPY, COMPILED = (json.loads((RESULTS / f"cost_ladder_gpomdp_{v}.json").read_text())["rows"]
                   for v in ("numpy", "compiled"))
#: npg-w-lowrank, timed beside npg-w (whose rows here come after the earlier ones, so they do not count).
LOWRANK = json.loads((RESULTS / "cost_ladder_lowrank.json").read_text())["rows"]
#: npg-w-episodic-sym timed beside npg-w-episodic, both paths, after npg-w-episodic stored its draws
#: instead of its natural gradients: these come first, so they replace npg-w-episodic's earlier rows.
EPISODIC = [json.loads((RESULTS / f"cost_ladder_episodic_{v}.json").read_text())["rows"] for v in ("numpy", "sym")]
#: In the order the model reads them: the first measurement of a cell wins.
SOURCES = [*EPISODIC, LADDER, NUMPY, COMPILED, LOWRANK]


def test_the_model_is_the_ladders_k1_rows():
    rows = [r for source in SOURCES for r in source]
    assert cost_model._model() == json.loads(json.dumps(cost_model.model_from_ladder(rows)))
    for compiled, source in ((True, COMPILED), (False, NUMPY), (False, EPISODIC[0]), (True, EPISODIC[1])):
        assert all(r["compiled"] == compiled for r in source if r.get("learner"))


def _rungs(compiled: bool):
    """The K = 1 rows of the measurements the model reads on one path, at four rungs."""
    seen, out = set(), []
    for r in (r for source in SOURCES for r in source):
        if r.get("trials") != 1 or r.get("learner") is None or bool(r.get("compiled")) != compiled:
            continue
        if (r["learner"], r["task"]) not in seen:
            seen.add((r["learner"], r["task"]))
            if "learner_seconds_per_step" in r and r["task"] in ("crawler", "hopper", "ant", "humanoid"):
                out.append(r)
    return out


@pytest.mark.parametrize("row", _rungs(compiled=True), ids=lambda r: f"{r['learner']}-{r['task']}")
def test_with_the_compiled_kernels_the_prediction_is_their_measurement(row):
    cost = cost_model.predict(row["learner"], row["n"], compiled=True)
    assert cost.seconds_per_step == pytest.approx(row["learner_seconds_per_step"], rel=1e-12)
    assert cost.bytes_per_trial == pytest.approx(row["state_bytes_per_trial"], rel=1e-12)


def test_the_learners_the_kernels_do_not_touch_read_the_same_either_way():
    for name in ("ars", "cma-es", "nac-u", "pgpe", "xnes"):
        assert cost_model.predict(name, 840, compiled=True) == cost_model.predict(name, 840, compiled=False)
    faster = cost_model.predict("npg-w", 840, compiled=True).seconds_per_step
    assert faster < cost_model.predict("npg-w", 840, compiled=False).seconds_per_step / 4  # eq. (5) in one pass


@pytest.mark.parametrize("row", _rungs(compiled=False), ids=lambda r: f"{r['learner']}-{r['task']}")
def test_at_a_rung_the_prediction_is_the_measurement(row):
    cost = cost_model.predict(row["learner"], row["n"], compiled=False)
    assert cost.seconds_per_step == pytest.approx(row["learner_seconds_per_step"], rel=1e-12)
    assert cost.bytes_per_trial == pytest.approx(row["state_bytes_per_trial"], rel=1e-12)
    assert not cost.extrapolated


def test_between_rungs_the_line_is_log_log_and_beyond_them_it_says_so():
    points = [(10, 1.0), (100, 100.0), (1000, 1000.0)]
    assert cost_model._on_line(points, 10) == (1.0, False)
    assert cost_model._on_line(points, 31)[0] == pytest.approx(31.0 ** 2 / 100 * 10 ** 0, rel=1e-9)  # slope 2
    assert cost_model._on_line(points, 5)[0] == 1.0  # below the first rung: its value
    value, beyond = cost_model._on_line(points, 10_000)
    assert beyond and value == pytest.approx(10_000.0)  # the last segment's slope, 1
    assert cost_model._on_line([(10, 2.0), (10, 8.0), (100, 40.0)], 10)[0] == pytest.approx(4.0)  # same n: geometric mean
    assert cost_model.predict("a learner nobody measured", 50) == cost_model.Cost(None, None, False)


def test_leaving_ant_out_the_line_through_its_neighbours_predicts_it():
    """The check against the ladder: from the other rungs alone, Ant (840) within ×2 in memory and, in
    time, never more than ×3 too low; too high by at most ×3, or ×6 for a learner whose step is
    overhead at n = 102 and quadratic at 5 916 (npg-w-episodic and its -sym form, and npg-w with the compiled kernels:
    the line between them overshoots; docs/RESULTS.md, "The cost ladder"). An interpolation, not an
    extrapolation: every learner measured on both sides, both paths."""
    model = cost_model._model()
    checked, overshoots = 0, set()
    for path, section in (("numpy", model["learners"]), ("compiled", model["compiled"]["learners"])):
        for learner, rows in section.items():
            ant = [r for r in rows if r["task"] == "ant"]
            others = [r for r in rows if r["task"] != "ant"]
            if not ant or not any(r["n"] > 840 and r["seconds_per_step"] for r in others):
                continue
            time, _ = cost_model._on_line([(r["n"], r["seconds_per_step"]) for r in others], 840)
            memory, _ = cost_model._on_line([(r["n"], r["bytes_per_trial"]) for r in others], 840)
            ratio = time / ant[0]["seconds_per_step"]
            assert 1 / 3 < ratio < 6, (learner, ratio)
            if ratio >= 3:
                overshoots.add((path, learner))
            assert abs(math.log(memory / ant[0]["bytes_per_trial"])) < math.log(2), learner
            checked += 1
    assert checked == 21 and overshoots <= {("numpy", "npg-w-episodic"), ("compiled", "npg-w-episodic"),
                                            ("numpy", "npg-w-episodic-sym"), ("compiled", "npg-w-episodic-sym"),
                                            ("compiled", "npg-w")}, overshoots


def test_list_task_shows_each_learners_predicted_cost(capsys):
    assert main(["list", "--task", "ant"]) == 0
    out = capsys.readouterr().out
    npg_w = next(line for line in out.splitlines() if line.split()[:1] == ["npg-w"])
    expected = cost_model.predict("npg-w", 840)  # the path this process takes
    assert f"{expected.seconds_per_step * 1e3:.3g} ms/step" in npg_w and f"{expected.bytes_per_trial / 1e6:.3g} MB" in npg_w
    assert "n = 840 controller weights" in out and out.count("ms/step") >= 14
    assert "horizon / episode length" in out  # what the episodic methods' figures assume
    assert main(["list", "--task", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown task 'nope'" in err[0]
