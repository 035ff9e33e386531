"""The QP: rows hold at every solved step, the optimum matches an independent solver, failures stop."""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest

from common.config import load_scenario
from common.geometry import Circle, build_track, place_obstacles
from services.controller import barriers as B
from services.controller.core import KIND_OBSTACLE, Neighbour, Observation, SafetyController
from services.sim.core import simulate


@pytest.mark.parametrize(
    ("scenario", "over"),
    [
        ("lab", []),
        ("lab", ["controller.mode=lookahead"]),
        ("lab", ["controller.mode=ihocbf"]),
        ("four_cars", []),
        ("follow", ["controller.car_barrier=static"]),
    ],
)
def test_every_barrier_row_holds_at_every_solved_step(scenario, over):
    """Replay a closed-loop run through a fresh controller: at each solved step h' + alpha(h) >= -1e-6 on
    every row, and, recomputed independently from the barrier formula, on every obstacle row."""
    sc = load_scenario(scenario, over)
    res = simulate(sc, duration_s=8.0)
    track = build_track(sc.track)
    obstacles = place_obstacles(track, sc.obstacles)
    n = len(sc.cars)
    ctrl = SafetyController(track, sc.cars[0], sc.vehicle, sc.controller, obstacles, max_neighbours=n - 1)
    tr = res.traces[sc.cars[0].id]
    others = [res.traces[c.id] for c in sc.cars[1:]]
    solved = 0
    c = sc.controller
    for k in range(len(tr["t"])):
        nbs = [
            Neighbour(o["x"][k], o["y"][k], o["v"][k] * math.cos(o["theta"][k]), o["v"][k] * math.sin(o["theta"][k]))
            for o in others
            if k < len(o["t"])
        ]
        obs = Observation(tr["x"][k], tr["y"][k], tr["theta"][k], tr["v"][k])
        r = ctrl.step(obs, nbs, sc.sim.dt_s)
        if r.status != "solved":
            continue
        solved += 1
        assert np.all(r.cbf_margin >= -1e-6), (k, r.cbf_margin.min())
        if c.mode != "ihocbf" and obstacles:
            l = ctrl.l_m
            ox = np.array([o.x_m for o in obstacles])
            oy = np.array([o.y_m for o in obstacles])
            rr = np.array([o.radius_m for o in obstacles]) + sc.vehicle.body_radius_m + c.margin_m + l
            rows = B.point_barriers(obs.x_m, obs.y_m, obs.theta_rad, l, ox, oy, rr)
            hdot = rows.a_v * r.v_mps + rows.a_w * r.omega_radps
            near = np.sqrt(np.maximum(rows.h + rr**2, 0)) < rr + c.sensing_radius_m
            assert np.all((hdot + B.class_k(rows.h, c.alpha_p, c.alpha_q))[near] >= -1e-6)
            assert np.allclose(r.h[r.kinds == KIND_OBSTACLE], rows.h)
    assert solved > 0.95 * len(tr["t"])


def test_optimum_matches_an_independent_solver():
    """On steps where constraints are active, OSQP + polish agrees with Clarabel (via cvxpy) to 1e-6."""
    sc = load_scenario("lab")
    res = simulate(sc, duration_s=12.0)
    track = build_track(sc.track)
    ctrl = SafetyController(track, sc.cars[0], sc.vehicle, sc.controller, place_obstacles(track, sc.obstacles))
    tr = res.traces["car1"]
    compared = 0
    for k in range(0, len(tr["t"]), 7):
        r = ctrl.step(Observation(tr["x"][k], tr["y"][k], tr["theta"][k], tr["v"][k]), [], sc.sim.dt_s)
        if r.iterations == 0 or r.status != "solved":
            continue
        P, q, A, lo, up = ctrl.qp_data()
        z = cp.Variable(3)
        cons = []
        fin_lo, fin_up = lo > -1e29, up < 1e29
        cons.append(A[fin_lo] @ z >= lo[fin_lo])
        cons.append(A[fin_up] @ z <= up[fin_up])
        prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, P) + q @ z), cons)
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        assert prob.status == "optimal"
        mine = np.array([r.v_mps, r.omega_radps, r.slack])
        assert np.allclose(mine, z.value, atol=1e-6), (k, mine, z.value)
        compared += 1
    assert compared >= 20


def test_unconstrained_step_returns_the_nominal_input_without_solving():
    sc = load_scenario("lab", ["controller.mode=lookahead"])
    track = build_track(sc.track)
    ctrl = SafetyController(track, sc.cars[0], sc.vehicle, sc.controller, [])
    x, y, th = track.station(0.3)
    r = ctrl.step(Observation(x, y, th, 0.4), [], 0.01)
    assert r.status == "solved" and r.iterations == 0
    assert r.v_mps == r.v_nom_mps == 0.4
    assert r.omega_radps == r.omega_nom_radps


def test_infeasible_qp_returns_the_stop_fallback():
    """Inside an obstacle's safety circle and driving at it: no admissible input (v >= 0) makes h' +
    alpha(h) >= 0, so the step must return v = omega = 0 with status 'infeasible' and not raise."""
    sc = load_scenario("lab", ["controller.mode=cbf"])
    track = build_track(sc.track)
    x, y, th = track.station(1.0)
    ob = Circle(x + 0.08 * math.cos(th), y + 0.08 * math.sin(th), 0.035)  # closer than r_safe = 0.095
    ctrl = SafetyController(track, sc.cars[0], sc.vehicle, sc.controller, [ob])
    r = ctrl.step(Observation(x, y, th, 0.4), [], 0.01)
    assert r.status == "infeasible"
    assert r.v_mps == 0.0 and r.omega_radps == 0.0 and r.delta_rad == 0.0
    assert r.stopped
    assert ctrl.mem.infeasible == 1


def test_relative_velocity_term_relaxes_the_row_for_a_receding_car():
    """Thesis sec. 6.2: a neighbour moving away makes the car row less restrictive than the static one."""
    sc = load_scenario("follow")
    track = build_track(sc.track)
    x, y, th = track.station(0.5)
    ahead = Neighbour(x + 0.2 * math.cos(th), y + 0.2 * math.sin(th), 0.3 * math.cos(th), 0.3 * math.sin(th))
    v = {}
    for mode in ("static", "relative_velocity"):
        over = load_scenario("follow", [f"controller.car_barrier={mode}", "controller.mode=lookahead"])
        ctrl = SafetyController(track, over.cars[1], over.vehicle, over.controller, [], max_neighbours=1)
        v[mode] = ctrl.step(Observation(x, y, th, 0.45), [ahead], 0.01).v_mps
    assert v["relative_velocity"] > v["static"] + 0.05
