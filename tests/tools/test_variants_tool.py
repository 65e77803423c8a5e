"""tools/crawler_variants.py at tiny sizes: the variant models are what they claim, the tuning is held out."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from npgpe.training import default_hparams
from tasks import crawler

ROOT = Path(__file__).resolve().parents[2]
TOOL = ROOT / "tools" / "crawler_variants.py"
# the markers of the table the tool rewrites in its --doc file
TABLE_START, TABLE_END = "<!-- table: tools/crawler_variants.py writes from here -->", "<!-- end of the table -->"


def _tool(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(TOOL), *args], cwd=ROOT, capture_output=True, text=True, timeout=600)


def _models(tmp_path: Path, *variants: str) -> dict:
    """The task options of ``variants`` as the tool runs them (--write-models), their MJCF files in tmp_path."""
    done = _tool("--write-models", str(tmp_path), "--variants", *variants)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def _alpha_grid(method: str, period: float) -> list[float]:
    """{c/√10, c, c·√10}, c = the crawler default α × (0.2 s / the control period) (the tool rounds them)."""
    centre = default_hparams(method, "crawler")["alpha"] * 0.2 / period
    return [centre / math.sqrt(10), centre, centre * math.sqrt(10)]


def _elbow_after(model: mujoco.MjModel, seconds: float) -> tuple[float, float]:
    """(elbow angle, elbow target) after holding a new elbow target for ``seconds`` from the settled state."""
    data = mujoco.MjData(model)
    crawler.reset_data(model, data)
    target = crawler.action_to_ctrl(model, np.array([0.5, 1.0]))
    data.ctrl[:] = target
    mujoco.mj_step(model, data, int(round(seconds / model.opt.timestep)))
    return float(data.qpos[crawler.arm_qpos_addresses(model)[1]]), float(target[1])


def test_servo_variants_keep_the_damping_ratio_and_change_the_response(tmp_path):
    default = crawler.load_model()
    options = _models(tmp_path, "stiff", "soft")
    assert set(options["stiff"]) == set(options["soft"]) == {"model"}  # the model only, the task as it is
    stiff, soft = crawler.load_model(options["stiff"]["model"]), crawler.load_model(options["soft"]["model"])
    for model, kp in ((default, 3.0), (stiff, 9.0), (soft, 1.0)):
        np.testing.assert_allclose(model.actuator_gainprm[:, 0], kp)
        np.testing.assert_allclose(model.actuator_biasprm[:, 1], -kp)
        # ζ = kv / (2 √(kp I)) at the same I: kv / √kp is the default's 0.2 / √3
        np.testing.assert_allclose(-model.actuator_biasprm[:, 2] / np.sqrt(kp), 0.2 / math.sqrt(3.0), rtol=1e-12)
    np.testing.assert_array_equal(stiff.pair_friction, default.pair_friction)
    # a stiffer servo is closer to a new target after 0.05 s (under one default time constant, 0.067 s)
    gaps = {name: abs(np.subtract(*_elbow_after(model, 0.05)))
            for name, model in (("stiff", stiff), ("default", default), ("soft", soft))}
    assert gaps["stiff"] < gaps["default"] < gaps["soft"]


def test_friction_variant_changes_only_the_tip(tmp_path):
    options = _models(tmp_path, "friction-0.5")["friction-0.5"]
    assert set(options) == {"model"}
    model, default = crawler.load_model(options["model"]), crawler.load_model()
    names = [model.pair(i).name for i in range(model.npair)]
    tip = names.index("tip_floor")
    np.testing.assert_array_equal(model.pair_friction[tip, :2], [0.5, 0.5])
    others = [i for i in range(model.npair) if i != tip]
    np.testing.assert_array_equal(model.pair_friction[others], default.pair_friction[others])
    np.testing.assert_array_equal(model.actuator_gainprm, default.actuator_gainprm)


@pytest.mark.heavy
def test_the_study_reports_the_tuned_alpha_on_the_held_out_seed(tmp_path):
    out, doc = tmp_path / "variants.json", tmp_path / "VARIANTS.md"
    doc.write_text(f"# Notes\n\nkept above\n\n{TABLE_START}\nold table\n{TABLE_END}\n\nkept below\n")
    args = ["--steps", "30", "--tuning-trials", "2", "--eval-trials", "2", "--variants", "period-0.1", "command",
            "--out", str(out), "--doc", str(doc)]
    done = _tool(*args)
    assert done.returncode == 0, done.stderr
    report = json.loads(out.read_text())
    grids = {}
    for variant in ("period-0.1", "command"):
        for method in ("npg-w", "npg-u"):
            tuning = [r for r in report["tuning"] if r["variant"] == variant and r["method"] == method]
            period = 0.1 if variant == "period-0.1" else 0.2
            grids[variant, method] = sorted(r["alpha"] for r in tuning)
            # three points, half a decade apart around the default α rescaled by the period (rounded to 3 digits)
            assert grids[variant, method] == pytest.approx(_alpha_grid(method, period), rel=5e-3)
            assert {r["seed"] for r in tuning} == {3000}
            best = max(tuning, key=lambda r: r["final_average_reward"]["mean"])
            held_out = report["evaluation"][variant][method]
            assert held_out["alpha"] == best["alpha"] and held_out["seed"] == 4000 and held_out["trials"] == 2
            np.testing.assert_allclose(held_out["final_speed_m_per_s"]["mean"],
                                       np.mean(held_out["per_trial_final"]) / period, rtol=1e-12)
    # the 0.1 s grid is the 0.2 s grid × 2 (the same α × reward per step)
    for method in ("npg-w", "npg-u"):
        np.testing.assert_allclose(grids["period-0.1", method], np.array(grids["command", method]) * 2, rtol=0.01)
    text = doc.read_text()
    assert "kept above" in text and "kept below" in text and "old table" not in text
    assert text.count("| period-0.1 |") == 2 and text.count("| command |") == 2
    # a second call with the same settings reuses every run
    again = _tool(*args)
    assert again.returncode == 0, again.stderr
    assert "α=" in done.stdout and "α=" not in again.stdout
    assert json.loads(out.read_text())["evaluation"] == report["evaluation"]


def test_a_reporting_seed_equal_to_the_tuning_seed_is_refused(tmp_path):
    out = tmp_path / "variants.json"
    done = _tool("--tuning-seed", "5", "--eval-seed", "5", "--out", str(out))
    assert done.returncode == 2
    assert "--eval-seed must differ from --tuning-seed" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not out.exists()
    done = _tool("--variants", "icy", "--out", str(out))
    assert done.returncode == 2 and "unknown variant 'icy'" in done.stderr


def test_a_stored_run_is_reused_only_under_the_hyper_parameters_it_ran_with():
    """docs/results/crawler_variants.json ran NPG(u) with the paper's eq. (3) and no trust region (the crawler
    defaults then, their keys absent from its rows): with those two set every row is found again; under
    today's crawler defaults (κ = 0.01, δ = 10) every NPG(u) row is a different run, every NPG(w) row the same."""
    sys.path.insert(0, str(ROOT / "tools"))
    import crawler_variants as cv

    stored = json.loads((ROOT / "docs" / "results" / "crawler_variants.json").read_text())
    rows = stored["tuning"] + [r for v in stored["evaluation"].values() for r in v.values()]

    def found(args, row):
        asked = {k: row[k] for k in ("variant", "method", "alpha", "seed", "trials", "steps")}
        return cv._same_run(row, {**asked, "hparams": cv.planned_hparams(row["method"], row["alpha"],
                                                                          args.fixed[row["method"]])})

    then = cv.parse(["--set", "npg-u:fisher_rate=0", "--set", "npg-u:trust_kl=0"])
    assert all(found(then, r) for r in rows)
    today = cv.parse([])
    assert [found(today, r) for r in rows] == [r["method"] == "npg-w" for r in rows]
    for bad in ("npg-x:alpha=1", "npg-u:fisher_rate=-1", "fisher_rate=0", "npg-u:alpha=0.5"):  # α: the grid's
        with pytest.raises(cv.UsageError, match="--set"):
            cv.parse(["--set", bad])
