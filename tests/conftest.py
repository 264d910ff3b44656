"""Test-wide settings: hypothesis draws the same examples on every machine.

The properties are derandomized; without a database too, a run here replays nothing a
previous local run saved, so it tests exactly what CI's clean clone tests (a failure found
once is pinned with ``@example`` in its test instead).
"""

from __future__ import annotations

from hypothesis import settings

settings.register_profile("dmcd", database=None)
settings.load_profile("dmcd")
