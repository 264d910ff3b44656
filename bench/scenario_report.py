"""The README's scenario table: every named scenario on the reference cart, plus a sweep.

Runs each scenario of ``dmcd.runtime.scenarios`` in lockstep (deterministic: one run is
the figure) and prints a Markdown table judged on the plant's true cart position. With
``--sweep`` it also runs the anti-windup comparison over a grid of moves and I gains and
the split's accuracy over moves, both directions and two plant resolutions.

    python bench/scenario_report.py [--sweep]
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout too

from dmcd.config import apply_overrides
from dmcd.runtime.scenarios import FIG3, SCENARIOS, Scenario
from dmcd.runtime.simulate import simulate
from dmcd.schema import Config

UM = 1e6


def fmt_settle(value: float | None, band_m: float) -> str:
    text = "never" if value is None else f"{value:.3f} s"
    return (
        text if band_m == Config().simulation.settle_tolerance_m else f"{text} ({band_m * UM:g} µm)"
    )


def run(name: str) -> tuple[str, dict[str, Any], float]:
    scenario = SCENARIOS[name]
    return name, scenario.run().metrics, scenario.config().simulation.settle_tolerance_m


def windup_case(params: tuple[float, float, float]) -> tuple[Any, ...]:
    amax, jmax, ki = params
    out = []
    for aw in ("off", "conditioned"):
        sets = (
            "move.smax=1e7", "move.vmax=1.0", f"move.amax={amax}", f"move.jmax={jmax}",
            "simulation.settle_tolerance_m=5e-5", f"controller.cascade.vel.ki={ki}",
            f"controller.antiwindup={aw}",
        )  # fmt: skip
        m = Scenario("", *FIG3, sets).run().metrics
        out.append((m["settle_time"], m["overshoot"]))
    return params, *out


def accuracy_case(params: tuple[float, int]) -> tuple[Any, ...]:
    x1, substeps = params
    m = simulate(apply_overrides(Config(), [f"plant.substeps={substeps}"]), x1, 0.05).metrics
    return params, m["final_error"], m["rms_error_standstill"], m["settle_time"]


def sweep(pool: ProcessPoolExecutor) -> None:
    grid = list(itertools.product([36, 40, 45], [3000, 5000], [4e4, 5e4, 6e4, 8e4]))
    bounded, diverged, faster2, smaller = [], 0, 0, 0
    for _, (s0, o0), (s1, o1) in pool.map(windup_case, grid):
        smaller += o1 < o0
        if s0 is None:
            diverged += s1 is not None
            continue
        ratio = s0 / s1
        bounded.append(ratio)
        faster2 += ratio >= 2.0
    print(
        f"\nanti-windup sweep, {len(grid)} third-order moves 0.05 → 0.10 m (amax 36–45 m/s², "
        f"jmax 3000–5000 m/s³, ki 4e4–8e4): conditioned overshoots less in {smaller}/{len(grid)}; "
        f"plain PI diverges in {diverged} where conditioned settles; in the other "
        f"{len(bounded)} conditioned settles {statistics.median(bounded):.2f}× faster "
        f"(median; min {min(bounded):.2f}, max {max(bounded):.2f}; ≥ 2× in {faster2})"
    )
    moves = [0.0501, 0.051, 0.055, 0.06, 0.08, 0.10, 0.15, 0.049, 0.04, 0.0, -0.05]
    print("\nsplit accuracy over moves from 0.05 m (true final error / rms last 0.5 s, µm):\n")
    print("| x1 [m] | 16 substeps (default) | 64 substeps |")
    print("|---:|---:|---:|")
    cases = list(pool.map(accuracy_case, itertools.product(moves, [16, 64])))
    for x1 in moves:
        cells = [
            f"{fin * UM:+.2f} / {rms * UM:.2f}" + ("" if settle is not None else " (never)")
            for (m, _), fin, rms, settle in cases
            if m == x1
        ]
        print(f"| {x1:g} | " + " | ".join(cells) + " |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweep", action="store_true", help="also run the sweeps (~1 min)")
    args = parser.parse_args(argv)
    print("| scenario | settle | final error | rms last 0.5 s | overshoot | rms following "
          "(true / measured) | ∫τ² dt | peak τ |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    with ProcessPoolExecutor(2) as pool:
        for name, m, band in pool.map(run, SCENARIOS):
            print(
                f"| `{name}` | {fmt_settle(m['settle_time'], band)} "
                f"| {m['final_error'] * UM:+.2f} µm "
                f"| {m['rms_error_standstill'] * UM:.2f} µm | {m['overshoot'] * UM:.1f} µm "
                f"| {m['rms_following_error'] * UM:.1f} / "
                f"{m['rms_following_error_measured'] * UM:.2f} µm "
                f"| {m['energy']:.5f} N²m²s | {m['peak_torque']:.3f} N·m |"
            )
        if args.sweep:
            sweep(pool)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
