"""Benchmark of planning from a moving state: plan_from_state() latency, beside Ruckig (not a test).

Draws N seeded states, each taken at a random time on a random rest-to-rest move (the
limits of bench_trajectory's random moves), with a new target of one of four kinds:
behind the move's start (reverse), beyond its target (extend), between the state and the
target (shorten) or ten move lengths away (far). Times every plan with
``time.perf_counter_ns`` (the median of ``--repeat`` timings per state) and reports p50/p99
over the states in µs, each the median of ``--runs`` full runs (a shared machine is noisy).
A second row draws states beyond the bounds (the limits lowered to 0.3-0.9 of the move's
mid-move). When ``ruckig`` is installed (``pip install -e '.[bench]'``), its third-order
from-state calculation of the same states (no snap bound) is timed from Python too.

    python bench/bench_from_state.py [--n 10000] [--repeat 5] [--runs 3] [--seed 1] [--json]
"""

from __future__ import annotations

import argparse
import json
import random
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout too

from bench_trajectory import (
    INSTALL_HINT,
    Row,
    combine,
    machine,
    random_moves,
    row,
    time_each,
    timer_overhead,
)

from dmcd.trajectory import Limits, State, plan, plan_from_state

KINDS = ("reverse", "extend", "shorten", "far")


@dataclass(frozen=True, slots=True)
class Case:
    """A state (x, v, a, j) to plan from, the new target x1 (m) and the limits."""

    kind: str
    state: State
    x1: float
    limits: Limits


def random_cases(n: int, seed: int, beyond: bool = False) -> list[Case]:
    """``n`` states on random moves with a new target each; ``beyond``: lowered limits."""
    rng = random.Random(seed)
    cases = []
    for k, m in enumerate(random_moves(n, seed)):
        traj = plan(m.x0, m.x1, m.limits)
        state = traj.sample(rng.uniform(0.0, traj.duration))
        length = m.x1 - m.x0
        kind = KINDS[k % len(KINDS)]
        if kind == "reverse":
            x1 = m.x0 - rng.uniform(0.0, 1.0) * length
        elif kind == "extend":
            x1 = m.x1 + rng.uniform(0.0, 1.0) * length
        elif kind == "shorten":
            x1 = state[0] + rng.uniform(0.0, 1.0) * (m.x1 - state[0])
        else:
            x1 = m.x1 + 10.0 * length
        limits = m.limits
        if beyond:
            f = rng.uniform(0.3, 0.9)
            limits = Limits(*(f * b for b in m.limits.as_tuple()))
        cases.append(Case(kind, state, x1, limits))
    return cases


def plan_calls(cases: Sequence[Case]) -> list[Callable[[], object]]:
    return [partial(plan_from_state, c.state, c.x1, c.limits) for c in cases]


def ruckig_calls(cases: Sequence[Case]) -> list[Callable[[], object]] | None:
    """Ruckig's 1-DoF third-order plan from each state (inputs prebuilt, outside the timing)."""
    try:
        from ruckig import InputParameter, Ruckig
        from ruckig import Trajectory as RTraj
    except ImportError:
        return None
    otg, out = Ruckig(1), RTraj(1)
    calls: list[Callable[[], object]] = []
    for c in cases:
        inp = InputParameter(1)
        inp.current_position = [c.state[0]]
        inp.current_velocity = [c.state[1]]
        inp.current_acceleration = [c.state[2]]
        inp.target_position = [c.x1]
        inp.max_velocity, inp.max_acceleration = [c.limits.vmax], [c.limits.amax]
        inp.max_jerk = [c.limits.jmax]
        calls.append(partial(otg.calculate, inp, out))
    return calls


def ruckig_failures(calls: Sequence[Callable[[], object]]) -> int:
    from ruckig import Result

    ok = (Result.Working, Result.Finished)
    return sum(call() not in ok for call in calls)


def measure(cases: Sequence[Case], beyond: Sequence[Case], repeat: int) -> list[Row]:
    rows = [row("plan_from_state, states on moves", time_each(plan_calls(cases), repeat))]
    for kind in KINDS:
        some = [c for c in cases if c.kind == kind]
        rows.append(row(f"plan_from_state, {kind}", time_each(plan_calls(some), repeat)))
    rows.append(row("plan_from_state, states beyond lowered limits",
                    time_each(plan_calls(beyond), repeat)))  # fmt: skip
    rcalls = ruckig_calls(cases)
    if rcalls is not None:
        rows.append(row("ruckig third-order from state, same states", time_each(rcalls, repeat)))
    return rows


def run(n: int, repeat: int, runs: int, seed: int) -> dict[str, Any]:
    cases = random_cases(n, seed)
    beyond = random_cases(max(n // 10, 1), seed + 1, beyond=True)
    for call in plan_calls(cases) + plan_calls(beyond):  # warm up; a planner error stops it
        call()
    rcalls = ruckig_calls(cases)
    rows = combine([measure(cases, beyond, repeat) for _ in range(runs)])
    doc: dict[str, Any] = {"machine": machine(), "n": n, "repeat": repeat, "runs": runs}
    doc |= {"seed": seed, "timer_overhead_ns": timer_overhead()}
    if rcalls is None:
        doc["ruckig"] = f"skipped: ruckig is not installed ({INSTALL_HINT})"
    else:
        by = {r.name: r for r in rows}
        ours, theirs = by["plan_from_state, states on moves"], rows[-1]
        doc["ruckig"] = {
            "failures": ruckig_failures(rcalls),
            "ratio_p50": ours.p50_us / theirs.p50_us,
            "ratio_p99": ours.p99_us / theirs.p99_us,
        }
    doc["rows"] = [asdict(r) for r in rows]
    return doc


def markdown(doc: dict[str, Any]) -> str:
    m = doc["machine"]
    lines = [
        f"Machine: {m['platform']} ({m['machine']}), {m['python']}, {m['cpu_count']} CPUs; "
        f"dmcd {m['dmcd']}",
        f"{doc['n']} states on random moves (seed {doc['seed']}), each timing the median of "
        f"{doc['repeat']}; each figure the median of {doc['runs']} runs. Timer overhead "
        f"{doc['timer_overhead_ns']:.0f} ns per call (included).",
        "",
        "| what | n | p50 µs | p99 µs |",
        "|---|---:|---:|---:|",
    ]
    lines += [
        f"| {r['name']} | {r['n']} | {r['p50_us']:.2f} | {r['p99_us']:.2f} |" for r in doc["rows"]
    ]
    lines.append("")
    ruck = doc["ruckig"]
    if isinstance(ruck, str):
        lines.append(f"Ruckig comparison {ruck}.")
    else:
        lines.append(
            f"plan_from_state / ruckig: p50 {ruck['ratio_p50']:.1f}x, p99 {ruck['ratio_p99']:.1f}x "
            f"(ruckig failures: {ruck['failures']}; Ruckig is C++ through pybind11 solving the "
            "third-order problem without a snap bound)."
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--n", type=int, default=10000, help="states (default 10000)")
    parser.add_argument("--repeat", type=int, default=5, help="timings per state (default 5)")
    parser.add_argument("--runs", type=int, default=3, help="full runs, medians (default 3)")
    parser.add_argument("--seed", type=int, default=1, help="RNG seed (default 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead")
    args = parser.parse_args(argv)
    if min(args.n, args.repeat, args.runs) < 1:
        parser.error("--n, --repeat and --runs must be at least 1")
    doc = run(args.n, args.repeat, args.runs, args.seed)
    print(json.dumps(doc, indent=2) if args.json else markdown(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
