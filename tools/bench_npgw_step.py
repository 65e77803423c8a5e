"""One NPG(w) step (Algorithm 1: ask + tell, K = 1) against its memory floor, side by side.

θ = ⟨w, C⟩ has d = n(n+3)/2 entries (n = 840, Ant: d = 354 060, 2.8 MB). A step of Algorithm 1 has
to read C and write g (eq. (5), line 5), read z̃ and g and write z̃ (line 6), read θ and z̃ and write
θ (line 7): eight streaming passes over d numbers at least. The floor is those eight passes timed as
three in-place numpy calls on arrays of size d, in the same process and in alternation with the
step, so that the ratio step / floor is measured under the same load. Where numba is installed the
step is timed twice, on eq. (5)'s numpy path and on its compiled kernel (npgpe.algorithms.compiled,
the same numbers), in the same alternation.

    python tools/bench_npgw_step.py [--sizes 102 840 2000] [--repeats 9] [--out-json ...]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import npgpe  # noqa: E402, F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np  # noqa: E402

from npgpe.algorithms import compiled, make_learner  # noqa: E402


class _Controller:
    """A controller of n parameters (the learner never calls ψ)."""

    n_controls = n_state = 1

    def __init__(self, n: int):
        self.n_params = n


def _seconds_per_call(call, calls: int) -> float:
    started = time.perf_counter()
    for _ in range(calls):
        call()
    return (time.perf_counter() - started) / calls


def measure(n: int, repeats: int, calls: int) -> dict:
    paths = ["numpy", "compiled"] if compiled.available() and n >= compiled.COMPILED_FROM else ["numpy"]
    learner = make_learner("npg-w", _Controller(n), [np.random.default_rng(0)])
    reward = np.array([1e-3])
    use_kernel = compiled.available

    def step():
        learner.ask()
        learner.tell(reward)

    def step_on(path):
        def on_path():
            compiled.available = (lambda: False) if path == "numpy" else use_kernel
            try:
                step()
            finally:
                compiled.available = use_kernel
        return on_path

    d = learner.theta.shape[1]
    c, g, z, theta = (np.random.default_rng(k).normal(size=(1, d)) for k in range(4))

    def floor():
        np.multiply(c, 1.0, out=g)  # read C, write g
        np.add(z, g, out=z)  # read z̃, g, write z̃
        np.add(theta, z, out=theta)  # read θ, z̃, write θ

    steps = {path: step_on(path) for path in paths}
    for _ in range(3):
        for timed in steps.values():
            timed()
        floor()
    times, floors = {path: [] for path in paths}, []
    for _ in range(repeats):  # alternated: the same load on every path and the floor
        for path, timed in steps.items():
            times[path].append(_seconds_per_call(timed, calls))
        floors.append(_seconds_per_call(floor, calls))
    f = float(np.median(floors))
    row = {"n": n, "d": d, "floor_ms": f * 1e3, "floor_ms_all": [x * 1e3 for x in floors]}
    for path in paths:
        s = float(np.median(times[path]))
        row[path] = {"step_ms": s * 1e3, "step_over_floor": s / f, "step_ms_all": [x * 1e3 for x in times[path]]}
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[102, 840, 2000])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--calls", type=int, default=20, help="calls per timed repeat")
    parser.add_argument("--out-json", type=Path)
    args = parser.parse_args(argv)
    if min(args.sizes) < 1 or args.repeats < 1 or args.calls < 1:
        print("error: --sizes, --repeats and --calls must be positive", file=sys.stderr)
        return 2
    rows = []
    for n in args.sizes:
        row = measure(n, args.repeats, args.calls)
        rows.append(row)
        steps = ", ".join(f"{path} step {row[path]['step_ms']:8.3f} ms ({row[path]['step_over_floor']:.2f} × floor)"
                          for path in ("numpy", "compiled") if path in row)
        print(f"n = {n:>5} (d = {row['d']:>8}): floor {row['floor_ms']:7.3f} ms; {steps}", flush=True)
    if args.out_json is not None:
        args.out_json.parent.mkdir(parents=True, exist_ok=True)
        args.out_json.write_text(json.dumps({"rows": rows, "command": " ".join(
            ["python", "tools/bench_npgw_step.py", *(argv if argv is not None else sys.argv[1:])])}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
