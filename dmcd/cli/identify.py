"""``dmcd identify``: a test motion on the cart, and the plant values it finds.

Prints a YAML fragment (``plant`` values and suggested controller values) or ``--json``,
progress lines per phase on stderr, and with ``--plot`` a figure of the phases and fits.
docs/identify.md says what each phase measures and how.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

from dmcd import plotting
from dmcd.cli.common import (
    EXIT_OK,
    NEGATIVE_NUMBER,
    PLOT_SUFFIXES,
    add_config_options,
    check_output,
    finite_float,
    load_config,
)
from dmcd.errors import ConfigError

YAML_SUFFIXES = (".yaml", ".yml")


def add_identify_parser(commands: Any) -> None:
    """Register ``dmcd identify``."""
    p = commands.add_parser(
        "identify",
        help="run a test motion on the cart and estimate its plant values",
        description=(
            "Run a test motion on the cart (the simulated one by default: drives.bus "
            "virtual, in lockstep; the real one over its bus with its configuration, paced "
            "by the clock) and estimate each motor's backlash, the contact stiffness, static "
            "and Coulomb friction, viscous friction, the moving mass and the rotors' inertia. "
            "Prints a YAML fragment of plant values and suggested gains. The motion stays "
            "within identify.travel_m centred on the start."
        ),
    )
    p._negative_number_matcher = NEGATIVE_NUMBER
    add_config_options(p, "plant.substeps=64")
    p.add_argument(
        "--position", type=finite_float, metavar="X",
        help="the cart's position now in m (homes it, as set_position does); needed when "
        "daemon.homed_at_start is false (a real cart)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON object of figures")
    p.add_argument(
        "--output", type=Path, metavar="FILE.yaml", help="also write the YAML fragment here"
    )
    p.add_argument("--plot", type=Path, metavar="FILE.png", help="plot the phases and the fits")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(handler=run_identify, command_parser=p)


def run_identify(args: argparse.Namespace) -> int:
    from dmcd.identify import fragment_yaml
    from dmcd.runtime.identify import as_dict, identify

    check_output("--plot", args.plot, PLOT_SUFFIXES)
    check_output("--output", args.output, YAML_SUFFIXES)
    if args.plot is not None:
        plotting.require_matplotlib()
    config = load_config(args.config, args.overrides)

    def progress(line: str) -> None:
        print(f"identify: {line}", file=sys.stderr, flush=True)

    where = (
        "the simulated cart (simulated EPOS3 on a virtual CAN bus, lockstep)"
        if config.drives.bus == "virtual"
        else "the simulated cart (the plant in memory)"
        if config.drives.bus == "direct"
        else f"drives.bus {config.drives.bus} {config.drives.channel} (real time)"
    )
    if not args.quiet:
        progress(f"on {where}, within ±{0.5 * config.identify.travel_m:g} m of the start")
    from dmcd import logs

    logs.configure(logging.WARNING)  # the bus's warnings to stderr: stdout is the result
    try:
        result = identify(config, args.position, None if args.quiet else progress)
    finally:
        logs.flush(2.0)
    doc = as_dict(result, config)
    text = fragment_yaml(result.estimates, config, header(doc, where))
    if args.output is not None:
        try:
            args.output.write_text(text, encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"--output {str(args.output)!r}: {exc.strerror or exc}") from exc
    if args.plot is not None:
        try:
            plot_identification(result, args.plot)
        except OSError as exc:
            raise ConfigError(f"--plot {str(args.plot)!r}: {exc.strerror or exc}") from exc
    if args.json:
        print(json.dumps(clean(doc), allow_nan=False))
    else:
        sys.stdout.write(text)
    return EXIT_OK


def clean(value: Any) -> Any:
    """JSON-safe: a non-finite float becomes null, recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [clean(v) for v in value]
    return value


def header(doc: dict[str, Any], where: str) -> list[str]:
    """The fragment's comment lines: where it comes from, and against the simulated
    plant's own values when there is one."""
    lines = [
        "dmcd identify: plant values and suggested controller values from a test motion",
        f"on {where}, from {doc['start_m']:.6f} m, {doc['simulated_s']:.3f} s",
    ]
    truth = doc.get("plant")
    if truth is not None:
        est, err = doc["estimates"], doc["relative_errors"]
        lines.append("against the simulated plant's values (estimate / true, error):")
        for key, true_key in (
            ("gap_a_m", "backlash_m"), ("gap_b_m", "backlash_m"),
            ("contact_stiffness_n_per_m", "contact_stiffness_n_per_m"),
            ("static_n", "static_n"), ("coulomb_n", "coulomb_n"),
            ("viscous_ns_per_m", "viscous_ns_per_m"), ("moving_mass_kg", "moving_mass_kg"),
            ("mass_kg", "mass_kg"), ("rotor_inertia_kgm2", "rotor_inertia_kgm2"),
        ):  # fmt: skip
            value = est[key]
            if value is None or key not in err:
                lines.append(f"  {key}: not measured / {truth[true_key]:.6g}")
                continue
            lines.append(
                f"  {key}: {value:.6g} / {truth[true_key]:.6g} ({100.0 * err[key]:+.2f} %)"
            )
    lines.append("")
    return lines


def plot_identification(result: Any, path: Path) -> None:
    """Positions, torques and the two fits (preload width over force, friction over
    speed), the phases shaded (matplotlib on an Agg canvas, no pyplot)."""
    plotting.require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rec, fits = result.record, result.fits
    fig = Figure(figsize=(9.0, 10.0), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(4, 2)
    ax_x = fig.add_subplot(grid[0, :])
    ax_r = fig.add_subplot(grid[1, :], sharex=ax_x)
    ax_t = fig.add_subplot(grid[2, :], sharex=ax_x)
    ax_p = fig.add_subplot(grid[3, 0])
    ax_f = fig.add_subplot(grid[3, 1])
    t = rec.t_s
    x0 = result.x0_m
    ax_x.plot(t, [(a - x0) * 1e3 for a in rec.ya_m], lw=0.8, label="motor a")
    ax_x.plot(t, [(b - x0) * 1e3 for b in rec.yb_m], lw=0.8, label="motor b")
    ax_x.set_ylabel("motor − start [mm]")
    ax_x.legend(loc="upper left", fontsize=8)
    ax_r.plot(t, [(a - b) * 1e6 for a, b in zip(rec.ya_m, rec.yb_m, strict=True)], lw=0.8,
              color="C2")  # fmt: skip
    ax_r.set_ylabel("y_a − y_b [µm]")
    n = len(rec.tau_a_nm)
    ax_t.plot(t[:n], rec.tau_a_nm, lw=0.8, label="τ_a")
    ax_t.plot(t[:n], rec.tau_b_nm, lw=0.8, label="τ_b")
    ax_t.set_ylabel("torque [N·m]")
    ax_t.set_xlabel("t [s]")
    ax_t.legend(loc="upper left", fontsize=8)
    for i, (name, t0, t1) in enumerate(result.phase_spans):
        for ax in (ax_x, ax_r, ax_t):
            ax.axvspan(t0, t1, color=f"C{i}", alpha=0.08, lw=0)
        ax_x.text(0.5 * (t0 + t1), 1.0, name, transform=ax_x.get_xaxis_transform(),
                  ha="center", va="bottom", fontsize=8)  # fmt: skip
    for t_b, f_b in fits.breakaway:
        ax_t.axvline(t_b, color="k", lw=0.5, ls=":")
        ax_t.annotate(f"{f_b:+.2f} N", (t_b, 0.0), fontsize=7)
    if fits.preload:
        a, b = fits.preload_line
        forces = [f for f, _ in fits.preload]
        ax_p.plot(forces, [w * 1e6 for _, w in fits.preload], "o", ms=4)
        ax_p.plot([0.0, max(forces)], [a * 1e6, (a + b * max(forces)) * 1e6], lw=0.8)
        ax_p.set_xlabel("opposed preload per motor [N]")
        ax_p.set_ylabel("width of y_a − y_b [µm]")
        ax_p.set_title(f"gaps a + b {a * 1e6:.1f} µm (at 0 N), k = 4/slope", fontsize=9)
    if fits.cruise:
        fc, b = fits.friction_line
        speeds = [abs(v) for v, _ in fits.cruise]
        ax_f.plot([v * 1e3 for v, _ in fits.cruise], [f for _, f in fits.cruise], "o", ms=4)
        top = max(speeds)
        for s in (1.0, -1.0):
            ax_f.plot([s * 0.0, s * top * 1e3], [s * fc, s * (fc + b * top)], lw=0.8, color="C1")
        ax_f.set_xlabel("cruise speed [mm/s]")
        ax_f.set_ylabel("mean force [N]")
        ax_f.set_title(f"Coulomb {fc:.3g} N + viscous {b:.3g} N·s/m", fontsize=9)
    fig.savefig(path, dpi=110)
