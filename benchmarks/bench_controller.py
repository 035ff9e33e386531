"""Controller benchmark: per-step time, the solvers on captured QPs, the same QP through cvxpy, closed loop.

    python benchmarks/bench_controller.py [--json PATH] [--cvxpy-steps N]

States come from closed-loop runs of ``lab`` (1 car) and ``four_cars`` (4 cars, every obstacle, boundary
and car row); each state (with the car's true steering angle) is replayed through a fresh controller and the
whole step (braking paths, rows, QP, the check after the step) is timed with perf_counter_ns (wall) and with
the thread's CPU clock (``*_cpu_*``: on a shared, loaded machine the wall figures include the time the
process waited for a core; the CPU figures are what the step itself costs). The QPs that
needed a solver (neither the nominal input nor a one-row projection was the optimum) are captured and solved
again by every backend, the compiled active-set method, DAQP and OSQP, against Clarabel through cvxpy as the
reference: time and failures on feasible QPs (the active-set method also timed inside compiled code, where
the controller step calls it, without the Python call). The cvxpy baselines solve the very QPs the
controller assembled, in the same run. The closed loop runs with each solver in turn, interleaved
(``--repeats`` rounds; the best of each), so that the machine's load falls on both alike. ``after_idle``: the
same step timed after a 10 ms sleep (what a controller process does between 100 Hz states) and at once after
it, side by side: what waiting costs the step on this machine.
Targets (2-core machine): <= 40 us median and <= 150 us p99 per car step, >= 100x faster than cvxpy
rebuilt per step, >= 20,000 closed-loop car-steps per second on one core for four_cars (default solver).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.config import ControllerParams, load_scenario  # noqa: E402
from common.geometry import build_track, place_obstacles  # noqa: E402
from common.models import car_dynamics  # noqa: E402
from services.controller.core import Neighbour, Observation, SafetyController  # noqa: E402
from services.controller.qp import ActiveSetSolver, DaqpSolver, OsqpSolver, QPSolver  # noqa: E402
from services.controller.qp_kernel import MAX_ITER, solve_qp  # noqa: E402
from services.sim.core import simulate  # noqa: E402

SOLVERS = ("active_set", "daqp", "osqp")


@njit(cache=False)
def _solve_repeated(A, lo, up, p_diag, q, tol, z, n):  # type: ignore[no-untyped-def]
    """solve_qp n times from compiled code (as the controller step calls it): the solve without the Python call."""
    iters = 0
    for _ in range(n):
        iters += solve_qp(A, lo, up, p_diag, q, tol, z, MAX_ITER)[1]
    return iters


def _controller(sc: Any, track: Any, obstacles: Any, car: Any) -> SafetyController:
    """A fresh controller of ``car`` as the controller service builds it from the scenario."""
    return SafetyController(
        track,
        car,
        sc.vehicle,
        sc.controller,
        obstacles,
        max_neighbours=len(sc.cars) - 1,
        dynamics=car_dynamics(sc.vehicle, sc.sim),
    )


def _neighbours(others: list[dict], k: int) -> list[Neighbour]:
    """The other cars at trace step k (those whose trace reaches it), with their true steering angles."""
    return [
        Neighbour(o["x"][k], o["y"][k], o["v"][k] * math.cos(o["theta"][k]), o["v"][k] * math.sin(o["theta"][k]),
                  o["delta_actual"][k], o["theta"][k])
        for o in others
        if k < len(o["t"]) - 1
    ]  # fmt: skip


def replay(name: str) -> dict:
    """Time every car's controller step over the states of a closed-loop run."""
    sc = load_scenario(name)
    res = simulate(sc)
    track = build_track(sc.track)
    obstacles = place_obstacles(track, sc.obstacles)
    n = len(sc.cars)
    times: list[float] = []
    cpu_times: list[float] = []
    solved_times: list[float] = []
    qps: list[tuple] = []
    for i, car in enumerate(sc.cars):
        ctrl = _controller(sc, track, obstacles, car)
        tr = res.traces[car.id]
        others = [res.traces[c.id] for j, c in enumerate(sc.cars) if j != i]
        for k in range(len(tr["t"]) - 1):
            nbs = _neighbours(others, k)
            obs = Observation(tr["x"][k], tr["y"][k], tr["theta"][k], tr["v"][k])
            ctrl.mem.delta = tr["delta_actual"][k]
            c0 = time.thread_time_ns()
            t0 = time.perf_counter_ns()
            r = ctrl.step(obs, nbs, sc.sim.dt_s)
            t1 = time.perf_counter_ns()
            cpu_times.append((time.thread_time_ns() - c0) / 1e3)
            dt_us = (t1 - t0) / 1e3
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
        "step_cpu_median_us": float(np.median(cpu_times)),
        "step_cpu_p99_us": float(np.percentile(cpu_times, 99)),
        "solver_called_fraction": float(len(solved_times) / t.size),
        "solver_steps_median_us": float(np.median(s)),
        "solver_steps_p99_us": float(np.percentile(s, 99)),
        "_qps": qps,
    }


def after_idle(name: str = "four_cars", n: int = 300, idle_s: float = 0.01) -> dict:
    """The same step after the process slept ``idle_s`` (as a controller waits between 100 Hz states) and
    again at once: car 0's states of a closed-loop run, each stepped twice from the same memory, so the two
    figures differ only in what the machine kept warm (caches, predictors, the core's state) over the wait."""
    sc = load_scenario(name)
    res = simulate(sc, duration_s=min(n * sc.sim.dt_s + 1.0, 60.0))
    track = build_track(sc.track)
    obstacles = place_obstacles(track, sc.obstacles)
    car = sc.cars[0]
    ctrl = _controller(sc, track, obstacles, car)
    tr = res.traces[car.id]
    others = [res.traces[c.id] for c in sc.cars[1:]]
    cold: list[list[float]] = [[], []]  # wall, CPU (us)
    warm: list[list[float]] = [[], []]
    for k in range(min(n, len(tr["t"]) - 1)):
        nbs = _neighbours(others, k)
        obs = Observation(tr["x"][k], tr["y"][k], tr["theta"][k], tr["v"][k])
        hint = ctrl.mem.hint
        for out, sleep in ((cold, True), (warm, False)):
            ctrl.mem.delta, ctrl.mem.hint = tr["delta_actual"][k], hint
            if sleep:
                time.sleep(idle_s)
            c0 = time.thread_time_ns()
            t0 = time.perf_counter_ns()
            ctrl.step(obs, nbs, sc.sim.dt_s)
            out[0].append((time.perf_counter_ns() - t0) / 1e3)
            out[1].append((time.thread_time_ns() - c0) / 1e3)
    return {
        "scenario": name,
        "idle_s": idle_s,
        "steps": len(cold[0]),
        "after_idle_median_us": float(np.median(cold[0])),
        "after_idle_cpu_median_us": float(np.median(cold[1])),
        "at_once_median_us": float(np.median(warm[0])),
        "at_once_cpu_median_us": float(np.median(warm[1])),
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


def solvers_on_captured(qps: list, repeats: int = 200) -> dict:
    """Every backend on the captured QPs: median and p99 time per solve through the QPSolver protocol (a Python
    call) and failures on the feasible ones (feasible and optimum by Clarabel at 1e-10). A failure is a status
    other than solved, a row violated by more than 1e-6, or an objective worse than Clarabel's by more than
    1e-7 (1 + |f|): these QPs are flat along omega (W_omega << W_v), so solutions of equal cost can differ by
    1e-4 rad/s, and the cost is what decides. The active-set method is also timed inside compiled code
    (``compiled_median_us``: each QP solved ``repeats`` times in one compiled loop, the mean per solve)."""
    import cvxpy as cp

    params = load_scenario("lab").controller
    out: dict[str, dict] = {}
    refs = []
    for (P, q, A, lo, up), _ in qps:
        z = cp.Variable(3)
        fin_lo, fin_up = lo > -1e29, up < 1e29
        prob = cp.Problem(
            cp.Minimize(0.5 * cp.quad_form(z, P) + q @ z), [A[fin_lo] @ z >= lo[fin_lo], A[fin_up] @ z <= up[fin_up]]
        )
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        refs.append((np.asarray(z.value), float(prob.value)) if prob.status == "optimal" else None)
    feasible = [i for i, r in enumerate(refs) if r is not None]
    for name in SOLVERS:
        times, failures = [], 0
        for i in feasible:
            (P, q, A, lo, up), _ = qps[i]
            solver: QPSolver
            if name == "osqp":
                solver = OsqpSolver(P, len(lo), params)
            else:
                solver = DaqpSolver() if name == "daqp" else ActiveSetSolver()
            z_far = np.array([1e3, 1e3, 0.0])  # no shortcut: the nominal is never feasible here
            t0 = time.perf_counter_ns()
            status, zz, _ = solver.solve(P, q, A, lo, up, z_far, 1e-6)
            times.append((time.perf_counter_ns() - t0) / 1e3)
            f_ref = refs[i][1]  # type: ignore[index]
            f = float(0.5 * zz @ P @ zz + q @ zz)
            Az = A @ zz
            viol = float(np.max(np.maximum(lo - Az, Az - up)))
            if status != "solved" or viol > 1e-6 or f > f_ref + 1e-7 * (1.0 + abs(f_ref)):
                failures += 1
        out[name] = {
            "qps": len(feasible),
            "median_us": float(np.median(times)) if times else math.nan,
            "p99_us": float(np.percentile(times, 99)) if times else math.nan,
            "failures_on_feasible": failures,
        }
    compiled = []
    for i in feasible:
        (P, q, A, lo, up), _ = qps[i]
        p_diag, z = np.ascontiguousarray(np.diagonal(P)), np.empty(3)
        _solve_repeated(A, lo, up, p_diag, q, 1e-6, z, 1)
        t0 = time.perf_counter_ns()
        _solve_repeated(A, lo, up, p_diag, q, 1e-6, z, repeats)
        compiled.append((time.perf_counter_ns() - t0) / 1e3 / repeats)
    if compiled:
        out["active_set"]["compiled_median_us"] = float(np.median(compiled))
        out["active_set"]["compiled_p99_us"] = float(np.percentile(compiled, 99))
    out["infeasible_qps"] = len(refs) - len(feasible)
    return out


def closed_loop_rates(name: str, solvers: tuple[str, ...], repeats: int = 3) -> list[dict]:
    """Closed-loop car-steps per second with each solver, the runs interleaved (solver after solver, ``repeats``
    rounds) so that the machine's load falls on all alike; the best run of each (wall and CPU)."""
    best = {s: (math.inf, math.inf) for s in solvers}
    steps = {s: 0 for s in solvers}
    for _ in range(repeats):
        for solver in solvers:
            sc = load_scenario(name, [f"controller.solver={solver}"])
            c0 = time.process_time()
            t0 = time.perf_counter()
            res = simulate(sc)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            best[solver] = (min(best[solver][0], wall), min(best[solver][1], cpu))
            steps[solver] = res.summary["steps"] * len(sc.cars)
    return [
        {
            "scenario": name,
            "solver": s,
            "car_steps": steps[s],
            "wall_s": best[s][0],
            "car_steps_per_s": steps[s] / best[s][0],
            "cpu_s": best[s][1],
            "car_steps_per_cpu_s": steps[s] / best[s][1],
        }
        for s in solvers
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--cvxpy-steps", type=int, default=300, help="QPs to solve with cvxpy (default 300)")
    ap.add_argument("--repeats", type=int, default=3, help="closed-loop rounds over the solvers (default 3)")
    args = ap.parse_args()
    default = ControllerParams().solver
    one = replay("lab")
    four = replay("four_cars")
    cvx = cvxpy_baseline(four["_qps"], args.cvxpy_steps, rebuild=True)
    cvx_param = cvxpy_baseline(four["_qps"], args.cvxpy_steps, rebuild=False)
    solvers = solvers_on_captured(one["_qps"] + four["_qps"])
    idle = after_idle()
    rates = closed_loop_rates("lab", SOLVERS, args.repeats) + closed_loop_rates("four_cars", SOLVERS, args.repeats)
    rate = {(r["scenario"], r["solver"]): r for r in rates}
    for r in (one, four):
        r.pop("_qps")
    out = {
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
        "controller": [one, four],
        "cvxpy": cvx,
        "cvxpy_parametrised": cvx_param,
        "solvers_on_captured_qps": solvers,
        "speedup_vs_cvxpy_all_steps": cvx["median_us"] / four["step_median_us"],
        "speedup_vs_cvxpy_solver_steps": cvx["median_us"] / four["solver_steps_median_us"],
        "speedup_vs_cvxpy_parametrised_all_steps": cvx_param["median_us"] / four["step_median_us"],
        "default_solver": default,
        "closed_loop": rates,
        "after_idle": idle,
        "targets": {
            "step_median_us<=40": max(one["step_median_us"], four["step_median_us"]) <= 40,
            "step_p99_us<=150": max(one["step_p99_us"], four["step_p99_us"]) <= 150,
            "speedup>=100": cvx["median_us"] / four["step_median_us"] >= 100,
            "four_cars_car_steps_per_s>=20000": rate[("four_cars", default)]["car_steps_per_s"] >= 20000,
            "active_set_failures_on_feasible==0": solvers["active_set"]["failures_on_feasible"] == 0,
            "daqp_failures_on_feasible==0": solvers["daqp"]["failures_on_feasible"] == 0,
        },
    }
    for r in (one, four):
        print(
            f"{r['scenario']:<10} {r['cars']} car(s), {r['qp_rows']} QP rows: "
            f"step median {r['step_median_us']:.0f} us, "
            f"p99 {r['step_p99_us']:.0f} us (CPU: median {r['step_cpu_median_us']:.0f} us, "
            f"p99 {r['step_cpu_p99_us']:.0f} us); "
            f"a solver needed on {100 * r['solver_called_fraction']:.0f}% of steps, "
            f"those: median {r['solver_steps_median_us']:.0f} us, p99 {r['solver_steps_p99_us']:.0f} us"
        )
    print(
        f"{idle['scenario']} car 0, the same step after {1e3 * idle['idle_s']:.0f} ms idle / at once "
        f"({idle['steps']} states): median {idle['after_idle_median_us']:.0f} / {idle['at_once_median_us']:.0f} us "
        f"(CPU {idle['after_idle_cpu_median_us']:.0f} / {idle['at_once_cpu_median_us']:.0f} us)"
    )
    for name in SOLVERS:
        sv = solvers[name]
        inside = (
            f" (inside compiled code: median {sv['compiled_median_us']:.2f} us, p99 {sv['compiled_p99_us']:.2f} us)"
            if "compiled_median_us" in sv
            else ""
        )
        print(
            f"{name} on {sv['qps']} captured feasible QPs: median {sv['median_us']:.1f} us, p99 {sv['p99_us']:.1f} us"
            f"{inside}, {sv['failures_on_feasible']} failures"
        )
    for c in (cvx, cvx_param):
        print(
            f"cvxpy, {c['formulation']} (same QPs, {c['steps']}): median {c['median_us']:.0f} us, "
            f"p99 {c['p99_us']:.0f} us, median |z - ours| {c['median_abs_solution_difference']:.1e}, "
            f"{c['solver_failures']} solver failures"
        )
    print(
        f"speed-up vs cvxpy rebuilt per step: {out['speedup_vs_cvxpy_all_steps']:.0f}x over all steps, "
        f"{out['speedup_vs_cvxpy_solver_steps']:.0f}x on steps that need a solver; vs the parametrised cvxpy "
        f"problem: {out['speedup_vs_cvxpy_parametrised_all_steps']:.1f}x"
    )
    for r in rates:
        mark = " (default)" if r["solver"] == default else ""
        print(
            f"closed loop {r['scenario']}, {r['solver']}{mark}: {r['car_steps_per_s']:.0f} car-steps/s "
            f"({r['car_steps']} in {r['wall_s']:.2f} s; {r['car_steps_per_cpu_s']:.0f} per CPU second)"
        )
    print("targets:", ", ".join(f"{k}: {'met' if v else 'MISSED'}" for k, v in out["targets"].items()))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
