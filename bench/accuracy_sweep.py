"""Micrometre accuracy over seeded moves (issue 15), and the gain schedule's forms.

Moves: ``dmcd.runtime.scenarios.accuracy_moves`` (seeded: start anywhere in the travel,
0.1 mm to 0.2 m log-uniform, both directions), each over CAN in lockstep at 16 and 64
plant substeps. Per move: the true final error, the standstill rms and max (last 0.5 s),
the settle time (3 µm), ∫τ², and what the controller believed at the end (the mean of
the last ``controller.hold.period_cycles`` cart positions it formed, x − F/2k, less the
true position). ``--compare`` also runs each move with a constant preload and without
the split: ∫τ² against the constant preload's, and how much further off no split ends.

``--schedule``: the gain schedule's forms on the Figure 3 move and on a fast move, at 16
and 64 substeps: settling, final error, standstill rms and peak-to-peak, the torque's
chatter at standstill (rms of the cycle-to-cycle change of u over the last 0.5 s) and
∫τ² over the last 0.5 s.

Deterministic: one run is the figure. Two processes at most.

    python bench/accuracy_sweep.py [--moves 24] [--seed 15] [--substeps 16 64]
        [--compare] [--set KEY=VALUE ...]
    python bench/accuracy_sweep.py --schedule
"""

from __future__ import annotations

import argparse
import itertools
import math
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout too

from dmcd.config import apply_overrides
from dmcd.runtime.scenarios import FAST, FIG3, SEED_SCHEDULE, accuracy_moves
from dmcd.runtime.simulate import SimulationResult, simulate
from dmcd.schema import Config

UM = 1e6

Job = tuple[float, float, int, tuple[str, ...], bool]

OFF = "controller.schedule.enabled=false"


def _vel(scale: float, near_m: float) -> tuple[str, ...]:
    """The velocity P gain ×``scale`` within ``near_m`` (position gain, integrator kept)."""
    return (
        f"controller.schedule.near_position_m={near_m:g}",
        "controller.schedule.near_pos_scale=1",
        f"controller.schedule.near_vel_scale={scale:g}",
        "controller.schedule.drop_velocity_error=false",
    )


SCHEDULES: dict[str, tuple[str, ...]] = {
    "vel P ×0.1, 0.3 µm (default)": (),
    "none": (OFF,),
    "none, no hold": (OFF, "controller.hold.enabled=false"),
    "seed ×1/100, 2 mm": SEED_SCHEDULE,
    "seed ×1/100, no hold": (*SEED_SCHEDULE, "controller.hold.enabled=false"),
    "×0.3 both, 2 mm": (
        "controller.schedule.near_position_m=2e-3",
        "controller.schedule.near_pos_scale=0.3",
        "controller.schedule.near_vel_scale=0.3",
        "controller.schedule.drop_velocity_error=true",
    ),
    "vel P ×0.1, 2 mm": _vel(0.1, 2e-3),
    "vel P ×0.3, 2 mm": _vel(0.3, 2e-3),
    "vel P ×0.3, 5 µm": _vel(0.3, 5e-6),
    "vel P ×0.1, 2 µm": _vel(0.1, 2e-6),
    "vel P ×0.1, 0.5 µm": _vel(0.1, 5e-7),
    "vel P ×0.3, 0.3 µm": _vel(0.3, 3e-7),
    "vel P ×0.1, 0.3 µm, no hold": ("controller.hold.enabled=false",),
}
"""The schedule's forms ``--schedule`` compares (overrides on the defaults)."""


def belief_error(result: SimulationResult, config: Config) -> float:
    """The controller's cart position over the hold's last window, less the truth (m)."""
    col = {name: i for i, name in enumerate(result.columns)}
    window = result.rows[-config.controller.hold.period_cycles :]
    c = config.controller.compliance_m_per_n * config.drives.mechanics().force_per_torque
    ix, iu, it = col["x"], col["u"], col["x_true"]
    return sum(r[ix] - c * r[iu] - r[it] for r in window) / len(window)


def chatter(result: SimulationResult, window_s: float = 0.5) -> float:
    """The rms of the cycle-to-cycle change of the total torque u over the last window (N·m)."""
    col = {name: i for i, name in enumerate(result.columns)}
    it, iu = col["t"], col["u"]
    t_last = result.rows[-1][it]
    tail = [r[iu] for r in result.rows if r[it] > t_last - window_s + 1e-12]
    du = [b - a for a, b in itertools.pairwise(tail)]
    return math.sqrt(sum(d * d for d in du) / len(du))


def run(job: Job) -> tuple[Job, dict[str, Any], dict[str, Any] | None, dict[str, Any] | None]:
    x0, x1, substeps, sets, compare = job
    base = [f"plant.substeps={substeps}", "drives.bus=virtual", *sets]
    config = apply_overrides(Config(), base)
    result = simulate(config, x1, x0)
    m = result.metrics
    m["belief_error"] = belief_error(result, config)
    m["chatter"] = chatter(result)
    if not compare:
        return job, m, None, None
    const = simulate(apply_overrides(Config(), [*base, "split.form=constant"]), x1, x0).metrics
    bare = simulate(apply_overrides(Config(), [*base, "split.eps_bw=0"]), x1, x0).metrics
    return job, m, const, bare


def sweep(args: argparse.Namespace) -> None:
    moves = accuracy_moves(args.moves, args.seed)
    jobs = [(x0, x1, s, tuple(args.set), args.compare) for s in args.substeps for x0, x1 in moves]
    head = (
        "| substeps | x0 [m] | x1 − x0 [mm] | final µm | rms µm | max µm | settle s "
        "| ∫τ² N²m²s | belief − true µm | Δu rms mN·m |"
    )
    if args.compare:
        head += " ∫τ² / constant | no split / split |"
    print(head)
    print("|" + "---:|" * (head.count("|") - 1))
    worst: dict[int, list[float]] = {s: [] for s in args.substeps}
    finals: dict[int, list[float]] = {s: [] for s in args.substeps}
    rmss: dict[int, list[float]] = {s: [] for s in args.substeps}
    chatters: dict[int, list[float]] = {s: [] for s in args.substeps}
    ratios: list[float] = []
    energies: list[float] = []
    with ProcessPoolExecutor(2) as pool:
        for (x0, x1, s, _, _), m, const, bare in pool.map(run, jobs):
            settle = m["settle_time"]
            line = (
                f"| {s} | {x0:+.6f} | {(x1 - x0) * 1e3:+.4f} | {m['final_error'] * UM:+.2f} "
                f"| {m['rms_error_standstill'] * UM:.2f} | {m['max_error_standstill'] * UM:.2f} "
                f"| {'never' if settle is None else f'{settle:.3f}'} | {m['energy']:.5f} "
                f"| {m['belief_error'] * UM:+.2f} | {m['chatter'] * 1e3:.3f} |"
            )
            if const is not None and bare is not None:
                ratio = abs(bare["final_error"]) / max(abs(m["final_error"]), 1e-9)
                ratios.append(ratio)
                energies.append(m["energy"] / const["energy"])
                line += f" {energies[-1]:.2f} | {ratio:.0f} |"
            print(line, flush=True)
            worst[s].append(max(abs(m["final_error"]), m["rms_error_standstill"]))
            finals[s].append(abs(m["final_error"]))
            rmss[s].append(m["rms_error_standstill"])
            chatters[s].append(m["chatter"])
    for s, errors in worst.items():
        within = sum(e <= 1e-6 for e in errors)
        print(
            f"\n{s} substeps: worst {max(errors) * UM:.2f} µm, median "
            f"{statistics.median(errors) * UM:.2f} µm (max of |final|, rms), "
            f"{within}/{len(errors)} within 1 µm; |final| worst {max(finals[s]) * UM:.2f}, "
            f"median {statistics.median(finals[s]) * UM:.2f} µm; rms worst "
            f"{max(rmss[s]) * UM:.2f}, median {statistics.median(rmss[s]) * UM:.2f} µm; "
            f"torque chatter Δu rms median {statistics.median(chatters[s]) * 1e3:.3f} mN·m"
        )
    if energies:
        print(f"∫τ² / constant preload: max {max(energies):.3f}, median "
              f"{statistics.median(energies):.2f}")  # fmt: skip
    if ratios:
        print(f"no split / split final error: min {min(ratios):.0f}×, median "
              f"{statistics.median(ratios):.0f}×")  # fmt: skip


def schedule_case(job: tuple[str, str, int]) -> tuple[tuple[str, str, int], dict[str, float]]:
    form, move, substeps = job
    x0, x1 = FIG3
    sets = [f"plant.substeps={substeps}", *SCHEDULES[form]]
    if move == "fast":
        sets = [*FAST, *sets]
    config = apply_overrides(Config(), sets)
    result = simulate(config, x1, x0)
    m = result.metrics
    col = {name: i for i, name in enumerate(result.columns)}
    t_last = result.rows[-1][col["t"]]
    tail = [r for r in result.rows if r[col["t"]] > t_last - 0.5 + 1e-12]
    xs = [r[col["x_true"]] for r in tail]
    out = {
        "settle": math.nan if m["settle_time"] is None else m["settle_time"],
        "final": m["final_error"],
        "rms": m["rms_error_standstill"],
        "pp": max(xs) - min(xs),
        "chatter": chatter(result),
        "energy_tail": sum(r[col["tau_a"]] ** 2 + r[col["tau_b"]] ** 2 for r in tail)
        * config.period_s,
        "energy": m["energy"],
    }
    return job, out


def schedule_figures(forms: list[str]) -> None:
    jobs = [(f, mv, s) for mv in ("fig3", "fast") for s in (16, 64) for f in forms]
    print(
        "| move | substeps | schedule | settle s | final µm | rms µm | p-p µm "
        "| Δu rms mN·m | ∫τ² last 0.5 s | ∫τ² |"
    )
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    with ProcessPoolExecutor(2) as pool:
        for (form, move, s), o in pool.map(schedule_case, jobs):
            settle = "never" if math.isnan(o["settle"]) else f"{o['settle']:.3f}"
            print(
                f"| {move} | {s} | {form} | {settle} | {o['final'] * UM:+.2f} "
                f"| {o['rms'] * UM:.2f} | {o['pp'] * UM:.2f} | {o['chatter'] * 1e3:.3f} "
                f"| {o['energy_tail']:.6f} | {o['energy']:.5f} |",
                flush=True,
            )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--moves", type=int, default=24)
    parser.add_argument("--seed", type=int, default=15)
    parser.add_argument("--substeps", type=int, nargs="+", default=[16, 64])
    parser.add_argument("--compare", action="store_true", help="constant preload and no split")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--schedule", action="store_true", help="the gain schedule's forms")
    parser.add_argument("--forms", nargs="+", default=list(SCHEDULES), metavar="FORM")
    args = parser.parse_args(argv)
    if args.schedule:
        schedule_figures(args.forms)
    else:
        sweep(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
