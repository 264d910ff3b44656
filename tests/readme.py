"""README.md's tables and examples, read by the tests that assert them.

A figure printed in the README is held "to the digits shown": the measured value, in the
cell's unit, lies within half a unit of the cell's last digit (what rounding it to those
digits gives). The tests read the README itself, so a table pasted from the command that
measures it (``bench/scenario_report.py``, ``dmcd plan``) is what they check.
"""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"

NUMBER = re.compile(r"[-+]?\d+(?:\.(\d+))?")


def text() -> str:
    return README.read_text(encoding="utf-8")


def table(header_prefix: str) -> list[list[str]]:
    """The body rows (cells stripped) of the one Markdown table whose header row starts
    with ``header_prefix``."""
    lines = text().splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith(header_prefix)]
    assert len(starts) == 1, f"README: {len(starts)} tables start with {header_prefix!r}"
    rows = []
    for line in lines[starts[0] + 2 :]:  # past the header and the |---| row
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip().strip("|").split("|")])
    assert rows, f"README: the table {header_prefix!r} is empty"
    return rows


def code_block_after(marker: str) -> str:
    """The body of the first fenced code block after the first line holding ``marker``."""
    lines = text().splitlines()
    start = next(i for i, line in enumerate(lines) if marker in line)
    fence = next(i for i in range(start, len(lines)) if lines[i].startswith("```"))
    end = next(i for i in range(fence + 1, len(lines)) if lines[i].startswith("```"))
    return "\n".join(lines[fence + 1 : end]) + "\n"


def numbers(cell: str) -> list[tuple[float, float]]:
    """Every number in ``cell`` as (value, half a unit of its last digit)."""
    return [
        (float(m.group(0)), 0.5 * 10.0 ** -len(m.group(1) or ""))
        for m in NUMBER.finditer(cell.replace(",", ""))
    ]


def shown(value: float, figure: tuple[float, float]) -> bool:
    """Whether ``value`` (in the figure's unit) prints as ``figure`` to its digits."""
    printed, half = figure
    return abs(value - printed) <= half * (1 + 1e-9) + 1e-12
