"""Matplotlib figures for the benchmarks (kept apart from the numerics, as python-control does)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def _figure(path: Path, ylabel: str, title: str, draw: Callable, legend_size: int = 7) -> Path:
    """One time-series PNG: `draw(ax)` plots, this labels, saves and closes."""
    fig, ax = plt.subplots(figsize=(7, 4))
    draw(ax)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=legend_size)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _per_uav(t, series):
    """A draw function plotting series[:, i] for every UAV i."""
    def draw(ax):
        for i in range(series.shape[1]):
            ax.plot(t, series[:, i], label=f"UAV{i + 1}")
    return draw


def formation_plots(out: Path, ideal, disturbed, no_pso) -> list[Path]:
    """Figures like the paper's 2-6: positions along x and y against their slots, errors, velocity error."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for axis, name in ((0, "x_north"), (1, "y_east")):
        def draw(ax, axis=axis):
            _per_uav(ideal.t_s, ideal.pos_m[:, :, axis])(ax)
            for i in range(ideal.slots_m.shape[1]):
                ax.plot(ideal.t_s, ideal.slots_m[:, i, axis], "k:", linewidth=0.8)
        paths.append(_figure(out / f"formation_{name}.png", f"{name} [m]",
                             f"Tracking along {name} (dotted: formation slots)", draw))
    for axis, name in ((0, "x"), (1, "y")):
        paths.append(_figure(out / f"formation_error_{name}_disturbed.png", f"{name} error [m]",
                             f"{name} error with disturbance 0.6 sin(t)",
                             _per_uav(disturbed.t_s, disturbed.err_xy_m[:, :, axis])))
    paths.append(_figure(out / "formation_velocity_error_disturbed.png", "velocity error [m/s]",
                         "Velocity error with disturbance", _per_uav(disturbed.t_s, disturbed.vel_err_mps)))

    def compare(ax):
        ax.semilogy(ideal.t_s, ideal.err_m.max(axis=1), label="consensus + PSO")
        ax.semilogy(no_pso.t_s, no_pso.err_m.max(axis=1), label="consensus only")
        ax.axhline(0.5, color="k", linestyle=":")

    paths.append(_figure(out / "formation_pso_vs_consensus.png", "worst slot error [m]",
                         "Worst slot error, with and without PSO", compare, legend_size=9))

    def limits(ax):
        # Eq 18 on the vehicles: speed within [5, 10] m/s (5 along the track), 5 m/s^2.
        ax.plot(ideal.t_s, ideal.speed_mps.max(axis=1), label="max speed [m/s]")
        ax.plot(ideal.t_s, ideal.along_mps.min(axis=1), label="min along-track speed [m/s]")
        ax.plot(ideal.t_s, ideal.accel_mps2.max(axis=1), label="max acceleration [m/s^2]")
        for y in (5.0, 10.0):
            ax.axhline(y, color="k", linestyle=":")

    paths.append(_figure(out / "formation_limits.png", "value", "Vehicle speed and acceleration against eq 18",
                         limits, legend_size=8))
    return paths
