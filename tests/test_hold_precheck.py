"""The check over the command hold skips a hold state's braking path when every circle and car row is beyond
the path's reach (services.controller.step_kernels._far_at_hold). Its two bounds hold on the braking paths
themselves (every vertex within D(v) + l_m of the car's centre, the sag within its bound) for random speeds,
steering angles, lags, braking limits, lookaheads and wheelbases; and on the controller's own buffers, over
closed-loop states of four_cars moved about, a hold state judged far is always one the full check passes."""

from __future__ import annotations

import math

import numpy as np

from common.config import load_scenario
from services.controller import kernels as K
from services.controller import step_kernels as SK
from services.controller.core import Neighbour, Observation
from services.sim.core import make_controller, simulate
from services.sim.world import World


def test_every_braking_path_lies_within_its_reach_and_its_sag_within_its_bound() -> None:
    rng = np.random.default_rng(5)
    pc, scratch = np.empty((K.N_SAMPLES, 2)), np.empty((K.N_SAMPLES, 2))
    prm = np.zeros(SK.N_PRM)
    tight_reach = tight_sag = 0.0
    for _ in range(4000):
        prm[SK.P_L_M] = rng.choice([0.0, 0.04, 0.25])
        prm[SK.P_B_MAX] = rng.choice([1.5, 3.0, math.inf])
        prm[SK.P_TAU_V] = rng.choice([0.0, 0.05, 0.1, 0.5])
        prm[SK.P_TAU_D] = rng.choice([0.0, 0.05, 0.2])
        prm[SK.P_L_DYN] = rng.choice([0.05, 0.1])
        v, d = float(rng.uniform(0.0, 1.5)), float(rng.uniform(-0.6, 0.6))
        sag, _ = K.braking_path(v, d, prm[SK.P_L_M], prm[SK.P_B_MAX], prm[SK.P_TAU_V], prm[SK.P_TAU_D],
                                prm[SK.P_L_DYN], False, K.GRID, pc, scratch, scratch)  # fmt: skip
        reach, sag_max = SK.path_bounds(prm, v, d)
        far = float(np.hypot(pc[:, 0], pc[:, 1]).max())  # (the car's centre is the origin of pc)
        assert far <= reach and sag <= sag_max, (v, d, prm[[SK.P_L_M, SK.P_B_MAX, SK.P_TAU_V, SK.P_TAU_D]])
        tight_reach = max(tight_reach, far / reach)
        tight_sag = max(tight_sag, sag / sag_max)
    assert tight_reach > 0.99  # the reach is the path's length on a straight path
    assert tight_sag > 0.02  # (a bound, loose: 1.25 ds (1 + l_m kappa) against the arc's sagitta, ~ds^2 kappa / 8)


def test_a_hold_state_judged_far_always_passes_the_full_check() -> None:
    sc = load_scenario("four_cars")
    res = simulate(sc, duration_s=15.0)
    world = World(sc, None)
    rng = np.random.default_rng(9)
    far_n = near_n = 0
    for i, car in enumerate(sc.cars):
        ctrl = make_controller(sc, world, car, {})
        tr = res.traces[car.id]
        others = [res.traces[c.id] for j, c in enumerate(sc.cars) if j != i]
        prm, ip = ctrl._args_fast[0], ctrl._args_fast[1]
        bv, obs, obs_r0, paths, work = (ctrl._args_fast[k] for k in (3, 4, 5, 6, 7))
        for k in range(0, len(tr["t"]) - 1, 5):
            nbs = [Neighbour(o["x"][k], o["y"][k], o["v"][k] * math.cos(o["theta"][k]),
                             o["v"][k] * math.sin(o["theta"][k]), o["delta_actual"][k], o["theta"][k])
                   for o in others]  # fmt: skip
            ctrl.mem.delta = tr["delta_actual"][k]
            r = ctrl.step(Observation(tr["x"][k], tr["y"][k], tr["theta"][k], tr["v"][k]), nbs, sc.sim.dt_s)
            if r.status != "solved":
                continue
            ctx = ctrl._ctx
            lo, n = int(ctx[SK.C_WIN_LO]), int(ctx[SK.C_WIN_N])
            left, right = bv[0, lo : lo + n], bv[1, lo : lo + n]
            h_now = work[0, : obs.shape[0] + 2 * n].copy()
            obs_r = obs_r0 + ctx[SK.C_SAG]
            static, n_nb = bool(ip[SK.I_BRAKING_STATIC]), int(ip[SK.I_N_NB])
            for _ in range(6):  # hold states about the car: moved, turned, faster or slower, steered
                x = ctx[SK.C_X] + float(rng.normal(0.0, 0.08))
                y = ctx[SK.C_Y] + float(rng.normal(0.0, 0.08))
                th = ctx[SK.C_TH] + float(rng.normal(0.0, 0.3))
                v, d = float(rng.uniform(0.0, 1.0)), float(rng.uniform(-0.4, 0.4))
                hk, t = int(rng.integers(0, 8)), float(rng.uniform(0.01, 0.2))
                if SK._far_at_hold(prm, static, n_nb, left, right, obs, obs_r, paths, ctx, x, y, v, d, hk, t):
                    far_n += 1
                    assert SK._clear_at_hold(prm, static, n_nb, left, right, obs, obs_r, paths, h_now, ctx, x, y,
                                             th, v, d, hk, t), (car.id, k, x, y, v, d)  # fmt: skip
                else:
                    near_n += 1
    assert far_n > 1000 and near_n > 1000, (far_n, near_n)
