"""Report `optimal` and `seed` against the LP bound on the test cases (a report, not a test).

Run: python bench/lp_report.py [--n GRID]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dmcd.trajectory import Limits, plan
from tests.lp_oracle import lp_min_time
from tests.test_optimal_lp import CASES, TOUCHING


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=300, help="LP grid steps (default 300)")
    args = parser.parse_args()
    ratios = []
    print("| case | L (m) | seed (s) | optimal (s) | LP bound (s) | optimal/LP | seed/optimal |")
    print("|---|---|---|---|---|---|---|")
    for k, (length, limits) in enumerate(CASES):
        lim = Limits(*limits)
        ours = plan(0.0, length, lim).duration
        seed = plan(0.0, length, lim, "seed").duration
        bound = lp_min_time(length, lim.as_tuple(), t_hi=seed * 1.02, n=args.n).duration
        ratios.append(ours / bound)
        kind = "fig3" if k == 0 else ("touch" if (length, limits) in TOUCHING else "random")
        print(
            f"| {kind} | {length:.4g} | {seed:.5f} | {ours:.5f} | {bound:.5f} | "
            f"{ours / bound:.5f} | {seed / ours:.4f} |",
            flush=True,
        )
    print(
        f"\n{len(ratios)} cases: optimal/LP median {statistics.median(ratios):.5f}, "
        f"max {max(ratios):.5f}, min {min(ratios):.5f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
