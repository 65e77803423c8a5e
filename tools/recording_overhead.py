"""Measure the cost of npgpe.recording.Recorder: microseconds per log_step row and
.rrd bytes per 1000 steps, for one trial of a 5-body model (world + 4 bodies) with
6 controller weights.  The parameters are drawn afresh every step, so the values do
not compress: the size is close to the worst case.

    python tools/recording_overhead.py [--steps 20000] [--chunk-rows 1000]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import mujoco
import numpy as np

from npgpe.recording import Recorder

XML = """
<mujoco model="five_bodies">
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1"/>
    <body name="torso" pos="0 0 0.12">
      <joint name="rootx" type="slide" axis="1 0 0"/>
      <joint name="rootz" type="slide" axis="0 0 1"/>
      <joint name="rooty" type="hinge" axis="0 1 0"/>
      <geom type="box" size="0.15 0.08 0.04"/>
      <body name="upper" pos="0.15 0 0.04">
        <joint name="shoulder" type="hinge" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 0.12 0 0" size="0.015"/>
        <body name="lower" pos="0.12 0 0">
          <joint name="elbow" type="hinge" axis="0 1 0"/>
          <geom type="capsule" fromto="0 0 0 0.12 0 0" size="0.012"/>
        </body>
      </body>
      <body name="wheel" pos="-0.12 0 -0.07">
        <joint name="axle" type="hinge" axis="0 1 0"/>
        <geom type="cylinder" size="0.05 0.01" euler="90 0 0"/>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="shoulder"/><motor joint="elbow"/></actuator>
</mujoco>
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--chunk-rows", type=int, default=1000)
    args = ap.parse_args()

    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    assert model.nbody == 5
    rng = np.random.default_rng(0)
    n = args.steps
    # Precompute inputs so that only the recorder is timed.
    qs, ctrls, pos, quat = [], [], [], []
    for _ in range(n):
        data.ctrl[:] = rng.uniform(-1, 1, 2)
        mujoco.mj_step(model, data)
        qs.append(data.qpos[3:5].copy())
        ctrls.append(data.ctrl.copy())
        pos.append(data.xpos.copy())
        quat.append(data.xquat.copy())
    w = rng.normal(size=(n, 6))

    def run(path: str, chunk_rows: int) -> tuple[float, float]:
        rec = Recorder(path, recording_id="overhead", model=model, trials=[0],
                       joint_names=["shoulder", "elbow"], param_shape=(2, 3), chunk_rows=chunk_rows)
        t0 = time.perf_counter()
        for s in range(n):
            rec.log_step(
                s,
                0.01 * s,
                joint_angles=qs[s][None],
                commands=ctrls[s][None],
                reward=[0.1],
                average_reward=[0.05],
                mean_params=w[s][None],
                theta=w[s][None],
                exploration_scale=np.abs(w[s])[None],
                body_pos=pos[s][None],
                body_quat=quat[s][None],
            )
        t1 = time.perf_counter()
        rec.close()
        t2 = time.perf_counter()
        return t1 - t0, t2 - t1

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "run.rrd")
        loop, close = run(path, args.chunk_rows)
        size = os.path.getsize(path)
        # buffering only: one chunk holds every row, written at close()
        buf_loop, buf_close = run(os.path.join(tmp, "one_chunk.rrd"), n)
        p0 = os.path.join(tmp, "empty.rrd")
        Recorder(p0, recording_id="e", model=model, trials=[0], joint_names=["shoulder", "elbow"],
                 param_shape=(2, 3)).close()
        static_size = os.path.getsize(p0)
        rec_for_names = Recorder(os.path.join(tmp, "names.rrd"), recording_id="n", model=None, trials=[0],
                                 joint_names=["shoulder", "elbow"], param_shape=(2, 3))
        rec_for_names.close()

    names = rec_for_names.series_names(6, 6)
    n_series = sum(len(v) for v in names.values())
    n_bodies = model.nbody - 1
    print(f"rows: {n}, chunk_rows: {args.chunk_rows}; per row {len(names)} scalar entities "
          f"({n_series} series) + {n_bodies} body transforms")
    print(f"  values alone: {8 * n_series + 28 * n_bodies} bytes per row "
          f"(float64 scalars, float32 translation + quaternion)")
    print(f"log_step, chunk writes and flushes included: {1e6 * (loop + close) / n:.1f} us/row")
    print(f"  buffering only (log_step without writes): {1e6 * buf_loop / n:.1f} us/row")
    print(f"  writing (send_columns + flush), one chunk of {n} rows: {1e6 * buf_close / n:.2f} us/row")
    print(f"file: {size / 1e3:.1f} kB total, static part (shapes + blueprint) {static_size / 1e3:.1f} kB, "
          f"{(size - static_size) / (n / 1000) / 1e3:.1f} kB per 1000 steps")


if __name__ == "__main__":
    main()
