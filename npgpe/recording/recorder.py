"""The recorder of a learning run: joints, rewards, controller-weight paths and the robot in 3D.

One run is one rerun recording (application id ``"npgpe"``; a resumed run writes a second file
with the same recording id). Timelines ``step`` and ``sim_time``; entities under ``trial/<r>/``
(robot bodies, joints/angle, joints/command, reward, controller/gain, controller/weight, theta,
exploration) and ``world/`` (the floor). ``log_step`` copies into buffers written every
``chunk_rows`` rows with ``send_columns``. The entity layout and the reasons behind it: docs/DESIGN.md.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from npgpe.recording.geometry import (APPLICATION_ID, body_name, clean_name, controller_paths, floor_grid, geom_shapes,
                                      series_colors, shape_archetype, wxyz_to_xyzw)
from npgpe.recording.writer import FileWriter


#: At most this many series per weight, θ or exploration entity: a large controller (Humanoid's linear
#: policy has 5 916 weights) records an evenly spaced subset, named by its indices.
MAX_SERIES = 64


def recorded_columns(k: int) -> np.ndarray:
    """The columns of a k-column entity that are recorded: all, or MAX_SERIES evenly spaced ones."""
    if k <= MAX_SERIES:
        return np.arange(k)
    return np.unique(np.linspace(0, k - 1, MAX_SERIES).round().astype(int))


class Recorder:
    """Buffered rerun recording of one run (see the module docstring for entity paths).

    Parameters
    ----------
    path:
        ``.rrd`` file to write (its parent directory is created).
    recording_id:
        Stable rerun recording id; reuse it when resuming a run into a new file.
    model:
        MuJoCo model whose geoms are drawn, or ``None`` for tasks without 3D.
    trials:
        Trial indices recorded; the first axis of every ``log_step`` array follows
        this list.
    joint_names:
        One name per joint column of ``joint_angles`` / ``commands``.
    param_shape:
        ``(m, n_state)``: shape of the controller weight matrix ``w``; ``None`` for a policy
        without one (no controller or theta entities, ``theta=None`` at every step).
    chunk_rows:
        Rows buffered before they are written and the file is flushed.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        recording_id: str,
        model: Any | None,
        trials: list[int],
        joint_names: list[str],
        param_shape: tuple[int, int] | None,
        chunk_rows: int = 1000,
        exploration_scale_of=None,
    ) -> None:
        """``exploration_scale_of(theta (..., d)) -> (..., k)``, when given, lets ``log_step`` leave out
        the exploration scale: it is then computed from the buffered θ once per chunk."""
        if chunk_rows < 1:
            raise ValueError("chunk_rows must be >= 1")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.recording_id = str(recording_id)
        self.model = model
        self.trials = [int(t) for t in trials]
        self.joint_names = [clean_name(j) for j in joint_names]
        self.param_shape = None if param_shape is None else (int(param_shape[0]), int(param_shape[1]))
        self.chunk_rows = int(chunk_rows)
        self.exploration_scale_of = exploration_scale_of
        self._closed = False
        self._n = 0  # rows in the buffers
        self._buf: dict[str, np.ndarray] | None = None  # allocated at the first step
        self.rows_written = 0

        if model is not None:
            self._bodies = [body_name(model, b) for b in range(model.nbody)]
            self._shapes = geom_shapes(model)
        else:
            self._bodies = []
            self._shapes = []

        self._writer = FileWriter(self.path)
        self._error_raised = False
        self.rec = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=self.recording_id)
        try:
            self.rec.save(self._writer.sink, default_blueprint=self.blueprint())
        finally:
            self._writer.opened()
        self._log_static()
        self.flush()

    # ------------------------------------------------------------------ static
    def blueprint(self) -> rrb.Blueprint:
        """The default layout: a 3D view (when there is a model) beside time-series views,
        one per scalar entity (all recorded trials in each): joint angle / joint command
        (tabs), reward, controller gain, controller weight, theta / exploration (tabs).
        The plots span the whole run; the time panel starts collapsed to its time bar."""
        ts = []
        t_paths = [f"trial/{r}" for r in self.trials]

        # The time axis spans the whole recording (rerun's default shows a window at the cursor).
        whole_run = rrb.TimeAxis(view_range=rr.TimeRange(start=rr.TimeRangeBoundary.infinite(),
                                                          end=rr.TimeRangeBoundary.infinite()))

        def view(name: str, sub: str) -> rrb.TimeSeriesView:
            return rrb.TimeSeriesView(name=name, origin="/", contents=[f"+ /{t}/{sub}" for t in t_paths],
                                      axis_x=whole_run)

        ts.append(rrb.Tabs(view("joint angle", "joints/angle"), view("joint command", "joints/command")))
        ts.append(view("reward", "reward"))
        if self.param_shape is not None:
            ts.append(view("controller gain", "controller/gain"))
            ts.append(view("controller weight", "controller/weight"))
            ts.append(rrb.Tabs(view("theta", "theta"), view("exploration", "exploration")))
        else:
            ts.append(view("exploration", "exploration"))
        right = rrb.Vertical(*ts)
        if self.model is not None:
            # The camera rides on the first recorded trial's root body, so it follows the crawler.
            extent = max(float(self.model.stat.extent), 0.1)
            view3d = rrb.Spatial3DView(
                name="robot",
                origin=f"/{t_paths[0]}/robot/{body_name(self.model, 1)}" if self.model.nbody > 1 else "/",
                contents=["+ /world/**"] + [f"+ /{t}/robot/**" for t in t_paths],
                eye_controls=rrb.EyeControls3D(
                    position=extent * np.array([0.6, -2.0, 0.9]),
                    look_target=[0.0, 0.0, 0.0],
                    eye_up=[0.0, 0.0, 1.0],
                ),
            )
            root: Any = rrb.Horizontal(view3d, right, column_shares=[3, 2])
        else:
            root = right
        return rrb.Blueprint(
            root,
            rrb.BlueprintPanel(state="collapsed"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.TimePanel(timeline="step", play_state="following", state="collapsed"),
        )

    def _log_static(self) -> None:
        rec = self.rec
        for s in self._shapes:
            if s["archetype"] is None:
                continue
            if s["body_id"] == 0:
                parents = ["world"]
            else:
                parents = [f"trial/{r}/robot/{s['body']}" for r in self.trials]
            for parent in parents:
                ent = f"{parent}/{s['name']}"
                rec.log(
                    ent,
                    rr.Transform3D(translation=s["pos"], quaternion=wxyz_to_xyzw(s["quat"])),
                    static=True,
                )
                rec.log(ent, shape_archetype(s), static=True)
                if s["type"] == "plane":
                    rec.log(f"{ent}/grid", floor_grid(s), static=True)

    # ------------------------------------------------------------------ steps
    def series_names(self, n_theta: int, n_exploration: int) -> dict[str, list[str]]:
        """Series names of each scalar entity (path below ``trial/<r>/``), in column order; of the
        weight, θ and exploration entities, the columns :func:`recorded_columns` keeps."""
        names = {
            "joints/angle": list(self.joint_names),
            "joints/command": list(self.joint_names),
            "reward": ["reward", "average_reward"],
        }
        if self.param_shape is not None:
            m, n = self.param_shape
            names["controller/gain"] = [f"gain_{i}" for i in range(m)]
            names["controller/weight"] = [f"w_{k // n}_{k % n}" for k in recorded_columns(m * n)]
            names["theta"] = [f"theta_{k}" for k in recorded_columns(n_theta)]
        if n_exploration:
            names["exploration"] = [f"exploration_{k}" for k in recorded_columns(n_exploration)]
        return names

    def _allocate(self, arrays: dict[str, np.ndarray | None]) -> None:
        c = self.chunk_rows
        self._buf = {"step": np.zeros(c, np.int64), "sim_time": np.zeros(c, np.float64)}
        for k, a in arrays.items():
            if a is not None:
                self._buf[k] = np.zeros((c, *a.shape), np.float64)
        names = self.series_names(0 if arrays["theta"] is None else arrays["theta"].shape[1],
                                  0 if arrays["exploration_scale"] is None else arrays["exploration_scale"].shape[1])
        for r in self.trials:
            for sub, series in names.items():
                self.rec.log(
                    f"trial/{r}/{sub}",
                    rr.SeriesLines(names=series, colors=series_colors(len(series))),
                    static=True,
                )

    def log_step(
        self,
        step: int,
        sim_time: float,
        *,
        joint_angles,
        commands,
        reward,
        average_reward,
        theta,
        exploration_scale=None,
        mean_params=None,
        body_pos=None,
        body_quat=None,
    ) -> None:
        """Buffer one row for every recorded trial (first axis of each array = trial).

        ``mean_params`` (the controller mean w, row-major m × n) defaults to θ's first m·n
        entries, which is where every learner of the project keeps w. Shapes are checked at the
        first row; later rows are copied straight into the buffers (this runs every step).
        """
        if self._closed:
            raise RuntimeError("Recorder is closed")
        if self.param_shape is None:
            if theta is not None or mean_params is not None:
                raise ValueError("a Recorder with param_shape=None records no theta or mean_params")
        elif mean_params is None:
            mean_params = np.asarray(theta)[:, : self.param_shape[0] * self.param_shape[1]]
        if exploration_scale is None and self.exploration_scale_of is None and self.param_shape is not None:
            raise ValueError("exploration_scale is needed when the Recorder has no exploration_scale_of")
        arrays = {"joint_angles": joint_angles, "commands": commands, "reward": reward,
                  "average_reward": average_reward, "mean_params": mean_params, "theta": theta,
                  "exploration_scale": exploration_scale}
        if self.model is not None:
            arrays["body_pos"] = body_pos
            arrays["body_quat"] = body_quat
        if self._buf is None:
            self._allocate(self._checked_first_row(arrays))
            if arrays["exploration_scale"] is None:  # derived from the buffered θ in _write
                self._buf.pop("exploration_scale", None)
        buf = self._buf
        i = self._n
        buf["step"][i] = step
        buf["sim_time"][i] = sim_time
        try:
            for k, a in arrays.items():
                if a is not None:
                    buf[k][i] = a
        except KeyError as missing:
            raise ValueError(f"{missing.args[0]} was not given at the first step") from None
        self._n = i + 1
        if self._n >= self.chunk_rows:
            self.flush()

    def _checked_first_row(self, arrays: dict[str, Any]) -> dict[str, np.ndarray | None]:
        R = len(self.trials)
        shapes = {"joint_angles": (R, -1), "commands": (R, -1), "reward": (R,), "average_reward": (R,),
                  "mean_params": (R, -1), "theta": (R, -1), "exploration_scale": (R, -1),
                  "body_pos": (R, -1, 3), "body_quat": (R, -1, 4)}
        checked = {k: None if a is None else np.asarray(a, dtype=float).reshape(shapes[k]) for k, a in arrays.items()}
        if checked["exploration_scale"] is None and self.exploration_scale_of is not None:
            checked["exploration_scale"] = np.asarray(self.exploration_scale_of(checked["theta"]), dtype=float)
        if self.param_shape is not None:
            m, n = self.param_shape
            if checked["mean_params"].shape[1] != m * n:
                raise ValueError(f"mean_params has {checked['mean_params'].shape[1]} columns, expected {m * n}")
        J = len(self.joint_names)
        for k in ("joint_angles", "commands"):
            if checked[k].shape[1] != J:
                raise ValueError(f"{k} has {checked[k].shape[1]} columns, expected {J} joints")
        return checked

    def _write(self) -> None:
        n = self._n
        if n == 0 or self._buf is None:
            return
        buf = self._buf
        rec = self.rec
        idx = [
            rr.TimeColumn("step", sequence=buf["step"][:n]),
            rr.TimeColumn("sim_time", duration=buf["sim_time"][:n]),
        ]

        def scalars(path: str, values: np.ndarray) -> None:
            # values: (n, k) -> n rows of k scalars each (k series on one entity)
            k = values.shape[1]
            col = rr.Scalars.columns(scalars=np.ascontiguousarray(values).reshape(-1))
            rec.send_columns(path, indexes=idx, columns=col.partition(np.full(n, k)))

        if self.param_shape is not None:
            gain, weight = controller_paths(buf["mean_params"][:n], self.param_shape)
            m, nst = self.param_shape
            weight = weight.reshape(n, len(self.trials), m * nst)
        if "exploration_scale" in buf:
            exploration = buf["exploration_scale"][:n]
        else:
            exploration = None if self.exploration_scale_of is None else self.exploration_scale_of(buf["theta"][:n])
        for ti, r in enumerate(self.trials):
            base = f"trial/{r}"
            scalars(f"{base}/joints/angle", buf["joint_angles"][:n, ti])
            scalars(f"{base}/joints/command", buf["commands"][:n, ti])
            scalars(f"{base}/reward", np.stack([buf["reward"][:n, ti], buf["average_reward"][:n, ti]], axis=1))
            if self.param_shape is not None:
                scalars(f"{base}/controller/gain", gain[:, ti])
                scalars(f"{base}/controller/weight", weight[:, ti][:, recorded_columns(weight.shape[2])])
                scalars(f"{base}/theta", buf["theta"][:n, ti][:, recorded_columns(buf["theta"].shape[2])])
            if exploration is not None:
                scalars(f"{base}/exploration", exploration[:, ti][:, recorded_columns(exploration.shape[2])])
            if "body_pos" in buf and "body_quat" in buf:
                pos = buf["body_pos"][:n, ti]
                quat = wxyz_to_xyzw(buf["body_quat"][:n, ti])
                for bi in range(1, min(len(self._bodies), pos.shape[1])):
                    rec.send_columns(
                        f"{base}/robot/{self._bodies[bi]}",
                        indexes=idx,
                        columns=rr.Transform3D.columns(translation=pos[:, bi], quaternion=quat[:, bi]),
                    )
        self.rows_written += n
        self._n = 0

    def flush(self) -> None:
        """Write the buffered rows and flush the file; OSError (naming the file) if a write failed."""
        if self._closed:
            return
        self._write()
        self.rec.flush()
        self._writer.sync()
        self._raise_write_error()

    def close(self) -> None:
        """Write the remaining rows and close the file (writes the rrd footer); OSError if a write failed
        and no ``flush`` has raised it yet."""
        if self._closed:
            return
        self._closed = True
        try:
            self._write()
        finally:
            self.rec.disconnect()
            self._writer.close()
        self._raise_write_error()

    def _raise_write_error(self) -> None:
        if self._writer.error is not None and not self._error_raised:
            self._error_raised = True
            raise self._writer.error

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def recorded_until(paths) -> dict[int, int]:
    """trial → the last ``step`` recorded for it in the files ``paths`` (read back with RrdReader): where a
    resumed or rerun training goes on recording, so that it records each step once."""
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    last: dict[int, int] = {}
    for path in paths:
        for chunk in RrdReader(path).stream():
            parts = str(chunk.entity_path).strip("/").split("/")
            if chunk.is_static or len(parts) < 2 or parts[0] != "trial" or not parts[1].isdigit():
                continue
            batch = chunk.to_record_batch()
            if "step" in batch.schema.names and batch.num_rows:
                top = pc.max(batch.column("step")).as_py()
                if top is not None:
                    last[int(parts[1])] = max(last.get(int(parts[1]), -1), int(top))
    return last

