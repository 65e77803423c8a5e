"""Tests of npgpe.recording on real .rrd files read back with rerun.chunk.RrdReader."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import warnings
from collections import defaultdict
from pathlib import Path

import mujoco
import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from npgpe.recording import (
    LOOPBACK,
    PLANE_HALF_EXTENT,
    Recorder,
    controller_paths,
    geom_shapes,
    screenshot,
    series_colors,
    viewer_command,
)
from npgpe.recording.geometry import PLANE_TILE

REPO = Path(__file__).resolve().parents[2]
CRAWLER_XML = REPO / "crawler_mjcf" / "crawler.xml"

MINI_XML = """
<mujoco model="mini_crawler">
  <option timestep="0.01"/>
  <worldbody>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.5 0.5 0.5 1"/>
    <body name="torso" pos="0 0 0.12">
      <joint name="rootx" type="slide" axis="1 0 0"/>
      <joint name="rootz" type="slide" axis="0 0 1"/>
      <joint name="rooty" type="hinge" axis="0 1 0"/>
      <geom name="torso_box" type="box" size="0.15 0.08 0.04" rgba="0.8 0.3 0.2 1"/>
      <body name="upper" pos="0.15 0 0.04">
        <joint name="shoulder" type="hinge" axis="0 1 0" range="-90 90"/>
        <geom name="upper_link" type="capsule" fromto="0 0 0 0.12 0 0" size="0.015"/>
        <body name="lower" pos="0.12 0 0">
          <joint name="elbow" type="hinge" axis="0 1 0" range="-120 120"/>
          <geom name="lower_link" type="capsule" fromto="0 0 0 0.12 0 0" size="0.012"/>
        </body>
      </body>
      <body name="wheel" pos="-0.12 0 -0.07">
        <joint name="axle" type="hinge" axis="0 1 0"/>
        <geom name="wheel_disc" type="cylinder" size="0.05 0.01" euler="90 0 0"/>
        <geom name="wheel_hub" type="sphere" size="0.02"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="m_shoulder" joint="shoulder" gear="1"/>
    <motor name="m_elbow" joint="elbow" gear="1"/>
  </actuator>
</mujoco>
"""

ARCH_OF = {
    "box": "Boxes3D",
    "plane": "Boxes3D",
    "capsule": "Capsules3D",
    "cylinder": "Cylinders3D",
    "sphere": "Ellipsoids3D",
    "ellipsoid": "Ellipsoids3D",
    "mesh": "Mesh3D",
}


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(MINI_XML)


# ---------------------------------------------------------------- helpers
def chunk_columns(chunk) -> dict[str, list]:
    """Columns of a chunk as Python lists; time columns as integer nanoseconds."""
    batch = chunk.to_record_batch()
    cols = {}
    for name, col in zip(batch.schema.names, batch.columns):
        if pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type):
            col = col.cast(pa.int64())
        cols[name] = col.to_pylist()
    return cols


def read_rrd(path: Path) -> tuple[dict, dict]:
    """(static, temporal): entity -> merged columns.  temporal values are row lists
    sorted by step, plus the list of chunk sizes under key '_chunks'."""
    static: dict[str, dict] = defaultdict(dict)
    temporal: dict[str, dict] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(path).stream():
        ent = chunk.entity_path
        cols = chunk_columns(chunk)
        cols.pop("rerun.controls.RowId", None)
        if chunk.is_static:
            static[ent].update(cols)
        else:
            temporal[ent]["_chunks"].append(chunk.num_rows)
            for k, v in cols.items():
                temporal[ent][k].extend(v)
    for ent, cols in temporal.items():
        order = np.argsort(cols["step"], kind="stable")
        for k in list(cols):
            if k != "_chunks":
                cols[k] = [cols[k][i] for i in order]
    return dict(static), {k: dict(v) for k, v in temporal.items()}


def scalars(cols: dict) -> np.ndarray:
    """(rows, series) array of a Scalars entity; every row must hold every series."""
    rows = cols["Scalars:scalars"]
    assert len({len(row) for row in rows}) == 1, "rows with differing numbers of series"
    return np.array(rows, dtype=float)


def series_names(static: dict, ent: str) -> list[str]:
    return list(static[ent]["SeriesLines:names"][0])


def fake_run(rec: Recorder, model, n_steps: int, R: int, seed: int = 0) -> dict:
    """Drive a real simulation and log n_steps rows; returns what was logged."""
    rng = np.random.default_rng(seed)
    m, n = rec.param_shape
    J = len(rec.joint_names)
    datas = [mujoco.MjData(model) for _ in range(R)] if model is not None else None
    logged = defaultdict(list)
    t = 0.0
    for s in range(n_steps):
        w = rng.normal(size=(R, m * n))
        if s == 3:
            w[0, :n] = 0.0  # a zero row: gain 0, weights 0
        ctrl = rng.uniform(-1, 1, size=(R, J))
        row = dict(
            joint_angles=rng.normal(size=(R, J)),
            commands=ctrl,
            reward=rng.normal(size=R),
            average_reward=rng.normal(size=R),
            mean_params=w,
            theta=rng.normal(size=(R, m * n)),
            exploration_scale=rng.uniform(0.1, 1.0, size=(R, m * n)),
        )
        if datas is not None:
            for r, d in enumerate(datas):
                d.ctrl[:] = ctrl[r, : model.nu]
                mujoco.mj_step(model, d)
            t = datas[0].time
            row["body_pos"] = np.stack([d.xpos.copy() for d in datas])
            row["body_quat"] = np.stack([d.xquat.copy() for d in datas])
        else:
            t += 0.01
        rec.log_step(10 * s, t, **row)
        for k, v in row.items():
            logged[k].append(np.array(v))
        logged["sim_time"].append(t)
    return {k: np.array(v) for k, v in logged.items()}


SCALAR_ENTITIES = ("joints/angle", "joints/command", "reward", "controller/gain", "controller/weight",
                   "theta", "exploration")


def expected_series(joints, m, n, d, k) -> dict[str, list[str]]:
    """Series names per scalar entity (below /trial/<r>/), in column order."""
    return {
        "joints/angle": list(joints),
        "joints/command": list(joints),
        "reward": ["reward", "average_reward"],
        "controller/gain": [f"gain_{i}" for i in range(m)],
        "controller/weight": [f"w_{i}_{j}" for i in range(m) for j in range(n)],
        "theta": [f"theta_{i}" for i in range(d)],
        "exploration": [f"exploration_{i}" for i in range(k)],
    }


def expected_entities(trials, bodies=()) -> set[str]:
    out = set()
    for r in trials:
        b = f"/trial/{r}"
        out |= {f"{b}/{e}" for e in SCALAR_ENTITIES}
        out |= {f"{b}/robot/{body}" for body in bodies}
    return out


def check_series(static: dict, temporal: dict, trials, series: dict[str, list[str]]) -> None:
    """Each scalar entity carries its named series, one value per series in every row."""
    for r in trials:
        for sub, names in series.items():
            ent = f"/trial/{r}/{sub}"
            assert series_names(static, ent) == names, ent
            colors = static[ent]["SeriesLines:colors"][0]
            assert len(colors) == len(names) and len(set(colors)) == len(names), ent  # one colour each
            assert scalars(temporal[ent]).shape == (len(temporal[ent]["step"]), len(names)), ent


# ---------------------------------------------------------------- tests
def test_entities_and_row_counts(tmp_path, model):
    path = tmp_path / "run.rrd"
    trials = [0, 3]
    with Recorder(
        path,
        recording_id="run-rows",
        model=model,
        trials=trials,
        joint_names=["shoulder", "elbow"],
        param_shape=(2, 3),
        chunk_rows=40,
    ) as rec:
        logged = fake_run(rec, model, 100, R=2)
    static, temporal = read_rrd(path)
    bodies = ["torso", "upper", "lower", "wheel"]
    assert set(temporal) == expected_entities(trials, bodies)
    check_series(static, temporal, trials, expected_series(["shoulder", "elbow"], 2, 3, 6, 6))
    for ent, cols in temporal.items():
        assert sorted(cols["_chunks"]) == [20, 40, 40], ent  # 100 rows in chunks of <= 40
        assert cols["step"] == list(range(0, 1000, 10)), ent
        assert len(cols["sim_time"]) == 100
    # values land on the right entity / trial / series, exactly (float64)
    for ti, r in enumerate(trials):
        b = f"/trial/{r}"
        np.testing.assert_array_equal(scalars(temporal[f"{b}/joints/angle"]), logged["joint_angles"][:, ti])
        np.testing.assert_array_equal(scalars(temporal[f"{b}/joints/command"]), logged["commands"][:, ti])
        np.testing.assert_array_equal(
            scalars(temporal[f"{b}/reward"]),
            np.stack([logged["reward"][:, ti], logged["average_reward"][:, ti]], axis=1),
        )
        np.testing.assert_array_equal(scalars(temporal[f"{b}/theta"]), logged["theta"][:, ti])
        np.testing.assert_array_equal(scalars(temporal[f"{b}/exploration"]), logged["exploration_scale"][:, ti])
        gain, weight = controller_paths(logged["mean_params"][:, ti], (2, 3))
        np.testing.assert_array_equal(scalars(temporal[f"{b}/controller/gain"]), gain)
        np.testing.assert_array_equal(scalars(temporal[f"{b}/controller/weight"]), weight.reshape(-1, 6))
    # body transforms: world pose, quaternion converted from wxyz to xyzw
    tr = temporal["/trial/3/robot/lower"]
    lower = model.body("lower").id
    np.testing.assert_allclose(
        np.array([row[0] for row in tr["Transform3D:translation"]]),
        logged["body_pos"][:, 1, lower],
        atol=1e-6,
    )
    q = logged["body_quat"][:, 1, lower]
    np.testing.assert_allclose(
        np.array([row[0] for row in tr["Transform3D:quaternion"]]), q[:, [1, 2, 3, 0]], atol=1e-6
    )
    # sim_time is a duration timeline in seconds
    sim_ns = np.array(temporal["/trial/0/reward"]["sim_time"], dtype=np.int64)
    np.testing.assert_allclose(sim_ns * 1e-9, logged["sim_time"], atol=1e-8)


def test_recording_and_application_id(tmp_path, model):
    path = tmp_path / "ids.rrd"
    with Recorder(path, recording_id="my-run-7", model=None, trials=[0], joint_names=["s"], param_shape=(1, 1)):
        pass
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a closed file has its footer: no legacy-format warning
        reader = RrdReader(path)
        recs = reader.recordings()
        assert len(reader.store()) > 0
    assert [(r.application_id, r.recording_id) for r in recs] == [("npgpe", "my-run-7")]


def _one(v):
    return v[0] if isinstance(v, list) and len(v) == 1 else v


def blueprint_views(reader) -> dict[str, tuple[str, list[str]]]:
    """View display name -> (class identifier, contents queries) of the embedded blueprint."""
    per_view: dict[str, dict] = defaultdict(dict)
    for chunk in reader.stream(store=reader.blueprints()[0]):
        cols = chunk_columns(chunk)
        ent = chunk.entity_path.removesuffix("/ViewContents")
        for key in ("ViewBlueprint:class_identifier", "ViewBlueprint:display_name", "ViewContents:query"):
            if key in cols:
                per_view[ent][key] = cols[key][-1]
    out = {}
    for v in per_view.values():
        if "ViewBlueprint:display_name" in v:
            name = _one(v["ViewBlueprint:display_name"])
            out[name] = (_one(v["ViewBlueprint:class_identifier"]), list(v.get("ViewContents:query") or []))
    return out


def test_blueprint_embedded(tmp_path, model):
    path = tmp_path / "bp.rrd"
    with Recorder(
        path, recording_id="bp", model=model, trials=[0], joint_names=["shoulder", "elbow"], param_shape=(2, 3)
    ) as rec:
        fake_run(rec, model, 5, R=1)
    reader = RrdReader(path)
    bps = reader.blueprints()
    assert len(bps) == 1 and bps[0].application_id == "npgpe"
    views = blueprint_views(reader)
    kinds = [kind for kind, _ in views.values()]
    assert kinds.count("3D") == 1 and kinds.count("TimeSeries") == 7
    assert views["robot"] == ("3D", ["+ /world/**", "+ /trial/0/robot/**"])
    for name, sub in [("joint angle", "joints/angle"), ("joint command", "joints/command"), ("reward", "reward"),
                      ("controller gain", "controller/gain"), ("controller weight", "controller/weight"),
                      ("theta", "theta"), ("exploration", "exploration")]:
        assert views[name] == ("TimeSeries", [f"+ /trial/0/{sub}"]), name


def test_blueprint_without_model_has_no_3d_view(tmp_path):
    path = tmp_path / "lqr.rrd"
    with Recorder(path, recording_id="lqr", model=None, trials=[0, 1], joint_names=["s"], param_shape=(1, 1)) as rec:
        fake_run(rec, None, 7, R=2)
    views = blueprint_views(RrdReader(path))
    assert [kind for kind, _ in views.values()] == ["TimeSeries"] * 7
    assert views["reward"][1] == ["+ /trial/0/reward", "+ /trial/1/reward"]
    static, temporal = read_rrd(path)
    assert set(temporal) == expected_entities([0, 1])
    check_series(static, temporal, [0, 1], expected_series(["s"], 1, 1, 1, 1))
    assert not any("/robot" in e or e.startswith("/world") for e in list(static) + list(temporal))
    assert all(sum(c["_chunks"]) == 7 for c in temporal.values())


def check_plane_tiles(centers: np.ndarray, half_sizes: np.ndarray, half_extents: list[float]) -> None:
    """Thin tiles, none wider than PLANE_TILE, top faces at z = 0, that cover the plane's half extents
    once: their areas add up to the plane's and their outer edges are its edges."""
    assert np.all(2 * half_sizes[:, :2] <= PLANE_TILE * (1 + 1e-6)) and np.all(half_sizes[:, 2] < 0.05)
    np.testing.assert_allclose(centers[:, 2], -half_sizes[:, 2], rtol=1e-6)
    for axis, h in enumerate(half_extents):
        assert math.isclose((centers[:, axis] - half_sizes[:, axis]).min(), -h, rel_tol=1e-6)
        assert math.isclose((centers[:, axis] + half_sizes[:, axis]).max(), h, rel_tol=1e-6)
    assert math.isclose(np.prod(2 * half_sizes[:, :2], axis=1).sum(), 4 * half_extents[0] * half_extents[1], rel_tol=1e-5)
    assert len(np.unique(centers[:, :2].round(3), axis=0)) == len(centers)  # no two tiles in one place


def check_shapes(path: Path, model, trials) -> None:
    static, _ = read_rrd(path)
    shapes = geom_shapes(model)
    assert len(shapes) == model.ngeom
    drawn = [s for s in shapes if s["archetype"] is not None]
    shape_ents = {
        e: cols
        for e, cols in static.items()
        if any(k.split(":")[0] in ("Boxes3D", "Capsules3D", "Cylinders3D", "Ellipsoids3D", "Mesh3D") for k in cols)
    }
    n_world = sum(1 for s in drawn if s["body_id"] == 0)
    assert len(shape_ents) == n_world + (len(drawn) - n_world) * len(trials)
    for s in drawn:
        assert s["archetype"] == ARCH_OF[s["type"]]
        parents = ["/world"] if s["body_id"] == 0 else [f"/trial/{r}/robot/{s['body']}" for r in trials]
        for parent in parents:
            cols = shape_ents[f"{parent}/{s['name']}"]
            arch = s["archetype"]
            assert not [k for k in cols if ":" in k and k.split(":")[0] not in (arch, "Transform3D")]
            size = model.geom_size[s["id"]]
            if s["type"] == "box":
                np.testing.assert_allclose(cols["Boxes3D:half_sizes"][0][0], size, rtol=1e-6)
            elif s["type"] == "plane":
                check_plane_tiles(np.array(cols["Boxes3D:centers"][0]), np.array(cols["Boxes3D:half_sizes"][0]),
                                  [size[0] or PLANE_HALF_EXTENT, size[1] or PLANE_HALF_EXTENT])
            elif s["type"] == "capsule":
                assert math.isclose(cols["Capsules3D:radii"][0][0], size[0], rel_tol=1e-6)
                assert math.isclose(cols["Capsules3D:lengths"][0][0], 2 * size[1], rel_tol=1e-6)
            elif s["type"] == "cylinder":
                assert math.isclose(cols["Cylinders3D:radii"][0][0], size[0], rel_tol=1e-6)
                assert math.isclose(cols["Cylinders3D:lengths"][0][0], 2 * size[1], rel_tol=1e-6)
            elif s["type"] == "sphere":
                np.testing.assert_allclose(cols["Ellipsoids3D:half_sizes"][0][0], [size[0]] * 3, rtol=1e-6)
            elif s["type"] == "ellipsoid":
                np.testing.assert_allclose(cols["Ellipsoids3D:half_sizes"][0][0], size, rtol=1e-6)
            # local pose of the geom in its body frame (quaternion xyzw)
            np.testing.assert_allclose(cols["Transform3D:translation"][0][0], model.geom_pos[s["id"]], atol=1e-6)
            np.testing.assert_allclose(
                cols["Transform3D:quaternion"][0][0], model.geom_quat[s["id"]][[1, 2, 3, 0]], atol=1e-6
            )


def test_shapes_match_model_geoms(tmp_path, model):
    shapes = geom_shapes(model)
    assert [s["type"] for s in shapes] == ["plane", "box", "capsule", "capsule", "cylinder", "sphere"]
    assert [s["body"] for s in shapes] == ["world", "torso", "upper", "lower", "wheel", "wheel"]
    path = tmp_path / "shapes.rrd"
    with Recorder(
        path, recording_id="shapes", model=model, trials=[0, 2], joint_names=["shoulder", "elbow"], param_shape=(2, 3)
    ):
        pass
    check_shapes(path, model, [0, 2])


def test_shapes_match_crawler_model(tmp_path):
    crawler = mujoco.MjModel.from_xml_path(str(CRAWLER_XML))
    path = tmp_path / "crawler.rrd"
    joints = [crawler.joint(i).name or f"joint_{i}" for i in range(crawler.njnt)]
    with Recorder(path, recording_id="crawler", model=crawler, trials=[0], joint_names=joints, param_shape=(1, 1)):
        pass
    check_shapes(path, crawler, [0])


def test_gain_and_weight_values(tmp_path, model):
    path = tmp_path / "gains.rrd"
    m, n = 2, 3
    with Recorder(
        path, recording_id="g", model=None, trials=[5], joint_names=["a", "b"], param_shape=(m, n), chunk_rows=7
    ) as rec:
        logged = fake_run(rec, None, 20, R=1)
    static, temporal = read_rrd(path)
    w = logged["mean_params"][:, 0, :]  # (steps, m*n) row-major w
    gains = scalars(temporal["/trial/5/controller/gain"])
    weights = scalars(temporal["/trial/5/controller/weight"])
    assert gains.shape == (20, m) and weights.shape == (20, m * n)
    names = series_names(static, "/trial/5/controller/weight")
    for i in range(m):
        gain = [math.sqrt(sum(w[s, i * n + j] ** 2 for j in range(n))) for s in range(len(w))]
        np.testing.assert_allclose(gains[:, i], gain, rtol=1e-12)
        for j in range(n):
            ref = [w[s, i * n + j] / gain[s] if gain[s] > 0 else 0.0 for s in range(len(w))]
            col = names.index(f"w_{i}_{j}")
            assert col == i * n + j
            np.testing.assert_allclose(weights[:, col], ref, rtol=1e-12)
    assert gains[3, 0] == 0.0 and np.all(weights[3, :n] == 0.0)  # the zero row
    g, wt = controller_paths(w, (m, n))
    np.testing.assert_allclose(np.linalg.norm(wt[g > 0], axis=-1), 1.0)


KILL_SCRIPT = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    import mujoco
    from npgpe.recording import Recorder
    xml, path = sys.argv[1], sys.argv[2]
    model = mujoco.MjModel.from_xml_string(open(xml).read())
    data = mujoco.MjData(model)
    rec = Recorder(path, recording_id="killed", model=model, trials=[0],
                   joint_names=["shoulder", "elbow"], param_shape=(2, 3), chunk_rows=50)
    for s in range(120):   # flushes after rows 50 and 100; rows 100..119 stay buffered
        mujoco.mj_step(model, data)
        rec.log_step(s, data.time, joint_angles=np.zeros((1, 2)), commands=np.zeros((1, 2)),
                     reward=[float(s)], average_reward=[0.0], mean_params=np.ones((1, 6)),
                     theta=np.ones((1, 6)), exploration_scale=np.ones((1, 6)),
                     body_pos=data.xpos[None], body_quat=data.xquat[None])
    print("ready", flush=True)
    time.sleep(60)
    """
)


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # expected: the writer was killed
def test_killed_process_leaves_readable_file(tmp_path):
    xml = tmp_path / "mini.xml"
    xml.write_text(MINI_XML)
    path = tmp_path / "killed.rrd"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [sys.executable, "-c", KILL_SCRIPT, str(xml), str(path)],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.strip() == "ready", proc.stderr.read() if proc.poll() is not None else line
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    static, temporal = read_rrd(path)
    assert set(temporal) == expected_entities([0], ["torso", "upper", "lower", "wheel"])
    for ent, cols in temporal.items():
        assert sorted(cols["_chunks"]) == [50, 50], ent  # the two flushed chunks, nothing of the buffer
        assert cols["step"] == list(range(100)), ent
    check_series(static, temporal, [0], expected_series(["shoulder", "elbow"], 2, 3, 6, 6))
    reward = scalars(temporal["/trial/0/reward"])
    np.testing.assert_array_equal(reward[:, 0], np.arange(100.0))
    np.testing.assert_array_equal(reward[:, 1], 0.0)
    np.testing.assert_allclose(scalars(temporal["/trial/0/controller/gain"]), math.sqrt(3.0))
    assert "/world/floor" in static
    assert len(RrdReader(path).blueprints()) == 1


def test_resumed_run_two_files_one_recording(tmp_path, model):
    a, b = tmp_path / "part1.rrd", tmp_path / "part2.rrd"
    kw = dict(recording_id="resumed", model=model, trials=[0], joint_names=["shoulder", "elbow"], param_shape=(2, 3))
    with Recorder(a, chunk_rows=16, **kw) as rec:
        fake_run(rec, model, 30, R=1)
    with Recorder(b, chunk_rows=16, **kw) as rec:
        for s in range(30, 45):
            rec.log_step(10 * s, 0.01 * s, joint_angles=np.zeros((1, 2)), commands=np.zeros((1, 2)),
                         reward=[1.0], average_reward=[1.0], mean_params=np.ones((1, 6)),
                         theta=np.ones((1, 6)), exploration_scale=np.ones((1, 6)))
    ids = {(r.application_id, r.recording_id) for p in (a, b) for r in RrdReader(p).recordings()}
    assert ids == {("npgpe", "resumed")}
    steps = []
    for p in (a, b):
        steps += read_rrd(p)[1]["/trial/0/reward"]["step"]
    assert steps == list(range(0, 450, 10))
    cmd = viewer_command([a, b])
    assert cmd[-4:] == [str(a), str(b), "--bind", LOOPBACK]  # both files in one viewer, on loopback
    web = viewer_command([a], web=True, bind="0.0.0.0", web_port=9100, grpc_port=9200)
    assert web[-8:] == [str(a), "--bind", "0.0.0.0", "--port", "9200", "--web-viewer", "--web-viewer-port", "9100"]


def test_viewer_binary_runs():
    cmd = viewer_command([])
    out = subprocess.run(cmd + ["--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "0.41" in out.stdout + out.stderr


def _vulkan_available() -> bool:
    icd_dirs = ["/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d"]
    has_icd = any(Path(d).is_dir() and any(Path(d).glob("*.json")) for d in icd_dirs)
    has_loader = any(Path(p).exists() for p in ("/usr/lib/x86_64-linux-gnu/libvulkan.so.1", "/usr/lib/aarch64-linux-gnu/libvulkan.so.1", "/usr/lib/libvulkan.so.1"))
    return has_icd and has_loader


HALF_STEPS = 1500  # each file of the two-file run; longer than the window rerun shows at the cursor
FAR_X = 60.0  # m the robot is carried along x by the last step: off a 20 m floor, as the README's run was


def record_two_halves(directory: Path) -> list[Path]:
    """A resumed run in two files on the crawler model: in the first file the first series of every
    plotted entity sits at one level, in the second at another; the robot ends FAR_X m from the origin."""
    model = mujoco.MjModel.from_xml_path(str(CRAWLER_XML))
    data = mujoco.MjData(model)
    kw = dict(recording_id="halves", model=model, trials=[0], joint_names=["j1", "j2"], param_shape=(2, 3))
    paths = []
    for half in (0, 1):
        level = 1.0 if half == 0 else -1.0
        w = np.zeros((1, 6))
        w[0, :3] = [1.0, 0.5, 0.0] if half == 0 else [1.0, 0.0, 0.0]  # gain_0 and w_0_0 change too
        theta = w.copy()
        theta[0, 0] = level
        paths.append(directory / f"run-{half}.rrd")
        with Recorder(paths[-1], chunk_rows=250, **kw) as rec:
            for step in range(half * HALF_STEPS, (half + 1) * HALF_STEPS):
                mujoco.mj_step(model, data)
                body_pos = data.xpos[None].copy()
                body_pos[..., 0] += FAR_X * (step + 1) / (2 * HALF_STEPS)
                rec.log_step(step, data.time, joint_angles=[[level, 0.0]], commands=[[level, 0.0]],
                             reward=[level], average_reward=[0.0], mean_params=w, theta=theta,
                             exploration_scale=np.full((1, 6), 0.5), body_pos=body_pos,
                             body_quat=data.xquat[None].copy())
    return paths


def line_rows(region: np.ndarray, color: np.ndarray, background: np.ndarray) -> set[int]:
    """Rows of ``region`` (H, W, 3) where a line of ``color`` crosses at least 60 % of the columns.

    A plotted line is 1 px wide and anti-aliased over two rows, so a pixel counts as the line's
    when it is ``background + a (color - background)`` with a >= 0.3, up to 20 levels of error."""
    offset = region - background
    direction = color - background
    a = offset @ direction / (direction @ direction)
    on_line = (a >= 0.3) & (np.linalg.norm(offset - a[..., None] * direction, axis=-1) < 20)
    hit = np.zeros(region.shape[:2], bool)
    hit[:-1] = on_line[:-1] | on_line[1:]  # either row of the anti-aliased pair
    return set(np.flatnonzero(hit.mean(axis=1) >= 0.6).tolist())


def groups(rows: set[int]) -> list[tuple[int, int]]:
    """Runs of neighbouring rows (a gap of one row joins them), as (first, last)."""
    runs: list[list[int]] = []
    for r in sorted(rows):
        if runs and r - runs[-1][-1] <= 2:
            runs[-1].append(r)
        else:
            runs.append([r])
    return [(run[0], run[-1]) for run in runs]


@pytest.mark.skipif(
    not _vulkan_available(),
    reason="no Vulkan driver: install one, e.g. `apt-get install -y mesa-vulkan-drivers` (lavapipe)",
)
def test_screenshot_shows_the_whole_recording(tmp_path):
    """The headless screenshot of a two-file run: every plot drawn over the whole run (both levels,
    each in its half of the time axis), the floor under the robot at the last step, the arm drawn.
    Rerun's own --screenshot-to, used before, captures before the files are loaded: empty plots
    (or the last ~1300 steps only) and no floor."""
    from PIL import Image

    png = screenshot(record_two_halves(tmp_path), tmp_path / "shot.png", timeout=120)
    img = np.asarray(Image.open(png).convert("RGB"), dtype=float)
    h, w, _ = img.shape
    # The default blueprint: the 3D view on the left 3/5, the five visible plots stacked on the right.
    plots = img[:, int(0.62 * w):]
    background = np.median(plots.reshape(-1, 3), axis=0)
    first_series = series_colors(2)[0].astype(float)  # the first series' colour for any series count
    assert np.all(series_colors(6)[0] == series_colors(2)[0])
    pw = plots.shape[1]
    early = groups(line_rows(plots[:, int(0.32 * pw):int(0.47 * pw)], first_series, background))
    late = groups(line_rows(plots[:, int(0.60 * pw):int(0.95 * pw)], first_series, background))
    assert len(early) >= 5 and len(late) >= 5, (early, late)  # joint angle, reward, gain, weight, theta
    overlap = [e for e in early for l in late if e[0] <= l[1] + 1 and l[0] <= e[1] + 1]
    assert not overlap, (early, late)  # each half at its own level: the run is drawn from step 0 to the end

    # No notification toast (a flat grey box, rgb ~40) over the top of the plots; the plots' own
    # background is darker and flat grey covers ~3 % there (grid lines).
    corner = img[int(0.06 * h):int(0.45 * h), int(0.75 * w):]
    flat_grey = (np.ptp(corner, axis=2) < 6) & (corner[..., 0] >= 25) & (corner[..., 0] <= 55)
    assert flat_grey.mean() < 0.2, flat_grey.mean()

    view = img[int(0.1 * h):int(0.95 * h), : int(0.58 * w)]
    r, g, b = view[..., 0], view[..., 1], view[..., 2]
    floor = (b > r) & (b - r < 50) & (abs(r - g) < 25) & (r > 60) & (r < 170)  # rgba 0.4 0.45 0.5, shaded
    arm = (r > 150) & (g > 60) & (g < 150) & (b < 80)  # rgba 0.85 0.45 0.1, shaded
    assert floor.mean() > 0.5, floor.mean()
    assert arm.sum() > 100, arm.sum()


def test_exploration_derived_from_theta_per_chunk(tmp_path, model):
    """Without exploration_scale, log_step buffers θ only and the Recorder derives the scale per chunk."""
    def column_norms(theta):  # a stand-in exploration_scale_of: |θ_k| of the last three entries
        return np.abs(np.asarray(theta)[..., -3:])

    path = tmp_path / "derived.rrd"
    rng = np.random.default_rng(3)
    thetas = rng.normal(size=(25, 2, 9))
    with Recorder(path, recording_id="derived", model=None, trials=[0, 4], joint_names=["s"], param_shape=(1, 6),
                  chunk_rows=10, exploration_scale_of=column_norms) as rec:
        for t, theta in enumerate(thetas):
            rec.log_step(t, 0.1 * t, joint_angles=np.zeros((2, 1)), commands=np.zeros((2, 1)), reward=np.zeros(2),
                         average_reward=np.zeros(2), theta=theta)
    _, temporal = read_rrd(path)
    for ti, r in enumerate([0, 4]):
        np.testing.assert_array_equal(scalars(temporal[f"/trial/{r}/exploration"]), np.abs(thetas[:, ti, -3:]))
        np.testing.assert_array_equal(scalars(temporal[f"/trial/{r}/controller/gain"])[:, 0],
                                      np.linalg.norm(thetas[:, ti, :6], axis=1))
    with Recorder(tmp_path / "x.rrd", recording_id="x", model=None, trials=[0], joint_names=["s"],
                  param_shape=(1, 1)) as rec:
        with pytest.raises(ValueError, match="exploration_scale"):
            rec.log_step(0, 0.0, joint_angles=[[0.0]], commands=[[0.0]], reward=[0.0], average_reward=[0.0],
                         theta=[[1.0]])


def test_a_policy_without_a_controller_records_joints_reward_poses_and_optional_exploration(tmp_path, model):
    """param_shape=None (an SB3 network): no controller or theta entities; exploration only where given."""
    data = mujoco.MjData(model)
    for exploration, path in [(np.array([[0.5, 2.0]]), tmp_path / "with.rrd"), (None, tmp_path / "without.rrd")]:
        with Recorder(path, recording_id="sb3", model=model, trials=[0], joint_names=["shoulder", "elbow"],
                      param_shape=None, chunk_rows=4) as rec:
            for t in range(10):
                mujoco.mj_step(model, data)
                rec.log_step(t, float(data.time), joint_angles=data.qpos[None, 3:5], commands=data.ctrl[None],
                             reward=np.array([0.1 * t]), average_reward=np.array([0.05 * t]), theta=None,
                             exploration_scale=exploration, body_pos=data.xpos[None], body_quat=data.xquat[None])
        static, temporal = read_rrd(path)
        bodies = {f"/trial/0/robot/{b}" for b in ("torso", "upper", "lower", "wheel")}
        scalar = {"/trial/0/joints/angle", "/trial/0/joints/command", "/trial/0/reward"}
        assert set(temporal) == scalar | bodies | ({"/trial/0/exploration"} if exploration is not None else set())
        assert [row[0] for row in scalars(temporal["/trial/0/reward"])] == pytest.approx([0.1 * t for t in range(10)])
        if exploration is not None:
            np.testing.assert_array_equal(scalars(temporal["/trial/0/exploration"]), np.tile(exploration, (10, 1)))
        views = blueprint_views(RrdReader(path))
        assert set(views) == {"robot", "joint angle", "joint command", "reward", "exploration"}
    with Recorder(tmp_path / "bad.rrd", recording_id="bad", model=None, trials=[0], joint_names=["s"],
                  param_shape=None) as rec:
        with pytest.raises(ValueError, match="records no theta"):
            rec.log_step(0, 0.0, joint_angles=[[0.0]], commands=[[0.0]], reward=[0.0], average_reward=[0.0],
                         theta=[[1.0]])


def test_the_floor_is_drawn_with_a_grid(tmp_path):
    """A plane gets grid lines every GRID_SPACING m on its top face (the replay then shows motion)."""
    import npgpe
    from npgpe.recording.geometry import GRID_HALF_EXTENT, GRID_SPACING

    npgpe.train({"task": "crawler", "learner": "npg-u", "steps": 20, "trials": 1, "record": True, "workers": 1,
                 "greedy_steps": 0}, tmp_path / "run")
    grids = []
    for chunk in RrdReader(tmp_path / "run" / "run.rrd").stream():
        if str(chunk.entity_path).endswith("/grid"):
            grids.append(chunk)
    assert len(grids) == 1 and str(grids[0].entity_path).startswith("/world/")
    n_lines = 2 * (2 * int(GRID_HALF_EXTENT / GRID_SPACING) + 1)
    strips = grids[0].to_record_batch().column("LineStrips3D:strips")[0]
    assert len(strips) == n_lines


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_a_large_controller_records_an_evenly_spaced_subset_of_its_weights(tmp_path):
    """Humanoid's linear policy (17 × 348 = 5 916 weights): at most MAX_SERIES weight and θ series,
    named by the indices they record, whose values are those weights."""
    import npgpe
    from npgpe.recording.recorder import MAX_SERIES, recorded_columns

    npgpe.train({"task": "humanoid", "learner": "ars", "steps": 20, "trials": 1, "record": True, "workers": 1,
                 "greedy_steps": 0, "hparams": {"init_mean": 0.5}}, tmp_path / "run")
    static, temporal = read_rrd(tmp_path / "run" / "run.rrd")
    columns = recorded_columns(17 * 348)
    assert len(columns) == MAX_SERIES and columns[0] == 0 and columns[-1] == 17 * 348 - 1
    assert series_names(static, "/trial/0/controller/weight") == [f"w_{k // 348}_{k % 348}" for k in columns]
    assert scalars(temporal["/trial/0/controller/weight"]).shape == (20, MAX_SERIES)
    assert series_names(static, "/trial/0/theta") == [f"theta_{k}" for k in columns]
    theta = scalars(temporal["/trial/0/theta"])  # ARS's θ = w, still w₀ before its first generation ends
    assert theta.shape == (20, MAX_SERIES) and np.all(theta == 0.5)
