"""Micrometre accuracy over seeded moves (issue 15): per move the true final error, the
standstill rms, the settle time and ∫τ², over CAN in lockstep, at 16 and 64 substeps.

The moves are ``dmcd.runtime.scenarios.accuracy_moves`` (seeded: start anywhere in the
travel, 0.1 mm to 0.2 m, both directions). ``--compare`` also runs each move with a
constant preload and without the split (energy ratio, and how much further off no split
ends). Deterministic: one run is the figure. Two processes at most.

    python bench/accuracy_sweep.py [--moves 20] [--seed 15] [--substeps 16 64]
        [--compare] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout too

from dmcd.config import apply_overrides
from dmcd.runtime.scenarios import accuracy_moves
from dmcd.runtime.simulate import simulate
from dmcd.schema import Config

UM = 1e6

Job = tuple[float, float, int, tuple[str, ...], bool]


def run(job: Job) -> tuple[Job, dict[str, Any], dict[str, Any] | None, dict[str, Any] | None]:
    x0, x1, substeps, sets, compare = job
    base = [f"plant.substeps={substeps}", "drives.bus=virtual", *sets]
    config = apply_overrides(Config(), base)
    result = simulate(config, x1, x0)
    m = result.metrics
    # what the controller believed at the end: the motors' mean less the deflection F/2k
    col = {name: i for i, name in enumerate(result.columns)}
    # averaged over the hold's window (one dither period), as the hold averages it
    window = result.rows[-config.controller.hold.period_cycles :]
    fpt = config.drives.mechanics().force_per_torque
    c = config.controller.compliance_m_per_n * fpt
    m["belief_error"] = sum(r[col["x"]] - c * r[col["u"]] - r[col["x_true"]] for r in window) / len(
        window
    )
    if not compare:
        return job, m, None, None
    const = simulate(apply_overrides(Config(), [*base, "split.form=constant"]), x1, x0).metrics
    bare = simulate(apply_overrides(Config(), [*base, "split.eps_bw=0"]), x1, x0).metrics
    return job, m, const, bare


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--moves", type=int, default=20)
    parser.add_argument("--seed", type=int, default=15)
    parser.add_argument("--substeps", type=int, nargs="+", default=[16, 64])
    parser.add_argument("--compare", action="store_true", help="constant preload and no split")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    moves = accuracy_moves(args.moves, args.seed)
    jobs = [(x0, x1, s, tuple(args.set), args.compare) for s in args.substeps for x0, x1 in moves]
    head = "| substeps | x0 [m] | x1 − x0 [mm] | final µm | rms µm | max µm | settle s | ∫τ² N²m²s | belief − true µm |"
    if args.compare:
        head += " ∫τ² / constant | no split / split |"
    print(head)
    print("|" + "---:|" * (head.count("|") - 1))
    worst: dict[int, list[float]] = {s: [] for s in args.substeps}
    with ProcessPoolExecutor(2) as pool:
        for (x0, x1, s, _, _), m, const, bare in pool.map(run, jobs):
            settle = m["settle_time"]
            line = (
                f"| {s} | {x0:+.6f} | {(x1 - x0) * 1e3:+.4f} | {m['final_error'] * UM:+.2f} "
                f"| {m['rms_error_standstill'] * UM:.2f} | {m['max_error_standstill'] * UM:.2f} "
                f"| {'never' if settle is None else f'{settle:.3f}'} | {m['energy']:.5f} "
                f"| {m['belief_error'] * UM:+.2f} |"
            )
            if const is not None and bare is not None:
                ratio = abs(bare["final_error"]) / max(abs(m["final_error"]), 1e-9)
                line += f" {m['energy'] / const['energy']:.2f} | {ratio:.0f} |"
            print(line, flush=True)
            worst[s].append(max(abs(m["final_error"]), m["rms_error_standstill"]))
    for s, errors in worst.items():
        within = sum(e <= 1e-6 for e in errors)
        print(
            f"\n{s} substeps: worst {max(errors) * UM:.2f} µm, median "
            f"{statistics.median(errors) * UM:.2f} µm (max of |final|, rms), "
            f"{within}/{len(errors)} within 1 µm"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
