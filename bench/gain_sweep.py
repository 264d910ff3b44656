"""The sweep behind the P-PI gains in config/sim.yaml (not a test; ~1 min on 2 cores).

For each (position gain, velocity gain, I/P ratio, velocity filter) it runs six moves
from 0.05 m at 16 and 64 plant substeps and reports the worst standstill error and how
many runs miss 3 µm final / 2 µm rms / settling, plus the Figure 3 energy and tracking.

    python bench/gain_sweep.py
"""

from __future__ import annotations

import itertools
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout too

from dmcd.config import apply_overrides
from dmcd.runtime.simulate import simulate
from dmcd.schema import Config

MOVES = (0.0501, 0.055, 0.08, 0.10, 0.049, 0.0)
GRID = list(itertools.product([40, 60], [800, 1200, 1600], [20, 30, 40], [200, 400]))


def job(params: tuple[float, float, float, float]) -> tuple[Any, ...]:
    kp, kv, ratio, filter_hz = params
    worst, fails, energy, track = 0.0, 0, 0.0, 0.0
    for substeps in (16, 64):
        for x1 in MOVES:
            sets = [
                f"controller.cascade.pos_kp={kp}", f"controller.cascade.vel.kp={kv}",
                f"controller.cascade.vel.ki={kv * ratio}",
                f"observer.velocity_filter_hz={filter_hz}", f"plant.substeps={substeps}",
            ]  # fmt: skip
            m = simulate(apply_overrides(Config(), sets), x1, 0.05).metrics
            worst = max(worst, m["rms_error_standstill"], abs(m["final_error"]))
            fails += (
                m["rms_error_standstill"] > 2e-6
                or abs(m["final_error"]) > 3e-6
                or m["settle_time"] is None
            )
            if x1 == 0.10 and substeps == 16:
                energy, track = m["energy"], m["rms_following_error_measured"]
    return params, worst, fails, energy, track


def main() -> int:
    print("| pos_kp | vel.kp | ki/kp | filter Hz | worst µm | misses /12 | ∫τ² | track µm |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    with ProcessPoolExecutor(2) as pool:
        for (kp, kv, ratio, f), worst, fails, energy, track in pool.map(job, GRID):
            print(
                f"| {kp} | {kv} | {ratio} | {f} | {worst * 1e6:.2f} | {fails} "
                f"| {energy:.4f} | {track * 1e6:.2f} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
