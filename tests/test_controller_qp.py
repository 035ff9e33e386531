"""The QP: rows hold at every solved step, the state after each step is verified, the optimum matches an
independent solver on captured QPs, failures return the backup."""

from __future__ import annotations

import math

import cvxpy as cp
import msgspec
import numpy as np
import pytest

import services.sim.core as sim_core
from common.config import load_scenario
from common.geometry import Circle, build_track, place_obstacles
from common.models import PlantState, car_dynamics, plant_step
from services.controller import barriers as B
from services.controller import kernels as K
from services.controller import qp_kernel as QK
from services.controller import step_kernels as SK
from services.controller.braking import braking_path, to_world
from services.controller.core import Neighbour, Observation, SafetyController
from services.controller.qp import ActiveSetSolver, DaqpSolver, OsqpSolver
from services.sim.core import simulate


def _replay(scenario: str, over: list[str], duration: float, every: int = 1):
    """Closed-loop states of car 0 replayed through a fresh controller: yields (controller, observation,
    neighbours, result) for each step."""
    sc = load_scenario(scenario, over)
    res = simulate(sc, duration_s=duration)
    track = build_track(sc.track)
    obstacles = place_obstacles(track, sc.obstacles)
    dyn = car_dynamics(sc.vehicle, sc.sim)
    n = len(sc.cars)
    ctrl = SafetyController(track, sc.cars[0], sc.vehicle, sc.controller, obstacles, max_neighbours=n - 1, dynamics=dyn)
    tr = res.traces[sc.cars[0].id]
    others = [res.traces[c.id] for c in sc.cars[1:]]
    for k in range(0, len(tr["t"]) - 1, every):
        nbs = [
            Neighbour(
                o["x"][k],
                o["y"][k],
                o["v"][k] * math.cos(o["theta"][k]),
                o["v"][k] * math.sin(o["theta"][k]),
                o["delta_actual"][k],
                o["theta"][k],
            )
            for o in others
            if k < len(o["t"]) - 1
        ]
        obs = Observation(tr["x"][k], tr["y"][k], tr["theta"][k], tr["v"][k])
        ctrl.mem.delta = tr["delta_actual"][k]
        yield sc, ctrl, obs, nbs, ctrl.step(obs, nbs, sc.sim.dt_s)


@pytest.mark.parametrize(
    ("scenario", "over"),
    [
        ("lab", []),
        ("lab", ["controller.mode=lookahead", "sim.speed_lag_s=0.3"]),
        ("lab", ["controller.mode=ihocbf"]),
        ("lab", ["controller.mode=cbf", "vehicle.brake_max_mps2=1.5"]),
        ("four_cars", []),
        ("follow", ["controller.car_barrier=static"]),
    ],
)
def test_every_row_holds_at_every_solved_step(scenario, over):
    """Replay closed-loop states through a fresh controller: at each solved step every barrier row of the QP
    holds (row value - bound >= -1e-6), in every mode and setting; nearly every step is solved."""
    solved = total = 0
    for _, _, _, _, r in _replay(scenario, over, 8.0):
        total += 1
        if r.status != "solved":
            continue
        solved += 1
        assert np.all(r.cbf_margin[np.isfinite(r.cbf_margin)] >= -1e-6), r.cbf_margin.min()
    assert solved > 0.95 * total


def test_states_after_accepted_commands_keep_braking_safe():
    """The independent recomputation of the check: from replayed states with their steering angle, the
    plant after the accepted command leaves every obstacle barrier >= min(h now, 0) - 1e-6."""
    checked = 0
    sc = load_scenario("lab", ["sim.speed_lag_s=0.3", "sim.steer_lag_s=0.08"])
    res = simulate(sc, duration_s=10.0)
    track = build_track(sc.track)
    obstacles = place_obstacles(track, sc.obstacles)
    dyn = car_dynamics(sc.vehicle, sc.sim)
    tr = res.traces["car1"]
    ox = np.array([o.x_m for o in obstacles])
    oy = np.array([o.y_m for o in obstacles])
    for k in range(0, len(tr["t"]) - 1, 3):
        ctrl = SafetyController(track, sc.cars[0], sc.vehicle, sc.controller, obstacles, dynamics=dyn)
        ctrl.mem.delta = tr["delta_actual"][k]
        s0 = PlantState(tr["x"][k], tr["y"][k], tr["theta"][k], tr["v"][k], tr["delta_actual"][k])
        r = ctrl.step(Observation(s0.x_m, s0.y_m, s0.theta_rad, s0.v_mps), [], sc.sim.dt_s)
        if r.status != "solved":
            continue
        rr = ctrl.obs_r

        def h_of(s: PlantState, ctrl: SafetyController = ctrl, rr: np.ndarray = rr) -> np.ndarray:
            bp = braking_path(s.v_mps, s.delta_rad, ctrl.l_m, dyn)
            P, dth, dv, dd = to_world(bp, s.x_m, s.y_m, s.theta_rad)
            return B.path_barriers(P, dth, dv, dd, ox, oy, rr + bp.sag_m).h

        s1 = plant_step(s0, r.v_mps, r.delta_rad, sc.sim.dt_s, dyn)
        h0, h1 = h_of(s0), h_of(s1)
        assert np.all(h1 >= np.minimum(h0, 0.0) - 2e-6), (k, h0, h1)
        checked += 1
    assert checked > 250


def _captured(scenario: str, over: list[str], duration: float, every: int = 3) -> list[tuple]:
    """QPs the controller actually built in closed loop (every ``every``-th step: those the closed-form cases
    answer and those that needed the solver)."""
    return [ctrl.qp_data() for _, ctrl, _, _, _ in _replay(scenario, over, duration, every)]


def _reference(P, q, A, lo, up):
    z = cp.Variable(3)
    fin_lo, fin_up = lo > -1e29, up < 1e29
    cons = [A[fin_lo] @ z >= lo[fin_lo], A[fin_up] @ z <= up[fin_up]]
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, P) + q @ z), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return prob.status, (None if z.value is None else np.asarray(z.value)), prob.value


def _as_good(P, q, A, lo, up, z, f_ref) -> bool:
    """z is feasible to 1e-6 and its cost no worse than the reference's (these QPs are flat along omega,
    W_omega << W_v: equally good solutions can differ by 1e-4 rad/s, so the cost decides)."""
    Az = A @ z
    f = float(0.5 * z @ P @ z + q @ z)
    return float(np.max(np.maximum(lo - Az, Az - up))) <= 1e-6 and f <= f_ref + 1e-7 * (1.0 + abs(f_ref))


def _kernel(P, q, A, lo, up, tol=1e-6, max_iter=QK.MAX_ITER) -> tuple[str, np.ndarray, int]:
    """The compiled active-set method from the unconstrained optimum (no shortcut at the nominal input)."""
    z = np.empty(3)
    code, iters = QK.solve_qp(A, lo, up, np.ascontiguousarray(np.diagonal(P)), q, tol, z, max_iter)
    return SK.STATUS[code], z, iters


@pytest.mark.slow
def test_captured_qps_solved_by_daqp_and_the_active_set_method_match_an_independent_solver_with_no_failure():
    """QPs captured from closed-loop runs (one car, four cars): on every one the reference finds feasible,
    DAQP and the compiled active-set method (through its QPSolver object, and from the unconstrained optimum
    without the shortcut at the nominal input) report solved and are as good as the reference: feasible to
    1e-6, cost no worse. OSQP, the other backend, is held to 1e-3 where it reports solved."""
    qps = _captured("lab", [], 14.0) + _captured("four_cars", [], 10.0, every=7)
    assert len(qps) >= 300
    daqp, active_set, osqp_fail = DaqpSolver(), ActiveSetSolver(), 0
    zb = np.empty(3)
    easy_seen = hard_seen = 0
    params = load_scenario("lab").controller
    compared = 0
    for P, q, A, lo, up in qps:
        status, ref, f_ref = _reference(P, q, A, lo, up)
        if status != "optimal":
            continue  # infeasible QPs: the backup acts, nothing to compare
        z_nom = np.linalg.solve(P, -q)
        for solver in (daqp, active_set):
            st, z, _ = solver.solve(P, q, A, lo, up, z_nom, 1e-6)
            assert st == "solved", (solver, st)
            assert _as_good(P, q, A, lo, up, z, f_ref), (solver, z, ref)
        st, z, iters = _kernel(P, q, A, lo, up)
        assert st == "solved" and iters >= 1 and _as_good(P, q, A, lo, up, z, f_ref), (st, z, ref)
        # The controller's closed-form cases give the same optimum.
        easy = K.easy_qp(A, lo, up, np.ascontiguousarray(np.diagonal(P)), z_nom, 1e-7, zb)
        hard_seen += easy < 0
        if easy >= 0:
            easy_seen += 1
            assert _as_good(P, q, A, lo, up, zb, f_ref)
        ost, oz, _ = OsqpSolver(P, len(lo), params).solve(P, q, A, lo, up, z_nom, 1e-6)
        if ost == "solved":
            assert np.allclose(oz, ref, atol=1e-3)
        else:
            osqp_fail += 1
        compared += 1
    assert compared >= 250 and easy_seen >= 50 and hard_seen >= 50, (compared, easy_seen, hard_seen)


def test_unconstrained_step_returns_the_nominal_input_without_solving():
    sc = load_scenario("lab", ["controller.mode=lookahead"])
    track = build_track(sc.track)
    ctrl = SafetyController(track, sc.cars[0], sc.vehicle, sc.controller, [])
    x, y, th = track.station(0.3)
    r = ctrl.step(Observation(x, y, th, 0.4), [], 0.01)
    assert r.status == "solved" and r.iterations == 0
    assert r.v_mps == r.v_nom_mps == 0.4
    assert r.omega_radps == r.omega_nom_radps


def test_infeasible_qp_returns_the_backup():
    """Inside an obstacle's safety circle and driving at it: no admissible command satisfies the rows, so
    the step returns the backup (v = 0, neutral steering) with status 'infeasible' and does not raise."""
    sc = load_scenario("lab", ["controller.mode=cbf"])
    track = build_track(sc.track)
    x, y, th = track.station(1.0)
    ob = Circle(x + 0.08 * math.cos(th), y + 0.08 * math.sin(th), 0.035)  # closer than r_safe = 0.095
    ctrl = SafetyController(track, sc.cars[0], sc.vehicle, sc.controller, [ob])
    r = ctrl.step(Observation(x, y, th, 0.4), [], 0.01)
    assert r.status in ("infeasible", "braking")
    assert r.v_mps == 0.0 and r.omega_radps == 0.0 and r.delta_rad == 0.0
    assert r.stopped
    assert ctrl.mem.infeasible == 1


def test_relative_velocity_credit_relaxes_the_row_for_a_receding_car():
    """Thesis sec. 6.2: a leader moving away makes the follower's row less restrictive than the static one.
    For a car that cannot stop at once the credit is the leader's motion while braking at its limit."""
    track = build_track(load_scenario("follow").track)
    x, y, th = track.station(0.5)
    ahead = Neighbour(x + 0.2 * math.cos(th), y + 0.2 * math.sin(th), 0.3 * math.cos(th), 0.3 * math.sin(th))
    for setting in ([], ["vehicle.ideal=true"]):
        v = {}
        for mode in ("static", "relative_velocity"):
            sc = load_scenario("follow", [f"controller.car_barrier={mode}", "controller.mode=lookahead", *setting])
            sc = msgspec.structs.replace(sc, cars=[sc.cars[1]])
            ctrl = SafetyController(
                track,
                sc.cars[0],
                sc.vehicle,
                sc.controller,
                [],
                max_neighbours=1,
                dynamics=car_dynamics(sc.vehicle, sc.sim),
            )
            v[mode] = ctrl.step(Observation(x, y, th, 0.4), [ahead], 0.01).v_mps
        assert v["relative_velocity"] > v["static"] + 0.01, (setting, v)


# ---------------------------------------------------------------------------------------- random hard QPs
INF = 1e30


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _weights(rng: np.random.Generator) -> np.ndarray:
    """A diagonal P around the controller's (W_v, W_omega, 2 p_slack), a decade or more either way."""
    return np.array([10 ** rng.uniform(0, 4), 10 ** rng.uniform(-1, 1), 10 ** rng.uniform(0, 3)])


def _degenerate_qp(rng: np.random.Generator):
    """A QP whose optimum z* is known by construction: 0-2 equalities and 1-5 rows active at z* (normals
    that are independent, non-negative combinations of the others, nearly parallel to another active row,
    or the very same row, sides either way), their multipliers of the right sign (zero for some: weakly
    active), q = -P z* + A' lambda (the KKT conditions at z*), then up to 30 rows inactive at z* (some
    nearly parallel to an active one, as close as 1e-5) and inert rows. Row norms 1e-3..30 (the
    controller's are 3e-7..3). Returns (P, q, A, lo, up, z*)."""
    P = np.diag(_weights(rng))
    zs = rng.normal(size=3) * np.array([0.5, 2.0, 0.3])
    base = [_unit(rng) for _ in range(3)]
    if rng.random() < 0.3:  # a steering-like row: no slack component
        base[0][2] = 0.0
        base[0] /= np.linalg.norm(base[0])
    A: list[np.ndarray] = []
    lo: list[float] = []
    up: list[float] = []
    lam: list[float] = []
    n_eq = int(rng.integers(0, 3))
    for j in range(n_eq):  # the controller's equalities (slack fixed, curvature) are independent
        a = base[j] * 10 ** rng.uniform(-3, 1)
        A.append(a), lo.append(a @ zs), up.append(a @ zs), lam.append(3.0 * rng.normal())
    for _ in range(int(rng.integers(1, 6))):
        t = rng.random()
        if t < 0.25 and n_eq < 3:
            a = base[rng.integers(n_eq, 3)].copy()
        elif t < 0.5:
            w = rng.uniform(0, 1, size=3) * (rng.random(3) < 0.7)
            a = sum(wi * b for wi, b in zip(w, base, strict=True)) + 1e-3 * base[0]
        elif t < 0.8 and A:
            a = A[rng.integers(len(A))] * (1 + rng.normal(size=3) * 10 ** rng.uniform(-9, -4))
        else:
            a = (A[rng.integers(len(A))] if A else base[0]) * rng.choice([-1.0, 1.0])
        a = a * 10 ** rng.uniform(-3, 1)
        b = a @ zs
        m = rng.uniform(0, 5) if rng.random() < 0.8 else 0.0
        if rng.random() < 0.5:  # lower bound active: lambda >= 0
            A.append(a), lo.append(b), up.append(INF if rng.random() < 0.5 else b + 10 ** rng.uniform(-3, 0))
            lam.append(m)
        else:  # upper bound active: lambda <= 0
            A.append(a), lo.append(-INF if rng.random() < 0.5 else b - 10 ** rng.uniform(-3, 0)), up.append(b)
            lam.append(-m)
    n_active = len(A)
    for _ in range(int(rng.integers(0, 30))):
        a = _unit(rng) if rng.random() < 0.5 else A[rng.integers(n_active)] * (1 + rng.normal(size=3) * 1e-5)
        a = a * 10 ** rng.uniform(-3, 1)
        b, gap = a @ zs, 10 ** rng.uniform(-5, 0)
        if rng.random() < 0.5:
            A.append(a), lo.append(b - gap), up.append(INF)
        else:
            A.append(a), lo.append(-INF if rng.random() < 0.5 else b - 2 * gap), up.append(b + gap)
        lam.append(0.0)
    for _ in range(int(rng.integers(0, 3))):  # inert rows, as the controller's unused ones
        A.append(np.zeros(3)), lo.append(-INF if rng.random() < 0.5 else -1.0), up.append(INF), lam.append(0.0)
    Am, lam_v = np.array(A), np.array(lam)
    q = -P @ zs + Am.T @ lam_v
    perm = rng.permutation(len(lo))
    return P, q, np.ascontiguousarray(Am[perm]), np.array(lo)[perm], np.array(up)[perm], zs


def _infeasible_qp(rng: np.random.Generator):
    """A QP infeasible by construction (a Farkas combination of its rows is 0 >= gap > 0), gap 1e-4..1: two
    parallel rows facing away; a1 z >= 1, a2 z >= 1, (a1 + a2) z <= 2 - gap; four equalities in R^3; a box
    and a row beyond its corner; an equality given twice and a row beyond it. Each row scaled by 1e-2..1e2,
    with up to 20 rows that hold near the origin."""
    P = np.diag(_weights(rng))
    q = rng.normal(size=3) * np.diagonal(P)
    a1, a2, a3 = _unit(rng), _unit(rng), _unit(rng)
    gap = 10 ** rng.uniform(-4, 0)
    kind = int(rng.integers(5))
    if kind == 0:
        s = 10 ** rng.uniform(-1, 1)
        rows = [(a1, 1.0, INF), (s * a1, -INF, s * (1.0 - gap))]
    elif kind == 1:
        rows = [(a1, 1.0, INF), (a2, 1.0, INF), (a1 + a2, -INF, 2.0 - gap)]
    elif kind == 2:
        zz = rng.normal(size=3)
        a4 = a1 + 2 * a2 - a3
        rows = [(a, a @ zz, a @ zz) for a in (a1, a2, a3)] + [(a4, a4 @ zz + gap, a4 @ zz + gap)]
    elif kind == 3:
        rows = [(e, -1.0, 1.0) for e in np.eye(3)] + [(np.ones(3), 3.0 + gap, INF)]
    else:
        rows = [(a1, 1.0, 1.0), (2 * a1, 2.0, 2.0), (a1, -INF, 1.0 - gap), (a2, -1.0, 1.0)]
    rows += [(_unit(rng), -10.0, INF) for _ in range(int(rng.integers(0, 20)))]
    A, lo, up = [], [], []
    for a, low, high in rows:
        s = 10 ** rng.uniform(-2, 2)
        A.append(s * a), lo.append(s * low if low > -INF else -INF), up.append(s * high if high < INF else INF)
    perm = rng.permutation(len(lo))
    return P, q, np.ascontiguousarray(np.array(A)[perm]), np.array(lo)[perm], np.array(up)[perm]


def _controller_like_qp(rng: np.random.Generator):
    """Rows shaped like the controller's: speed box, yaw-rate box, the steering pair (-k c, 1, 0), the slack
    row, a CLF row (g_v, g_w, -1) <= b, 2-30 barrier rows (a_v, a_w, 0) >= lo through a feasible point with
    slack 1e-6..1 of their norm, a third of them nearly parallel to a steering row (1e-10..1e-3, facing it or
    not); for about a third a row beyond the speed and yaw-rate box (infeasible)."""
    P = np.diag([10 ** rng.uniform(2, 4), 10 ** rng.uniform(-1, 1), 2 * 10 ** rng.uniform(0, 3)])
    q = -P @ np.array([rng.uniform(0, 0.8), 2 * rng.normal(), 0.0])
    v_lo = rng.uniform(0, 0.6)
    v_hi = v_lo + rng.uniform(0, 0.4)
    w_max = rng.uniform(2, 15)
    k_hi, k_lo, c, vb = rng.uniform(1, 8), -rng.uniform(1, 8), rng.uniform(0.3, 1.0), rng.uniform(0, 0.8)
    st_pos, st_neg = np.array([-k_hi * c, 1.0, 0.0]), np.array([-k_lo * c, 1.0, 0.0])
    u1 = rng.uniform(v_lo, v_hi)
    w_f = rng.uniform(max(k_lo * (vb + c * u1), -w_max), min(k_hi * (vb + c * u1), w_max))
    g, b_clf = np.array([rng.normal(), rng.normal(), -1.0]), rng.normal()
    z_f = np.array([u1, w_f, max(0.0, g[0] * u1 + g[1] * w_f - b_clf)])
    rows = [(np.array([1.0, 0, 0]), v_lo, v_hi), (np.array([0, 1.0, 0]), -w_max, w_max), (st_pos, -INF, k_hi * vb),
            (st_neg, k_lo * vb, INF), (np.array([0, 0, 1.0]), 0.0, INF), (g, -INF, b_clf)]  # fmt: skip
    for _ in range(int(rng.integers(2, 30))):
        if rng.random() < 0.3:
            a = (st_pos if rng.random() < 0.5 else st_neg) * (1 + rng.normal(size=3) * 10 ** rng.uniform(-10, -3))
            a *= rng.choice([-1.0, 1.0])
        else:
            a = np.array([rng.normal(), 0.1 * rng.normal(), 0.0])
        a = a * 10 ** rng.uniform(-3, 1)
        rows.append((a, a @ z_f - 10 ** rng.uniform(-6, 0) * np.linalg.norm(a), INF))
    if rng.random() < 0.35:
        a = np.array([rng.normal(), rng.normal(), 0.0])
        top = max(a[0] * v_lo, a[0] * v_hi) + abs(a[1]) * w_max
        rows.append((a, top + 10 ** rng.uniform(-4, 0) * np.linalg.norm(a), INF))
    perm = rng.permutation(len(rows))
    A = np.ascontiguousarray(np.array([rows[i][0] for i in perm]))
    return P, q, A, np.array([rows[i][1] for i in perm]), np.array([rows[i][2] for i in perm])


def _active_at(A, lo, up, z) -> np.ndarray:
    Az = A @ z
    scale = 1e-12 * (1.0 + np.abs(Az))
    return np.flatnonzero((np.abs(Az - lo) <= scale) | (np.abs(Az - up) <= scale))


def test_active_set_method_reaches_the_known_optimum_of_random_degenerate_qps():
    """2000 QPs with a known optimum (_degenerate_qp): the method reports solved, and its solution is
    feasible to 1e-6 with a cost no worse than the optimum's (by 1e-7 (1 + |f*|)). Among them: more rows
    active at the optimum than variables, nearly parallel active rows, duplicated rows, equalities."""
    rng = np.random.default_rng(11)
    seen = {"more_active_than_3": 0, "nearly_parallel_active": 0, "equalities": 0}
    for k in range(2000):
        P, q, A, lo, up, zs = _degenerate_qp(rng)
        st, z, iters = _kernel(P, q, A, lo, up)
        f_star = float(0.5 * zs @ P @ zs + q @ zs)
        assert st == "solved" and _as_good(P, q, A, lo, up, z, f_star), (k, st, iters, z, zs)
        act = _active_at(A, lo, up, zs)
        seen["more_active_than_3"] += act.size > 3
        seen["equalities"] += bool(np.any(lo == up))
        nrm = A[act] / np.linalg.norm(A[act], axis=1, keepdims=True).clip(1e-300)
        cos = np.abs(nrm @ nrm.T)[np.triu_indices(act.size, 1)]
        seen["nearly_parallel_active"] += bool(np.any((cos > 1 - 1e-8) & (cos < 1 - 1e-18)))
    assert min(seen.values()) >= 200, seen


def test_active_set_method_reports_infeasible_qps_as_infeasible_as_the_reference_does():
    """QPs infeasible by construction (_infeasible_qp: parallel rows facing away, three half-spaces, four
    equalities, a box and a row beyond it, a duplicated equality): the reference says infeasible, and so does
    the method, on every one."""
    rng = np.random.default_rng(12)
    for k in range(300):
        P, q, A, lo, up = _infeasible_qp(rng)
        assert _reference(P, q, A, lo, up)[0] == "infeasible", k
        st, _, _ = _kernel(P, q, A, lo, up)
        assert st == "infeasible", (k, st)
        assert ActiveSetSolver().solve(P, q, A, lo, up, np.linalg.solve(P, -q), 1e-6)[0] == "infeasible"


def test_active_set_method_agrees_with_the_reference_on_controller_shaped_qps():
    """600 QPs shaped like the controller's (_controller_like_qp, steering rows and nearly parallel barrier
    rows, the CLF row with its slack): where the reference finds the optimum the method reports solved and is
    as good (feasible to 1e-6, cost no worse); where the reference finds the QP infeasible, so does the
    method. Both outcomes occur often."""
    rng = np.random.default_rng(13)
    seen = {"optimal": 0, "infeasible": 0}
    for k in range(600):
        P, q, A, lo, up = _controller_like_qp(rng)
        status, ref, f_ref = _reference(P, q, A, lo, up)
        st, z, _ = _kernel(P, q, A, lo, up)
        if status == "optimal":
            assert st == "solved" and _as_good(P, q, A, lo, up, z, f_ref), (k, st, z, ref)
        elif status == "infeasible":
            assert st == "infeasible", (k, st, z)
        else:
            continue  # the reference unsure: nothing to compare
        seen[status] += 1
    assert min(seen.values()) >= 150, seen


def test_active_set_method_statuses_for_the_iteration_limit_the_check_and_an_empty_row():
    """An iteration limit too small is solver_failed; a solution within the method's own tolerance but not
    within a tighter check is check_failed; a zero row with a bound it cannot meet is infeasible; and the
    iterations are counted as DAQP counts them."""
    P = np.diag([2000.0, 1.0, 200.0])
    q = -P @ np.array([0.4, 1.0, 0.0])
    A = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 1.0]])
    lo = np.array([-INF, -INF, -INF])
    up = np.array([0.2, 0.5, 0.3])
    st, z, iters = _kernel(P, q, A, lo, up)
    # the speed row, then the sum row (the yaw-rate row then holds), then the pass that finds none violated
    assert st == "solved" and iters == 3
    assert np.allclose(z[0], 0.2) and np.isclose(z.sum(), 0.3) and z[1] < 0.5
    assert _kernel(P, q, A, lo, up, max_iter=1)[0] == "solver_failed"
    up_tiny = np.array([0.4 - 0.5 * QK.TOL_PRIMAL, INF, INF])  # violated at the optimum by less than TOL_PRIMAL
    assert _kernel(P, q, A, lo, up_tiny)[0] == "solved"
    assert _kernel(P, q, A, lo, up_tiny, tol=0.1 * QK.TOL_PRIMAL)[0] == "check_failed"
    A0 = np.vstack([A, np.zeros(3)])
    assert _kernel(P, q, A0, np.append(lo, 1e-3), np.append(up, INF))[0] == "infeasible"
    daqp = DaqpSolver()
    z_nom = np.linalg.solve(P, -q)
    assert daqp.solve(P, q, A, lo, up, z_nom, 1e-6)[2] == iters


def test_with_the_active_set_solver_the_compiled_step_never_calls_the_python_solver(monkeypatch):
    """controller.solver = active_set: the QPs without a closed form are solved inside the compiled step, in
    every mode (ihocbf adds its rows in Python first); the Python solver object is never called, and the
    steps that needed the solver report its iterations and status solved."""

    def refuse(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise AssertionError("the Python solver was called")

    monkeypatch.setattr(ActiveSetSolver, "solve", refuse)
    for over in ([], ["controller.mode=ihocbf"], ["controller.mode=cbf", "vehicle.brake_max_mps2=1.5"]):
        solved = 0
        for _, _, _, _, r in _replay("lab", [*over, "controller.solver=active_set"], 6.0):
            solved += r.iterations > 0 and r.status == "solved"
        assert solved >= 20, (over, solved)


def _against_daqp(monkeypatch, scenario: str, duration_s: float) -> tuple[int, int, list[str]]:
    """The closed loop driven by controllers with solver = active_set; each step is repeated by a DAQP
    controller from the same input and memory. Returns (steps, steps that needed the solver, differences)."""
    made = sim_core.make_controller
    diffs: list[str] = []
    counts = [0, 0]

    def make(sc, world, car, plans=None):  # type: ignore[no-untyped-def]
        ctrl = made(sc, world, car, plans)
        daqp_sc = msgspec.structs.replace(sc, controller=msgspec.structs.replace(sc.controller, solver="daqp"))
        other = made(daqp_sc, world, car, None)
        seen: dict[str, np.ndarray] = {}
        solve = other.solver.solve

        def recorded(*args):  # type: ignore[no-untyped-def]
            out = solve(*args)
            seen["z"] = np.array(out[1], dtype=float)
            return out

        other.solver.solve = recorded  # type: ignore[method-assign]
        step = ctrl.step

        def both(obs, neighbours=(), dt_s=0.01):  # type: ignore[no-untyped-def]
            other.mem.hint, other.mem.delta = ctrl.mem.hint, ctrl.mem.delta
            seen.clear()
            r = step(obs, neighbours, dt_s)
            e = other.step(obs, neighbours, dt_s)
            d = [
                f"{k}: {getattr(r, k)!r} != {getattr(e, k)!r}"
                for k in ("status", "iterations", "backed_off")
                if getattr(r, k) != getattr(e, k)
            ]
            d += [] if np.array_equal(r.active, e.active) else ["active rows differ"]
            d += [
                f"{k}: {getattr(r, k)} != {getattr(e, k)}"
                for k in ("v_mps", "omega_radps", "delta_rad", "slack")
                if abs(getattr(r, k) - getattr(e, k)) > 1e-6
            ]
            if "z" in seen:  # a solver step: compare the QP's optima by their cost
                counts[1] += 1
                P = other._P
                q = other._q
                za, zd = ctrl._ctx[SK.C_Z : SK.C_Z + 3].copy(), seen["z"]
                fa, fd = float(0.5 * za @ P @ za + q @ za), float(0.5 * zd @ P @ zd + q @ zd)
                eps = 1e-9 * (1.0 + abs(fd))
                dz = za - zd
                if abs(fa - fd) > eps or math.sqrt(float(dz @ P @ dz)) > 2.0 * math.sqrt(2.0 * eps):
                    d.append(f"cost {fa!r} != {fd!r}, z {za} != {zd}")
            if d and len(diffs) < 20:
                diffs.append(f"{car.id} step {counts[0]}: " + "; ".join(d))
            counts[0] += 1
            return r

        ctrl.step = both  # type: ignore[method-assign]
        return ctrl

    monkeypatch.setattr(sim_core, "make_controller", make)
    simulate(load_scenario(scenario, ["controller.solver=active_set"]), duration_s=duration_s)
    return counts[0], counts[1], diffs


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["lab", "four_cars"])
def test_closed_loop_commands_with_the_active_set_solver_are_those_with_daqp(monkeypatch, scenario):
    """The closed loop with solver = active_set, each step also given to a DAQP controller: the same status,
    iterations (counted alike), back-off and active rows at every step, commands within 1e-6 (m/s, rad/s,
    rad: a thousandth of the servo's resolution). On the steps that needed the solver the optima have the
    same cost to eps = 1e-9 (1 + |f|), and by strong convexity (f(z) - f* >= |z - z*|_P^2 / 2 at feasible z)
    solutions within 2 sqrt(2 eps) of each other in the P-norm: the cost decides, since these QPs are flat
    along omega (W_omega << W_v) and equal costs allow omega to differ more than u1. Both methods end on the
    same active set, so they differ by the round-off of one 3x3 KKT system (about 1e-12 relative here)."""
    n, n_solver, diffs = _against_daqp(monkeypatch, scenario, 10.0)
    assert not diffs, "\n".join(diffs)
    assert n >= 1000 and n_solver >= 100, (n, n_solver)
