"""Lie derivatives of every barrier and of the CLF against finite differences along the true dynamics."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from services.controller import barriers as B

coord = st.floats(-3.0, 3.0)
angle = st.floats(-math.pi, math.pi)
speed = st.floats(0.0, 1.0)
rate = st.floats(-4.0, 4.0)


def _unicycle(x: float, y: float, th: float, v: float, w: float, t: float) -> tuple[float, float, float]:
    """Exact unicycle flow for constant (v, omega) over time t (t may be negative), in the cancellation-free
    form: displacement v t sinc(w t / 2) along the mean heading theta + w t / 2."""
    half = w * t / 2
    sinc = math.sin(half) / half if abs(half) > 1e-12 else 1.0
    return x + v * t * sinc * math.cos(th + half), y + v * t * sinc * math.sin(th + half), th + w * t


@settings(max_examples=300, deadline=None)
@given(
    coord,
    coord,
    angle,
    st.floats(0.0, 0.3),
    coord,
    coord,
    st.floats(0.0, 0.5),
    speed,
    rate,
    st.floats(-1, 1),
    st.floats(-1, 1),
)
def test_point_barrier_derivative_matches_finite_difference(x, y, th, l, ox, oy, r, v, w, ovx, ovy):
    rows = B.point_barriers(
        x, y, th, l, np.array([ox]), np.array([oy]), np.array([r]), np.array([ovx]), np.array([ovy])
    )

    def h_at(t: float) -> float:
        xt, yt, tht = _unicycle(x, y, th, v, w, t)
        return float(
            B.point_barriers(xt, yt, tht, l, np.array([ox + ovx * t]), np.array([oy + ovy * t]), np.array([r])).h[0]
        )

    eps = 1e-6
    fd = (h_at(eps) - h_at(-eps)) / (2 * eps)
    analytic = rows.a_v[0] * v + rows.a_w[0] * w + rows.drift[0]
    assert abs(fd - analytic) <= 1e-5 * (1 + abs(analytic))
    assert rows.h[0] == h_at(0.0)


@settings(max_examples=200, deadline=None)
@given(
    coord,
    coord,
    angle,
    speed,
    coord,
    coord,
    st.floats(0.0, 0.5),
    st.floats(-3, 3),
    rate,
    st.floats(0.1, 5),
    st.floats(0.1, 5),
)
def test_ihocbf_psi2_matches_finite_difference(x, y, th, v, ox, oy, r, a, w, a1, a2):
    """psi_2 = h'' + (a1 + a2) h' + a1 a2 h along x' = v cos, y' = v sin, theta' = omega, v' = a (eq. 4.3)."""

    def h_at(t: float) -> float:
        # RK4 on the augmented state (x, y, theta, v): v varies, so no closed form.
        n = 20
        dt = t / n
        s = np.array([x, y, th, v])

        def f(z: np.ndarray) -> np.ndarray:
            return np.array([z[3] * math.cos(z[2]), z[3] * math.sin(z[2]), w, a])

        for _ in range(n):
            k1 = f(s)
            k2 = f(s + dt / 2 * k1)
            k3 = f(s + dt / 2 * k2)
            k4 = f(s + dt * k3)
            s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return (s[0] - ox) ** 2 + (s[1] - oy) ** 2 - r * r

    tau = 1e-3
    h0, hp, hm = h_at(0.0), h_at(tau), h_at(-tau)
    hdot = (hp - hm) / (2 * tau)
    hddot = (hp - 2 * h0 + hm) / tau**2
    psi2_fd = hddot + (a1 + a2) * hdot + a1 * a2 * h0
    rows = B.ihocbf_rows(x, y, th, v, np.array([ox]), np.array([oy]), np.array([r]), a1, a2)
    psi2 = rows.a_a[0] * a + rows.a_w[0] * w + rows.rest[0]
    # Central differences at tau = 1e-3 carry O(tau^2) truncation error; a wrong term would be O(1).
    assert abs(rows.h_dot[0] - hdot) <= 1e-4 * (1 + abs(hdot))
    assert abs(psi2 - psi2_fd) <= 1e-3 * (1 + abs(psi2))


@settings(max_examples=300, deadline=None)
@given(
    st.floats(-1, 1),
    st.floats(-1, 1),
    st.floats(-1.0, 1.0),
    st.floats(0.0, 0.2),
    speed,
    rate,
    st.floats(0.05, 1.0),
    st.floats(-3.0, 3.0),
    st.floats(0.1, 10),
    st.floats(0.1, 100),
    st.floats(0.1, 10),
)
def test_clf_derivative_matches_finite_difference(x, y, e_th0, l, v, w, v_ref, kappa, qx, qy, qth):
    """V' = G [v, omega]^T + c (thesis sec. 4.3) for a reference point moving along a circle of curvature
    kappa at speed v_ref (omega_ref = v_ref * kappa), and the car moving as a unicycle."""
    th_r0 = 0.3
    th = th_r0 + e_th0
    omega_ref = v_ref * kappa

    def ref_at(t: float) -> tuple[float, float, float]:
        return _unicycle(0.0, 0.0, th_r0, v_ref, omega_ref, t)

    def V_at(t: float) -> float:
        xt, yt, tht = _unicycle(x, y, th, v, w, t)
        xr, yr, thr = ref_at(t)
        e = B.tracking_errors(xt, yt, tht, l, xr, yr, thr)
        return 0.5 * (qx * e.e_x**2 + qy * e.e_y**2 + qth * e.e_theta**2)

    eps = 1e-6
    fd = (V_at(eps) - V_at(-eps)) / (2 * eps)
    err = B.tracking_errors(x, y, th, l, 0.0, 0.0, th_r0)
    row = B.clf_row(err, l, v_ref, omega_ref, qx, qy, qth, eps=1.0)
    analytic = row.g_v * v + row.g_w * w + row.c
    assert abs(fd - analytic) <= 1e-5 * (1 + abs(analytic))
    assert abs(row.V - V_at(0.0)) < 1e-12
    assert row.bound == -row.c - 1.0 * row.V


def test_class_k_is_odd_monotone_and_matches_formula():
    h = np.linspace(-2, 2, 401)
    for p, q in ((3.0, 1.0), (5.5, 0.7), (0.2, 2.3)):
        a = B.class_k(h, p, q)
        assert np.allclose(a, p * np.sign(h) * np.abs(h) ** q)
        assert np.all(np.diff(a) >= 0)  # non-decreasing
        assert np.allclose(a, -B.class_k(-h, p, q))  # defined, and odd, for h < 0
        assert B.class_k(0.0, p, q) == 0.0
