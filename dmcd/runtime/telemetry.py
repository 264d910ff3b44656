"""A preallocated ring of per-cycle telemetry rows (one small tuple per cycle, no logging)."""

from __future__ import annotations

from collections.abc import Sequence

Row = tuple[float, ...]


class Telemetry:
    """The last ``capacity`` rows, oldest first on read; writing never allocates a buffer."""

    __slots__ = ("capacity", "columns", "count", "rows")

    def __init__(self, columns: Sequence[str], capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be ≥ 1 row, got {capacity}")
        self.columns = tuple(columns)
        self.capacity = capacity
        self.rows: list[Row] = [()] * capacity
        self.count = 0  # rows ever written

    def append(self, row: Row) -> None:
        self.rows[self.count % self.capacity] = row
        self.count += 1

    def __len__(self) -> int:
        return min(self.count, self.capacity)

    def snapshot(self) -> list[Row]:
        """The held rows in time order (a copy)."""
        n, cap = self.count, self.capacity
        if n <= cap:
            return self.rows[:n]
        i = n % cap
        return self.rows[i:] + self.rows[:i]

    def column(self, name: str) -> list[float]:
        j = self.columns.index(name)
        return [row[j] for row in self.snapshot()]
