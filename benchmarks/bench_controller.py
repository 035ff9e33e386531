"""Controller benchmark: per-step time (assembly + solve), the same QP through cvxpy, closed-loop rate.

    python benchmarks/bench_controller.py [--json PATH] [--cvxpy-steps N]

States come from closed-loop runs of ``lab`` (1 car) and ``four_cars`` (4 cars, every obstacle, boundary
and car row); each state is replayed through a fresh controller and timed with perf_counter_ns. The cvxpy
baseline solves the very QP the controller assembled (same P, q, A, l, u, as a parametrised problem, so
cvxpy compiles once) in the same run. Targets (2-core machine): <= 150 us median per car step, >= 30x
faster than cvxpy, >= 3,000 closed-loop car-steps per second per core.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.config import load_scenario  # noqa: E402
from common.geometry import build_track, place_obstacles  # noqa: E402
from services.controller.core import Neighbour, Observation, SafetyController  # noqa: E402
from services.sim.core import simulate  # noqa: E402


def replay(name: str) -> dict:
    """Time every car's controller step over the states of a closed-loop run."""
    sc = load_scenario(name)
    res = simulate(sc)
    track = build_track(sc.track)
    obstacles = place_obstacles(track, sc.obstacles)
    n = len(sc.cars)
    times: list[float] = []
    solved_times: list[float] = []
    qps: list[tuple] = []
    for i, car in enumerate(sc.cars):
        ctrl = SafetyController(track, car, sc.vehicle, sc.controller, obstacles, max_neighbours=n - 1)
        tr = res.traces[car.id]
        others = [res.traces[c.id] for j, c in enumerate(sc.cars) if j != i]
        for k in range(len(tr["t"])):
            nbs = [
                Neighbour(
                    o["x"][k], o["y"][k], o["v"][k] * math.cos(o["theta"][k]), o["v"][k] * math.sin(o["theta"][k])
                )
                for o in others
                if k < len(o["t"])
            ]
            obs = Observation(tr["x"][k], tr["y"][k], tr["theta"][k], tr["v"][k])
            t0 = time.perf_counter_ns()
            r = ctrl.step(obs, nbs, sc.sim.dt_s)
            dt_us = (time.perf_counter_ns() - t0) / 1e3
            times.append(dt_us)
            if r.iterations > 0:
                solved_times.append(dt_us)
                if len(qps) < 100000:
                    qps.append((ctrl.qp_data(), np.array([r.v_mps, r.omega_radps, r.slack])))
    t = np.array(times)
    s = np.array(solved_times) if solved_times else np.array([math.nan])
    return {
        "scenario": name,
        "cars": n,
        "qp_rows": int(ctrl.m),
        "steps": int(t.size),
        "step_median_us": float(np.median(t)),
        "step_p99_us": float(np.percentile(t, 99)),
        "osqp_called_fraction": float(len(solved_times) / t.size),
        "osqp_steps_median_us": float(np.median(s)),
        "osqp_steps_p99_us": float(np.percentile(s, 99)),
        "_qps": qps,
    }


def cvxpy_baseline(qps: list, n_steps: int, rebuild: bool) -> dict:
    """Solve the recorded QPs with cvxpy and compare the solutions with ours.

    ``rebuild=False``: one parametrised problem compiled once (cvxpy at its fastest);
    ``rebuild=True``: a new Problem every step, as a straightforward per-step script does.
    """
    import cvxpy as cp

    (P, q, A, lo, up), _ = qps[0]
    m = A.shape[0]
    z = cp.Variable(3)
    qp, Ap, lp, upp = cp.Parameter(3), cp.Parameter((m, 3)), cp.Parameter(m), cp.Parameter(m)
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, P) + qp @ z), [Ap @ z >= lp, Ap @ z <= upp])
    idx = np.linspace(0, len(qps) - 1, min(n_steps, len(qps))).astype(int)
    times, errs, failed = [], [], 0
    for i in idx:
        (P_i, q_i, A_i, lo_i, up_i), mine = qps[i]
        lo_f, up_f = np.maximum(lo_i, -1e6), np.minimum(up_i, 1e6)  # finite values; 1e6 is inactive here
        t0 = time.perf_counter_ns()
        try:
            if rebuild:
                zz = cp.Variable(3)
                pr = cp.Problem(
                    cp.Minimize(0.5 * cp.quad_form(zz, P_i) + q_i @ zz), [A_i @ zz >= lo_f, A_i @ zz <= up_f]
                )
                pr.solve()
                val = zz.value
            else:
                qp.value, Ap.value, lp.value, upp.value = q_i, A_i, lo_f, up_f
                prob.solve(solver=cp.CLARABEL)
                val = z.value
        except cp.error.SolverError:
            failed += 1
            continue
        times.append((time.perf_counter_ns() - t0) / 1e3)
        if val is not None:
            errs.append(float(np.max(np.abs(val - mine))))
    return {
        "formulation": "new cvxpy Problem every step, default solver"
        if rebuild
        else "parametrised cvxpy Problem compiled once, Clarabel",
        "steps": int(len(idx)),
        "solver_failures": failed,
        "median_us": float(np.median(times)),
        "p99_us": float(np.percentile(times, 99)),
        "median_abs_solution_difference": float(np.median(errs)) if errs else None,
    }


def closed_loop_rate(name: str, repeats: int = 3) -> dict:
    sc = load_scenario(name)
    best = math.inf
    steps = 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = simulate(sc)
        best = min(best, time.perf_counter() - t0)
        steps = res.summary["steps"] * len(sc.cars)
    return {"scenario": name, "car_steps": steps, "wall_s": best, "car_steps_per_s": steps / best}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--cvxpy-steps", type=int, default=300, help="QPs to solve with cvxpy (default 300)")
    args = ap.parse_args()
    one = replay("lab")
    four = replay("four_cars")
    cvx = cvxpy_baseline(four["_qps"], args.cvxpy_steps, rebuild=True)
    cvx_param = cvxpy_baseline(four["_qps"], args.cvxpy_steps, rebuild=False)
    rates = [closed_loop_rate("lab"), closed_loop_rate("four_cars")]
    for r in (one, four):
        r.pop("_qps")
    out = {
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
        "controller": [one, four],
        "cvxpy": cvx,
        "cvxpy_parametrised": cvx_param,
        "speedup_vs_cvxpy_osqp_steps": cvx["median_us"] / four["osqp_steps_median_us"],
        "speedup_vs_cvxpy_all_steps": cvx["median_us"] / four["step_median_us"],
        "speedup_vs_cvxpy_parametrised_osqp_steps": cvx_param["median_us"] / four["osqp_steps_median_us"],
        "closed_loop": rates,
        "targets": {
            "step_median_us<=150": max(one["step_median_us"], four["step_median_us"]) <= 150,
            "speedup>=30": cvx["median_us"] / four["osqp_steps_median_us"] >= 30,
            "car_steps_per_s>=3000": min(r["car_steps_per_s"] for r in rates) >= 3000,
        },
    }
    for r in (one, four):
        print(
            f"{r['scenario']:<10} {r['cars']} car(s), {r['qp_rows']} QP rows: "
            f"step median {r['step_median_us']:.0f} us, "
            f"p99 {r['step_p99_us']:.0f} us; OSQP called on {100 * r['osqp_called_fraction']:.0f}% of steps, "
            f"those: median {r['osqp_steps_median_us']:.0f} us, p99 {r['osqp_steps_p99_us']:.0f} us"
        )
    for c in (cvx, cvx_param):
        print(
            f"cvxpy, {c['formulation']} (same QPs, {c['steps']}): median {c['median_us']:.0f} us, "
            f"p99 {c['p99_us']:.0f} us, median |z - ours| {c['median_abs_solution_difference']:.1e}, "
            f"{c['solver_failures']} solver failures"
        )
    print(
        f"speed-up vs cvxpy rebuilt per step: {out['speedup_vs_cvxpy_osqp_steps']:.0f}x on steps that call OSQP, "
        f"{out['speedup_vs_cvxpy_all_steps']:.0f}x over all steps; vs the parametrised cvxpy problem: "
        f"{out['speedup_vs_cvxpy_parametrised_osqp_steps']:.1f}x"
    )
    for r in rates:
        print(
            f"closed loop {r['scenario']}: {r['car_steps_per_s']:.0f} car-steps/s "
            f"({r['car_steps']} in {r['wall_s']:.2f} s)"
        )
    print("targets:", ", ".join(f"{k}: {'met' if v else 'MISSED'}" for k, v in out["targets"].items()))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
