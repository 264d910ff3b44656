"""Report the planners against the LP bound on the test cases (a report, not a test).

Two tables: `optimal` and `seed` on the rest-to-rest cases (tests/test_optimal_lp.py), and
`plan_from_state` on the from-state cases (tests/test_from_state_lp.py) beside the baseline
of finishing the old move, then going.

Run: python bench/lp_report.py [--n GRID] [--only rest|state]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dmcd.trajectory import Limits, plan, plan_from_state
from tests.lp_oracle import lp_min_time, lp_min_time_from
from tests.test_from_state_lp import CASES as STATE_CASES
from tests.test_optimal_lp import CASES, TOUCHING


def _summary(values: list[float]) -> str:
    return f"median {statistics.median(values):.5f}, min {min(values):.5f}, max {max(values):.5f}"


def from_state_table(n: int) -> None:
    """The from-state cases: LP bound, planner and the finish-then-go baseline."""
    ours_lp: list[float] = []
    base_lp: list[float] = []
    base_ours: list[float] = []
    print(
        "| kind | state (x, v, a, j) | x1 (m) | LP bound (s) | planner (s) | planner/LP "
        "| finish-then-go/planner | finish-then-go/LP |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for case in STATE_CASES:
        ours = plan_from_state(case.state, case.x1, Limits(*case.limits)).duration
        bound = lp_min_time_from(case.state, case.x1, case.limits, case.baseline, n=n).duration
        state = ", ".join(f"{c:.4g}" for c in case.state)
        ours_lp.append(ours / bound)
        base_lp.append(case.baseline / bound)
        base_ours.append(case.baseline / ours)
        print(
            f"| {case.kind} | ({state}) | {case.x1:.4g} | {bound:.5f} | {ours:.5f} | "
            f"{ours / bound:.5f} | {case.baseline / ours:.4f} | {case.baseline / bound:.4f} |",
            flush=True,
        )
    print(f"\n{len(ours_lp)} from-state cases (n = {n}):")
    print(f"  planner/LP {_summary(ours_lp)}")
    print(f"  finish-then-go/planner {_summary(base_ours)}")
    print(f"  finish-then-go/LP {_summary(base_lp)}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=300, help="LP grid steps (default 300)")
    parser.add_argument("--only", choices=("rest", "state"), help="one table only")
    args = parser.parse_args()
    if args.only != "state":
        rest_to_rest_table(args.n)
    if args.only != "rest":
        if args.only is None:
            print()
        from_state_table(args.n)
    return 0


def rest_to_rest_table(n: int) -> None:
    """The rest-to-rest cases: `optimal` and `seed` against the LP bound."""
    ratios = []
    print("| case | L (m) | seed (s) | optimal (s) | LP bound (s) | optimal/LP | seed/optimal |")
    print("|---|---|---|---|---|---|---|")
    for k, (length, limits) in enumerate(CASES):
        lim = Limits(*limits)
        ours = plan(0.0, length, lim).duration
        seed = plan(0.0, length, lim, "seed").duration
        bound = lp_min_time(length, lim.as_tuple(), t_hi=seed * 1.02, n=n).duration
        ratios.append(ours / bound)
        kind = "fig3" if k == 0 else ("touch" if (length, limits) in TOUCHING else "random")
        print(
            f"| {kind} | {length:.4g} | {seed:.5f} | {ours:.5f} | {bound:.5f} | "
            f"{ours / bound:.5f} | {seed / ours:.4f} |",
            flush=True,
        )
    print(f"\n{len(ratios)} rest-to-rest cases (n = {n}): optimal/LP {_summary(ratios)}")


if __name__ == "__main__":
    raise SystemExit(main())
