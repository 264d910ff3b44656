"""Piecewise-constant-snap trajectories: polynomial pieces of degree <= 4, sampled every cycle.

A segment stores its own start state, so a trajectory can start from any state (the
re-planning of a later issue starts from a moving reference). Sampling is plain floats.
"""

from __future__ import annotations

from bisect import bisect_right
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

State = tuple[float, float, float, float]
"""(position m, velocity m/s, acceleration m/s^2, jerk m/s^3)."""


@dataclass(frozen=True, slots=True)
class Segment:
    """One piece of constant snap starting at ``t0`` (s) in state (x0, v0, a0, j0)."""

    t0: float
    duration: float
    snap: float
    x0: float
    v0: float
    a0: float
    j0: float

    def at(self, tau: float) -> State:
        """State ``tau`` seconds after the segment's start (exact polynomial)."""
        return advance(self.x0, self.v0, self.a0, self.j0, self.snap, tau)

    def end(self) -> State:
        return self.at(self.duration)


def advance(x: float, v: float, a: float, j: float, s: float, dt: float) -> State:
    """Integrate the chain of four integrators exactly over ``dt`` with constant snap ``s``."""
    return (
        x + dt * (v + dt * (0.5 * a + dt * (j / 6.0 + s * dt / 24.0))),
        v + dt * (a + dt * (0.5 * j + s * dt / 6.0)),
        a + dt * (j + 0.5 * s * dt),
        j + s * dt,
    )


def merge_pieces(pieces: Iterable[tuple[float, float]]) -> list[tuple[float, float]]:
    """Drop empty pieces and merge neighbours of equal snap; pieces are (snap, duration)."""
    out: list[tuple[float, float]] = []
    for snap, duration in pieces:
        if not duration > 0.0:
            continue
        if out and out[-1][0] == snap:
            out[-1] = (snap, out[-1][1] + duration)
        else:
            out.append((snap, duration))
    return out


class Trajectory:
    """A planned reference: segments of constant snap, held constant outside [0, duration].

    Before 0 it holds ``start``, after ``duration`` it holds ``end`` (for a rest-to-rest
    move, the target at rest).
    """

    __slots__ = ("_coef", "_t0s", "duration", "end", "profile", "segments", "start")

    def __init__(self, profile: str, segments: Sequence[Segment], start: State, end: State) -> None:
        self.profile = profile
        self.segments = tuple(segments)
        self.start = start
        self.end = end
        self.duration = self.segments[-1].t0 + self.segments[-1].duration if self.segments else 0.0
        self._t0s = [seg.t0 for seg in self.segments]
        self._coef = [(seg.snap, seg.x0, seg.v0, seg.a0, seg.j0) for seg in self.segments]

    @classmethod
    def from_pieces(
        cls,
        profile: str,
        start: State,
        pieces: Iterable[tuple[float, float]],
        end: State | None = None,
    ) -> Trajectory:
        """Integrate (snap, duration) pieces from ``start``; ``end`` overrides the held end."""
        x, v, a, j = start
        t = 0.0
        segs: list[Segment] = []
        for snap, duration in merge_pieces(pieces):
            snap += 0.0  # a mirrored zero (-0.0) reads as 0.0 in JSON and CSV
            segs.append(Segment(t, duration, snap, x, v, a, j))
            x, v, a, j = advance(x, v, a, j, snap, duration)
            t += duration
        return cls(profile, segs, start, end if end is not None else (x, v, a, j))

    def sample(self, t: float) -> State:
        """(x, v, a, j) at time ``t`` (s) from the move's start."""
        if t <= 0.0 or not self._t0s:
            return self.start
        if t >= self.duration:
            return self.end
        i = bisect_right(self._t0s, t) - 1
        s, x, v, a, j = self._coef[i]
        dt = t - self._t0s[i]
        return (
            x + dt * (v + dt * (0.5 * a + dt * (j / 6.0 + s * dt / 24.0))),
            v + dt * (a + dt * (0.5 * j + s * dt / 6.0)),
            a + dt * (j + 0.5 * s * dt),
            j + s * dt,
        )

    def sample_snap(self, t: float) -> float:
        """Snap (m/s^4) at ``t``: the segment's constant, zero outside the move."""
        if t < 0.0 or t >= self.duration or not self._t0s:
            return 0.0
        return self._coef[bisect_right(self._t0s, t) - 1][0]

    def __repr__(self) -> str:
        return (
            f"Trajectory(profile={self.profile!r}, duration={self.duration:.6g} s, "
            f"segments={len(self.segments)}, end={self.end})"
        )
