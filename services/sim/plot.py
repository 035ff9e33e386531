"""Figures like the thesis': track, obstacles with safety circles, trajectories; v, omega, delta over time."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: files only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle as CirclePatch  # noqa: E402

from services.sim.core import SimResult  # noqa: E402

_COLOURS = {
    "red": "tab:red",
    "blue": "tab:blue",
    "green": "tab:green",
    "yellow": "gold",
    "orange": "tab:orange",
    "purple": "tab:purple",
}


def plot_run(result: SimResult, path: str | Path) -> None:
    """Write a PNG: top-down run on the left, nominal-against-QP inputs of every car on the right."""
    sc = result.scenario
    tr = result.track
    fig = plt.figure(figsize=(15, 8), dpi=110)
    gs = fig.add_gridspec(3, 2, width_ratios=[1.35, 1.0])
    ax = fig.add_subplot(gs[:, 0])
    for edge in (tr.left, tr.right):
        closed = np.vstack([edge, edge[:1]])
        ax.plot(closed[:, 0], closed[:, 1], color="black", lw=1.5)
    centre = np.vstack([tr.xy, tr.xy[:1]])
    ax.plot(centre[:, 0], centre[:, 1], color="grey", lw=0.8, ls="--", label="reference path")
    body = sc.vehicle.body_radius_m
    margin = sc.controller.margin_m
    for i, ob in enumerate(result.obstacles):
        ax.add_patch(CirclePatch((ob.x_m, ob.y_m), ob.radius_m, color="dimgray"))
        ax.add_patch(
            CirclePatch(
                (ob.x_m, ob.y_m),
                ob.radius_m + body + margin,
                fill=False,
                ls=":",
                color="k",
                label="safety circle (body)" if i == 0 else None,
            )
        )
    summary = result.summary["cars"]
    for car in sc.cars:
        t = result.traces[car.id]
        col = _COLOURS.get(car.color, car.color)
        s = summary[car.id]
        tag = "collided" if s["collided"] else ("lap" if s["completed"] else ("trapped" if s["trapped"] else "running"))
        ax.plot(t["x"], t["y"], color=col, lw=1.6, label=f"{car.id} ({tag}, mean v {s['mean_speed_mps']:.2f} m/s)")
        if len(t["x"]):
            ax.plot(t["x"][0], t["y"][0], "o", color=col, ms=6)
            ax.add_patch(CirclePatch((t["x"][-1], t["y"][-1]), body, fill=False, color=col, lw=1.2))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    verdict = "collision" if result.summary["collided_any"] else "no collision"
    ax.set_title(f"{sc.name}: {sc.controller.mode}, {verdict}, {result.summary['sim_time_s']:.1f} s simulated")
    ax.legend(loc="upper right", fontsize=7)
    names = [("v", "v_nom", "v (m/s)"), ("omega", "omega_nom", "omega (rad/s)"), ("delta", None, "delta (rad)")]
    for row, (key, nom, label) in enumerate(names):
        a = fig.add_subplot(gs[row, 1])
        for car in sc.cars:
            t = result.traces[car.id]
            col = _COLOURS.get(car.color, car.color)
            if key == "v":
                a.plot(t["t"], t["v"], color=col, lw=1.2, label=f"{car.id} actual")
            elif key == "omega":
                a.plot(t["t"], t["omega"], color=col, lw=1.2, label=f"{car.id} QP")
            else:
                a.plot(t["t"], t["delta"], color=col, lw=1.2, label=f"{car.id} QP")
            if nom is not None:
                a.plot(t["t"], t[nom], color=col, lw=0.8, ls="--", alpha=0.7, label=f"{car.id} nominal")
            elif key == "delta" and len(t["v_nom"]):
                L = sc.vehicle.wheelbase_m
                dn = np.arctan(L * t["omega_nom"] / np.maximum(t["v_nom"], 1e-6))
                a.plot(t["t"], dn, color=col, lw=0.8, ls="--", alpha=0.7, label=f"{car.id} nominal")
        a.set_ylabel(label)
        a.grid(alpha=0.3)
        if row == 0:
            a.legend(fontsize=7, ncol=2)
    a.set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
