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
