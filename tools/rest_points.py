"""Rest points of the crawler's controller: where the greedy robot can stand still, and whether it stays.

The crawler's controller (section 4.3) is u = ψ(q, w) = σ(A q + b), q ∈ [0, 1]² the normalised arm
angles, A = w[:, :2], b = w[:, 2], σ the logistic function. Each servo reaches its target well within
one 0.2 s agent step (kp 3, kv 0.2), but not exactly: gravity sags the arm, and where the arm presses
on the ground (high shoulder targets) the force limit stops it short. Holding the targets u from rest
brings the arm to the angles T(u), the **servo map**, which the tool measures on a grid (from the
task's reset, ``--settle`` steps per grid point). The robot can stand still under its greedy
controller only at a **rest point**, targets u* with

    u* = ψ(T(u*), w),   q* = T(u*),

and near it one agent step maps an offset δu to J δu, J = diag(u*(1 − u*)) A T'(u*). So q* is
*stable* (a robot stopped near it stays stopped, and exploration noise that brings the gait there can
leave it stopped) when the spectral radius ρ(J) < 1, and *unstable* when ρ(J) > 1: a stopped robot is
pushed away and must move. A complex pair with ρ > 1 is an unstable focus, the start of a swing; a real
eigenvalue below −1 a flip, a two-step shuffle. With an ideal servo (T the identity) the rest points
solve q* = σ(A q* + b), of which there is always one (Brouwer); ``rest_points`` gives those exactly,
``rest_points_measured`` those of the measured map.

For each trial of a crawler run directory (its final mean controller), or each θ held by a
``tools/frozen_falls.py`` measurement, the tool lists every rest point of the measured servo map, with
ρ(J) and the eigenvalues, and checks each in the physics: the robot's targets are held at u* for
``--settle`` steps from the task's reset, a kick of ``--kick-steps`` greedy steps with noise of std
``--kick-std`` on the targets (the size of a late exploration) perturbs it, and then it runs its
greedy controller for ``--steps`` steps;
it *stays* when its joints move by less than 0.01 of their range per step on average over the last
``--count`` (a shuffle in place moves the joints and not the torso).

    python tools/rest_points.py runs/demo [--settle 20] [--kick-steps 5] [--kick-std 0.02] [--steps 300]
        [--count 200] [--grid 51] [--along E] [--bias-sweep] [--out F.json]
    python tools/rest_points.py docs/results/falls/frozen/2027-85.json
    python tools/rest_points.py docs/results/crawler_optimum.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

import tasks
from npgpe.training import controller_for, load_run, trial_generators

#: m/s: a greedy controller that crawls (the README's line for "every trial crawling").
CRAWLS = 0.15

#: A robot whose normalised joint angles change by less than this per agent step on average stands still
#: (its arm at rest; a shuffle in place moves the joints and not the torso).
STILL_JOINTS = 0.01


def _sigma(z):
    return 0.5 + 0.5 * np.tanh(0.5 * z)


def rest_points(w: np.ndarray, m: int, grid: int = 9, tol: float = 1e-12) -> list[dict]:
    """Every q* ∈ (0, 1)^m with q* = σ(A q* + b) for the m × (m + 1) weights ``w`` (row by row),
    each with ``q``, the eigenvalues of J = diag(q*(1 − q*)) A and their spectral radius ``rho``.

    Solved for the activation z* = A q* + b, i.e. z = A σ(z) + b (bounded: |z_i| ≤ Σ_j |A_ij| + |b_i|),
    by Newton's method from ``grid``^m starts spread over that box; F(z) = z − A σ(z) − b has the
    Jacobian I − A diag(σ'(z)), which stays well conditioned where σ saturates, unlike the equation in q.
    """
    w = np.asarray(w, dtype=float).reshape(m, m + 1)
    a, b = w[:, :m], w[:, m]
    bound = np.abs(a).sum(axis=1) + np.abs(b)
    found: list[np.ndarray] = []
    axes = [np.linspace(-r, r, grid) for r in bound]
    for z0 in itertools.product(*axes):
        z = np.array(z0)
        for _ in range(100):
            s = _sigma(z)
            f = z - a @ s - b
            step = np.linalg.solve(np.eye(m) - a * (s * (1.0 - s))[None, :], f)
            shrink = 1.0
            while shrink > 1e-6:  # damped: a step that does not reduce |F| is halved
                z_new = z - shrink * step
                if np.linalg.norm(z_new - a @ _sigma(z_new) - b) < np.linalg.norm(f) or np.linalg.norm(f) < tol:
                    break
                shrink *= 0.5
            z = z_new
            if np.linalg.norm(z - a @ _sigma(z) - b) < tol * (1.0 + np.linalg.norm(b)):
                break
        if np.linalg.norm(z - a @ _sigma(z) - b) < 1e-9 * (1.0 + np.linalg.norm(b)) \
                and not any(np.linalg.norm(z - y) < 1e-6 * (1.0 + np.linalg.norm(y)) for y in found):
            found.append(z)
    points = []
    for z in sorted(found, key=lambda z: tuple(_sigma(z))):
        q = _sigma(z)
        eig = np.linalg.eigvals((q * (1.0 - q))[:, None] * a)
        points.append({"q": q.tolist(), "eigenvalues": [[float(e.real), float(e.imag)] for e in eig],
                       "rho": float(np.max(np.abs(eig))), "stable": bool(np.max(np.abs(eig)) < 1.0)})
    return points



def servo_map(task: str, grid: int = 51, settle: int = 20) -> np.ndarray:
    """T on a ``grid`` × ``grid`` lattice of targets u ∈ [0, 1]²: the normalised joint angles after the
    targets are held for ``settle`` agent steps from the task's reset; shape (grid, grid, 2)."""
    g = np.linspace(0.0, 1.0, grid)
    u = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    controller = controller_for(task)
    batch = tasks.make_trials(task, trial_generators(0, list(range(len(u))), len(u))["eval"], None)
    for _ in range(settle):
        batch.step(u)
    return controller.state_from_observation(batch.observe())[:, :2].reshape(grid, grid, 2)


def _bilinear(table: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``table`` (n, n, 2) on the lattice of [0, 1]², interpolated at u (..., 2)."""
    n = table.shape[0]
    x = np.clip(u, 0.0, 1.0) * (n - 1)
    i = np.minimum(x.astype(int), n - 2)
    f = x - i
    fa, fb = f[..., :1], f[..., 1:]
    a, b = i[..., 0], i[..., 1]
    return ((1 - fa) * (1 - fb) * table[a, b] + fa * (1 - fb) * table[a + 1, b]
            + (1 - fa) * fb * table[a, b + 1] + fa * fb * table[a + 1, b + 1])


_LATTICES: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _lattice(table: np.ndarray, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``grid``² lattice of [0, 1]² and T on it, kept for the last tables asked for (T does not
    depend on w, so a search over many w interpolates it once)."""
    key = (id(table), grid)
    if key not in _LATTICES or _LATTICES[key][0] is not table:
        if len(_LATTICES) > 8:
            _LATTICES.clear()
        g = np.linspace(0.0, 1.0, grid)
        lattice = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1)
        _LATTICES[key] = (table, lattice, _bilinear(table, lattice))
    return _LATTICES[key][1:]


def rest_points_measured(w: np.ndarray, table: np.ndarray, grid: int = 401) -> list[dict]:
    """Every u* ∈ [0, 1]² with u* = ψ(T(u*), w), T the measured servo map ``table`` (bilinear), each with
    ``u``, ``q`` = T(u*), the eigenvalues of J = diag(u*(1 − u*)) A T'(u*) (T' by central differences of
    width 10⁻³, one-sided at the edges) and ``rho``. Found as the local minima of max_i |ψ_i(T(u)) − u_i|
    on a ``grid``² lattice, each refined by Newton's method; kept where the residual is below 10⁻⁹."""
    w = np.asarray(w, dtype=float).reshape(2, 3)
    a, b = w[:, :2], w[:, 2]

    def h(u):
        return _sigma(_bilinear(table, u) @ a.T + b) - u

    lattice, mapped = _lattice(table, grid)
    r = np.abs(_sigma(mapped @ a.T + b) - lattice).max(axis=-1)  # h on the lattice, T there computed once
    padded = np.pad(r, 1, constant_values=np.inf)
    neighbours = np.min([padded[1 + di:1 + di + grid, 1 + dj:1 + dj + grid]
                         for di in (-1, 0, 1) for dj in (-1, 0, 1)], axis=0)
    points: list[dict] = []
    for i, j in zip(*np.nonzero((r <= neighbours) & (r < 0.1))):
        u = lattice[i, j].copy()
        for _ in range(50):
            residual = h(u)
            if np.abs(residual).max() < 1e-14:  # converged (Newton's further steps move u by rounding only)
                break
            jac = np.column_stack([(h(u + 1e-7 * e) - h(u - 1e-7 * e)) / 2e-7 for e in np.eye(2)])
            try:
                u = np.clip(u - np.linalg.solve(jac, residual), 0.0, 1.0)
            except np.linalg.LinAlgError:
                break
        if np.abs(h(u)).max() > 1e-9 or any(np.abs(u - np.array(p["u"])).max() < 1e-4 for p in points):
            continue
        q = _bilinear(table, u)
        columns = []
        for e in np.eye(2):  # central differences, one-sided at the edges of [0, 1]²
            hi, lo = np.clip(u + 1e-3 * e, 0.0, 1.0), np.clip(u - 1e-3 * e, 0.0, 1.0)
            columns.append((_bilinear(table, hi) - _bilinear(table, lo)) / ((hi - lo) @ e))
        t_prime = np.column_stack(columns)
        eig = np.linalg.eigvals((u * (1.0 - u))[:, None] * a @ t_prime)
        points.append({"u": u.tolist(), "q": q.tolist(), "eigenvalues": [[float(e.real), float(e.imag)] for e in eig],
                       "rho": float(np.max(np.abs(eig))), "stable": bool(np.max(np.abs(eig)) < 1.0)})
    return sorted(points, key=lambda p: tuple(p["u"]))


def rest_speeds(task: str, rows: list[tuple[np.ndarray, np.ndarray | None]], seed: int, settle: int, steps: int,
                count: int, kick_steps: int = 0, kick_std: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(m/step, joint motion) of each (w, u) over the last ``count`` of ``steps`` greedy steps, after
    ``settle`` steps that hold the servo targets at u (None: the greedy controller from the task's
    reset throughout, as the greedy evaluation runs). The rows with a u are then kicked: ``kick_steps``
    greedy steps with Gaussian noise of std ``kick_std`` on the targets (clipped to [0, 1]), as exploration
    perturbs a policy, since an unstable rest point held exactly is never left. Joint motion: the mean
    over those steps of max_i |q_i(t + 1) − q_i(t)|, the
    normalised angles: 0 for a robot at rest, whatever its torso does."""
    controller = controller_for(task)
    params = np.array([w for w, _ in rows])
    batch = tasks.make_trials(task, trial_generators(seed, list(range(len(rows))), len(rows))["eval"], None)
    targets = np.array([np.full(controller.n_controls, np.nan) if q is None else q for _, q in rows])
    held = ~np.isnan(targets[:, 0])
    for _ in range(settle):
        u = controller(controller.state_from_observation(batch.observe()), params)
        u[held] = targets[held]
        batch.step(u)
    noise = np.random.default_rng(seed)
    for _ in range(kick_steps):
        u = controller(controller.state_from_observation(batch.observe()), params)
        u[held] = np.clip(u[held] + kick_std * noise.standard_normal(u[held].shape), 0.0, 1.0)
        batch.step(u)
    total, motion = np.zeros(len(rows)), np.zeros(len(rows))
    q = controller.state_from_observation(batch.observe())
    for t in range(steps):
        r = batch.step(controller(q, params))
        q_next = controller.state_from_observation(batch.observe())
        if t >= steps - count:
            total += r
            motion += np.abs(q_next - q)[:, :controller.n_controls].max(axis=1)
        q = q_next
    return total / count, motion / count


#: The shoulder bias changes tried by ``--bias-sweep``, smallest first.
BIAS_STEPS = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)


def bias_sweep(w: np.ndarray, table: np.ndarray) -> dict | None:
    """The smallest change of the shoulder's bias b₁ (of BIAS_STEPS, towards the middle of the shoulder's
    range: down where the stable rest points' shoulder target is high, up where it is low) after which no
    rest point of ``w`` is stable; None if there is none, or none within 10."""
    stable = [p for p in rest_points_measured(w, table) if p["stable"]]
    if not stable:
        return None
    sign = -1.0 if np.mean([p["u"][0] for p in stable]) > 0.5 else 1.0
    for step in BIAS_STEPS:
        changed = np.array(w, dtype=float).copy()
        changed[2] += sign * step
        points = rest_points_measured(changed, table)
        if not any(p["stable"] for p in points):
            return {"bias_change": sign * step, "w": changed.tolist(), "rho": min(p["rho"] for p in points)}
    return {"bias_change": None}


def summary(thetas: list[dict], control_period: float) -> dict:
    """Counts over the θ's: with a stable rest point or not, against starting from the reset (its joints
    moving by 0.01 or more of their range per step; a shuffle in place counts) or resting, and against
    crawling from the reset (CRAWLS m/s or faster, the README's line); and which θ's break the pattern."""
    stable = [any(p["stable"] for p in t["rest_points"]) for t in thetas]
    starts = [t["from_reset_motion"] >= STILL_JOINTS for t in thetas]
    crawls = [t["from_reset"] / control_period >= CRAWLS for t in thetas]

    def table(outcome, yes, no):
        return {f"{'stable' if a else 'unstable'}_{yes if b else no}":
                sum(1 for x, y in zip(stable, outcome) if x == a and y == b)
                for a in (True, False) for b in (True, False)}

    def rho(t):
        return min(p["rho"] for p in t["rest_points"])

    out = {"thetas": len(thetas), "with_stable_rest_point": sum(stable), **table(starts, "starts", "rests"),
           **table(crawls, "crawls", "does_not_crawl"),
           "unstable_that_rest": [[t["label"], rho(t)] for t, x, y in zip(thetas, stable, starts) if not x and not y],
           "unstable_that_do_not_crawl": [[t["label"], rho(t), t["from_reset"]]
                                          for t, x, y in zip(thetas, stable, crawls) if not x and not y],
           "stable_that_start": [[t["label"], rho(t), t["from_reset"]]
                                 for t, x, y in zip(thetas, stable, starts) if x and y]}
    swept = [(t, c) for t, c in zip(thetas, crawls) if t.get("bias_sweep")]
    if swept:
        moved = [(t, c) for t, c in swept if t["bias_sweep"]["bias_change"] is not None]
        out["bias_sweep"] = {
            "with_stable_rest_point": len(swept), "not_crawling": sum(1 for _, c in swept if not c),
            "none_stable_after_the_change": len(moved),
            "of_those_not_crawling": sum(1 for _, c in moved if not c),
            "crawl_after": sum(1 for t, c in moved if not c
                               and t["bias_sweep"]["from_reset"] / control_period >= CRAWLS)}
    if all("final" in t for t in thetas):
        final = np.array([t["final"] for t in thetas])
        edges = np.quantile(final, [0.25, 0.5, 0.75])
        quartile = np.searchsorted(edges, final, side="left")
        out["final_quartiles"] = [{"trials": int((quartile == i).sum()),
                                   "with_stable_rest_point": int(sum(s for s, qq in zip(stable, quartile) if qq == i)),
                                   "final_mean": float(final[quartile == i].mean())} for i in range(4)]
    return out


def _thetas(path: Path) -> tuple[str, int, list[dict], object]:
    """(task, seed, [{label, w, ...}], the run or None) of a run directory, a frozen-falls JSON or a
    crawler-optimum JSON."""
    if not path.exists():
        raise ValueError(f"{path} does not exist")
    if path.is_dir():
        run = load_run(path)
        if run.config.task != "crawler":
            raise ValueError(f"{path} is a {run.config.task} run; this tool reads the two-link crawler's")
        params = np.asarray(run.result["final_mean_params"], dtype=float)
        greedy = run.result.get("greedy_average_reward_per_trial")
        final = run.result.get("final_average_reward_per_trial")
        return run.config.task, run.config.seed, [
            {"label": f"trial {k}", "w": p, **({"greedy": float(greedy[k])} if greedy is not None else {}),
             **({"final": float(final[k])} if final is not None else {})}
            for k, p in enumerate(params)], run
    data = json.loads(path.read_text())
    if isinstance(data, dict) and "best_params" in data:  # tools/crawler_optimum.py's result
        return "crawler", 0, [{"label": "optimum", "w": np.asarray(data["best_params"], dtype=float)}], None
    if not isinstance(data, dict) or "thetas" not in data or "trial" not in data:
        raise ValueError(f"{path} is neither a crawler run directory, a tools/frozen_falls.py result nor a "
                         "tools/crawler_optimum.py result")
    m = 2
    return "crawler", 0, [{"label": f"trial {data['trial']}, {t['held']}", "w": np.asarray(t["theta"][:m * (m + 1)]),
                           "stopped": f"{t['stopped']} of {len(t['stopped_in_window'])}"} for t in data["thetas"]], None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", type=Path, help="a crawler run directory, a tools/frozen_falls.py JSON or "
                                                  "docs/results/crawler_optimum.json")
    parser.add_argument("--settle", type=int, default=20)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--count", type=int, default=200)
    parser.add_argument("--grid", type=int, default=51, help="the servo map's lattice: grid × grid targets")
    parser.add_argument("--kick-steps", type=int, default=5)
    parser.add_argument("--kick-std", type=float, default=0.02)
    parser.add_argument("--along", type=int, default=0, metavar="E",
                        help="a run directory: also whether each trial's θ has a stable rest point at every E-th "
                             "point of its recorded parameter path (curves.npz param_path)")
    parser.add_argument("--bias-sweep", action="store_true",
                        help="for each θ with a stable rest point: the smallest change of the shoulder's bias that "
                             "leaves none stable, and that controller's greedy speed from the reset")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    try:
        if args.along < 0 or (args.along and not args.source.is_dir()):
            raise ValueError("--along takes a number ≥ 1 of path points, and a run directory")
        if not (args.grid >= 2 and args.settle >= 0 and 1 <= args.count <= args.steps and args.kick_steps >= 0
                and 0 <= args.kick_std < float("inf")):
            raise ValueError("need --grid ≥ 2, --settle ≥ 0, 1 ≤ --count ≤ --steps, --kick-steps ≥ 0 "
                             "and a finite --kick-std ≥ 0")
        task, seed, thetas, run = _thetas(args.source)
        if args.out is not None and not args.out.parent.is_dir():
            raise ValueError(f"cannot write {args.out}: {args.out.parent} is not a directory")
    except (ValueError, OSError, KeyError, TypeError) as error:
        print(f"rest_points: error: {error}", file=sys.stderr)
        return 2
    table = servo_map(task, args.grid, args.settle)
    rows, where = [], []
    for i, theta in enumerate(thetas):
        theta["ideal_servo_rest_points"] = rest_points(theta["w"], 2)
        theta["rest_points"] = rest_points_measured(theta["w"], table)
        for j, point in enumerate(theta["rest_points"]):
            rows.append((theta["w"], np.array(point["u"])))
            where.append((i, j))
    # from the task's reset, as the run's greedy evaluation runs; then from each rest point, kicked
    speeds, motion = rest_speeds(task, [(t["w"], None) for t in thetas], seed, 0, args.steps, args.count)
    for theta, v, dq in zip(thetas, speeds, motion):
        theta.update(from_reset=float(v), from_reset_motion=float(dq))
    speeds, motion = rest_speeds(task, rows, seed, args.settle, args.steps, args.count, args.kick_steps,
                                 args.kick_std)
    for (i, j), v, dq in zip(where, speeds, motion):
        thetas[i]["rest_points"][j].update(speed=float(v), motion=float(dq), stays=bool(dq < STILL_JOINTS))
    for theta in thetas:
        points = "; ".join(
            f"q* ({', '.join(f'{x:.3f}' for x in p['q'])}) u* ({', '.join(f'{x:.3f}' for x in p['u'])}) "
            f"ρ {p['rho']:.2f} "
            f"λ {', '.join(f'{re:.2f}{im:+.2f}i' if im else f'{re:.2f}' for re, im in p['eigenvalues'])} "
            f"{'stable' if p['stable'] else 'unstable'}: {'stays' if p['stays'] else 'moves'} "
            f"(Δq {p['motion']:.3f}, {p['speed']:.4f} m/step)"
            for p in theta["rest_points"])
        extra = "".join(f", {k} {theta[k]:.4f}" if isinstance(theta[k], float) else f", {k} {theta[k]}"
                        for k in ("final", "greedy", "stopped") if k in theta)
        print(f"{theta['label']}: from reset {theta['from_reset']:.4f} m/step "
              f"(Δq {theta['from_reset_motion']:.3f}){extra}"
              f" | {points}")
    if args.along:
        path, steps, reward = run.curves["param_path"], run.curves["steps"], run.curves["window_reward"]
        for k, theta in enumerate(thetas):  # [step, stable rest point?, the window's reward while exploring]
            theta["stable_along_training"] = [
                [int(steps[t]), any(p["stable"] for p in rest_points_measured(path[k, t], table)), float(reward[k, t])]
                for t in range(0, path.shape[1], args.along)]
            print(f"{theta['label']}: stable rest point along training (every {args.along} path points): "
                  + "".join("S" if s else "." for _, s, _ in theta["stable_along_training"]))
    if args.bias_sweep:
        for theta in thetas:
            theta["bias_sweep"] = bias_sweep(theta["w"], table)
        swept = [t for t in thetas if t["bias_sweep"] and t["bias_sweep"]["bias_change"] is not None]
        speeds, _ = rest_speeds(task, [(np.array(t["bias_sweep"]["w"]), None) for t in swept], seed, 0, args.steps,
                                args.count) if swept else ([], [])
        for theta, v in zip(swept, speeds):
            theta["bias_sweep"]["from_reset"] = float(v)
        for theta in thetas:
            if theta["bias_sweep"]:
                b = theta["bias_sweep"]
                after = (f"shoulder bias {b['bias_change']:+g}: ρ {b['rho']:.2f}, "
                         f"from reset {b['from_reset']:.4f} m/step" if b["bias_change"] is not None
                         else "no change of the shoulder bias within 10 leaves none stable")
                print(f"{theta['label']}: from reset {theta['from_reset']:.4f} m/step; {after}")
    counts = summary(thetas, tasks.get(task).control_period)
    print(" ".join(f"{k} {v}" for k, v in counts.items() if isinstance(v, int)))
    if "bias_sweep" in counts:
        print("bias sweep: " + " ".join(f"{k} {v}" for k, v in counts["bias_sweep"].items()))
    if args.out is not None:
        command = "python tools/rest_points.py " + " ".join(argv if argv is not None else sys.argv[1:])
        out = {"summary": counts, "command": command,
               "source": str(args.source), "task": task, "settle": args.settle, "steps": args.steps,
               "count": args.count, "grid": args.grid, "kick_steps": args.kick_steps, "kick_std": args.kick_std,
               "servo_map": np.round(table, 6).tolist(),
               "thetas": [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in t.items()} for t in thetas]}
        text = json.dumps({**out, "servo_map": "SERVO_MAP"}, indent=1)  # the map on one line: 5 202 numbers
        text = text.replace('"SERVO_MAP"', json.dumps(out["servo_map"], separators=(",", ":")))
        tmp = args.out.with_suffix(args.out.suffix + ".tmp")
        tmp.write_text(text)
        tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
