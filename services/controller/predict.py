"""Delay compensation: where will the car be when the next command takes effect? (pure)

A state measured at ``t_acquired`` reaches the controller late (camera, processing, transport), and the
command computed from it takes effect ``cmd_latency`` after it is sent. The thesis fed the controller
62 ms-old states. Here the pose is integrated forward from ``t_acquired`` to ``now + cmd_latency`` with the
commands this controller has already sent (each taking effect ``cmd_latency`` after it was sent), which
is what the car is actually executing meanwhile; neighbours move at their measured velocity.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from common.models import unicycle_step


@dataclass(frozen=True)
class SentCommand:
    """A command as the car will execute it: from ``t_effective_ns`` on, (v, omega)."""

    t_effective_ns: int
    v_mps: float
    omega_radps: float


def predict_pose(
    x_m: float,
    y_m: float,
    theta_rad: float,
    v_mps: float,
    omega_radps: float,
    t_from_ns: int,
    t_to_ns: int,
    sent: Sequence[SentCommand],
) -> tuple[float, float, float, float]:
    """Integrate the unicycle from ``t_from_ns`` to ``t_to_ns`` (exact arcs per piece), starting with the
    measured (v, omega) and switching to each sent command at its effective time. ``sent`` is ordered by
    time. Returns (x, y, theta, v) at ``t_to_ns``; a non-positive horizon returns the input."""
    if t_to_ns <= t_from_ns:
        return x_m, y_m, theta_rad, v_mps
    v, w = v_mps, omega_radps
    # The command in force at t_from: the last one effective before it (if any).
    for c in sent:
        if c.t_effective_ns <= t_from_ns:
            v, w = c.v_mps, c.omega_radps
    t = t_from_ns
    x, y, th = x_m, y_m, theta_rad
    for c in sent:
        if c.t_effective_ns <= t_from_ns:
            continue
        if c.t_effective_ns >= t_to_ns:
            break
        x, y, th = unicycle_step(x, y, th, v, w, (c.t_effective_ns - t) / 1e9)
        t = c.t_effective_ns
        v, w = c.v_mps, c.omega_radps
    x, y, th = unicycle_step(x, y, th, v, w, (t_to_ns - t) / 1e9)
    return x, y, th, v


def predict_neighbour(x_m: float, y_m: float, vx_mps: float, vy_mps: float, dt_s: float) -> tuple[float, float]:
    """Constant-velocity prediction of another car's position."""
    return x_m + vx_mps * dt_s, y_m + vy_mps * dt_s
