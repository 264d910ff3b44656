"""Plots of planned trajectories (batch work, never on the hot path).

matplotlib is an optional dependency (``dmcd[plot]``): importing this module is cheap, and
matplotlib is imported only when a plot is drawn, on the non-interactive Agg canvas, so
that nothing here touches a display.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dmcd.errors import DmcdError
from dmcd.trajectory import Limits, Trajectory

DENSE_SAMPLES = 2001
TAIL_FRACTION = 0.05
"""The plot runs on after the move by this fraction of its duration, to show the hold."""

PANELS = (
    ("position", "x [m]"),
    ("velocity", "v [m/s]"),
    ("acceleration", "a [m/s²]"),
    ("jerk", "j [m/s³]"),
    ("snap", "s [m/s⁴]"),
)

MISSING = "plotting needs matplotlib: install dmcd[plot] (pip install -e '.[plot]')"


def require_matplotlib() -> None:
    """Raise a DmcdError saying what to install when matplotlib is missing."""
    try:
        import matplotlib  # noqa: F401
    except ImportError as exc:
        raise DmcdError(MISSING) from exc


def _figure() -> Any:
    """A new matplotlib Figure on an Agg canvas (no pyplot, no global state)."""
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 9.0), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def plot_end(traj: Trajectory) -> float:
    """Where the time axis ends (s): the move plus a short tail showing the hold."""
    return traj.duration * (1.0 + TAIL_FRACTION) if traj.duration > 0.0 else 1.0


def dense_times(traj: Trajectory, n: int = DENSE_SAMPLES) -> list[float]:
    """``n`` evenly spaced times up to plot_end, plus every segment boundary (s), sorted."""
    end = plot_end(traj)
    grid = [end * i / (n - 1) for i in range(n)]
    return sorted({*grid, *(seg.t0 for seg in traj.segments), traj.duration})


def snap_steps(traj: Trajectory) -> tuple[list[float], list[float]]:
    """Step-plot data (times, snap values) for ``where='post'``: exact segment boundaries."""
    times = [seg.t0 for seg in traj.segments] + [traj.duration, plot_end(traj)]
    snaps = [seg.snap for seg in traj.segments] + [0.0, 0.0]
    return times, snaps


def plot_trajectory(traj: Trajectory, limits: Limits, path: str | Path) -> None:
    """Draw x, v, a, j, s against time in five stacked panels, bounds dashed; save to ``path``."""
    t = dense_times(traj)
    columns = list(zip(*(traj.sample(ti) for ti in t), strict=True))
    fig = _figure()
    axes = fig.subplots(len(PANELS), 1, sharex=True)
    for k, (ax, (name, label)) in enumerate(zip(axes, PANELS, strict=True)):
        if name == "snap":
            ax.step(*snap_steps(traj), where="post", color="C4")
        else:
            ax.plot(t, columns[k], color=f"C{k}")
        if k > 0:
            bound = limits.as_tuple()[k - 1]
            for sign in (1.0, -1.0):
                ax.axhline(sign * bound, color="0.4", linestyle="--", linewidth=0.8)
        ax.axvline(traj.duration, color="0.6", linestyle=":", linewidth=0.8)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].axhline(traj.end[0], color="0.4", linestyle="--", linewidth=0.8)
    axes[-1].set_xlabel("t [s]")
    x0, x1 = traj.start[0], traj.end[0]
    fig.suptitle(
        f"{traj.profile} move {x0:g} m → {x1:g} m: t_f = {traj.duration:.4f} s, "
        f"{len(traj.segments)} segments"
    )
    fig.savefig(path, dpi=120)


def plot_simulation(result: Any, path: str | Path) -> None:
    """Position, velocity, acceleration against their references and both motor torques.

    The position panel shows the true cart position and the measured one as errors to the
    target (µm), since at micrometre accuracy the curves would otherwise coincide. The
    true velocity and acceleration (the latter differenced from the plant's velocity over
    10 ms) are drawn over the observer's estimates, which carry the encoder quantisation.
    """
    import numpy as np

    cols = {name: i for i, name in enumerate(result.columns)}
    data = np.asarray(result.rows, dtype=float)
    t = data[:, cols["t"]]
    period = float(t[1] - t[0]) if len(t) > 1 else 1e-3
    fig = _figure()
    axes = fig.subplots(5, 1, sharex=True, height_ratios=(1.0, 1.0, 1.0, 1.0, 1.3))
    x1 = result.x1_m
    ax = axes[0]
    ax.plot(t, data[:, cols["x_ref"]], color="k", linestyle="--", linewidth=1.0, label="x_ref")
    ax.plot(t, data[:, cols["x_true"]], color="C0", label="x (true)")
    ax.set_ylabel("x [m]")
    ax.legend(loc="lower right", fontsize=8)
    ax = axes[1]
    um = 1e6
    ax.plot(t, (data[:, cols["x_true"]] - x1) * um, color="C0", label="true − target")
    ax.plot(t, (data[:, cols["x"]] - x1) * um, color="C1", alpha=0.7, label="measured − target")
    ax.set_ylim(-50.0, 50.0)
    ax.set_ylabel("x − x₁ [µm]")
    ax.legend(loc="upper right", fontsize=8)
    v_true = data[:, cols["v_true"]]
    window = max(1, round(0.01 / period))
    a_true = np.convolve(np.gradient(v_true, period), np.ones(window) / window, mode="same")
    for ax, est, ref, truth, label in (
        (axes[2], "v", "v_ref", v_true, "v [m/s]"),
        (axes[3], "a", "a_ref", a_true, "a [m/s²]"),
    ):
        ax.plot(t, data[:, cols[est]], color="C2", linewidth=0.5, alpha=0.35, label="observer")
        ax.plot(t, truth, color="C0", linewidth=1.0, label="true")
        ax.plot(t, data[:, cols[ref]], color="k", linestyle="--", linewidth=1.0, label=ref)
        span = max(float(np.max(np.abs(data[:, cols[ref]]))), float(np.percentile(abs(truth), 99)))
        ax.set_ylim(-1.5 * span - 1e-9, 1.5 * span + 1e-9)
        ax.set_ylabel(label)
        ax.legend(loc="upper right", fontsize=8)
    ax = axes[4]
    ax.plot(t, data[:, cols["tau_a"]], color="C3", linewidth=0.8, label="τ_a")
    ax.plot(t, data[:, cols["tau_b"]], color="C2", linewidth=0.8, label="τ_b")
    ax.plot(t, data[:, cols["u"]], color="k", linewidth=0.8, label="u = τ_a + τ_b")
    ax.set_ylabel("torque [N·m]")
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper right", fontsize=8)
    for ax in axes:
        ax.axvline(result.trajectory.duration, color="0.6", linestyle=":", linewidth=0.8)
        ax.grid(True, alpha=0.3)
    m = result.metrics
    settle = m["settle_time"]
    fig.suptitle(
        f"{result.x0_m:g} → {x1:g} m: final error {m['final_error'] * um:+.2f} µm, "
        + ("never settled" if settle is None else f"settled {settle:.3f} s after the move")
    )
    fig.savefig(path, dpi=120)
