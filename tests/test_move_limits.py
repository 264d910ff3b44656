"""Per-move and per-track limits never exceed the configuration's (``move.*``).

A ``move`` may ask for lower limits; one above the configured maximum is refused with
−32602 naming that maximum (never clipped). Lockstep daemon (``tests.test_faults``):
the accepted moves are run, and their reference never goes faster than configured.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from dmcd.server import protocol
from dmcd.server.protocol import RpcError
from tests.test_faults import Harness

NAMES = ("vmax", "amax", "jmax", "smax")


@pytest.fixture
def harness(tmp_path: Path) -> Iterator[Harness]:
    h = Harness(tmp_path, [])
    try:
        h.cycles(300)
        assert h.status()["state"] == "holding"
        yield h
    finally:
        h.close()


def configured(h: Harness) -> dict[str, float]:
    m = h.daemon.config.move
    return {name: float(getattr(m, name)) for name in NAMES}


@pytest.mark.parametrize("name", NAMES)
def test_a_limit_above_the_configuration_is_refused_naming_the_maximum(
    harness: Harness, name: str
) -> None:
    h = harness
    top = configured(h)[name]
    with pytest.raises(RpcError) as refused:
        h.call("move", position=0.051, **{name: top * 1.001})
    err = refused.value
    assert err.code == protocol.INVALID_PARAMS
    assert f"move.{name} = {top}" in err.message and "at most" in err.message
    assert err.data == {"field": f"params.{name}", "max": top}
    assert h.status()["motion"] == "hold"  # nothing started
    at_top = h.call("move", position=0.051, **{name: top})  # the maximum itself is allowed
    assert at_top["duration"] > 0.0


def run_move(h: Harness, params: dict[str, float]) -> tuple[float, float, float]:
    """(duration, peak |v_ref|, peak |a_ref|) of a move run to its end."""
    x0 = h.status()["target"]
    to = x0 + 0.002 if x0 < 0.06 else x0 - 0.002
    start = h.daemon.axis.ring.count
    result = h.call("move", position=to, **params)
    # status "moving" is machine.moving: asked of the machine each cycle (not the whole
    # status), then of the status at the cycle it ends
    h.until(lambda: not h.daemon.machine.moving, 20_000)
    assert not h.status()["moving"]
    rows = h.daemon.axis.ring.snapshot()[-(h.daemon.axis.ring.count - start) :]
    cols = h.daemon.axis.ring.columns
    iv, ia = cols.index("v_ref"), cols.index("a_ref")
    return (float(result["duration"]), max(abs(r[iv]) for r in rows),
            max(abs(r[ia]) for r in rows))  # fmt: skip


def test_per_move_limits_above_the_configuration_never_give_a_faster_move(
    harness: Harness,
) -> None:
    h = harness
    top = configured(h)
    default, v_peak, a_peak = run_move(h, {})
    assert v_peak <= top["vmax"] * (1 + 1e-9) and a_peak <= top["amax"] * (1 + 1e-9)
    rng = random.Random(11)
    refused = accepted = 0
    for _ in range(24):
        params: dict[str, Any] = {}
        for name in NAMES:
            choice = rng.choice(("none", "below", "equal", "above"))
            if choice == "below":
                params[name] = top[name] * rng.uniform(0.3, 0.99)
            elif choice == "equal":
                params[name] = top[name]
            elif choice == "above":
                params[name] = top[name] * rng.uniform(1.0001, 100.0)
        above = any(params.get(n, 0.0) > top[n] for n in NAMES)
        if above:
            with pytest.raises(RpcError) as err:
                h.call("move", position=h.status()["target"] + 0.002, **params)
            assert err.value.code == protocol.INVALID_PARAMS
            refused += 1
            continue
        duration, v_peak, a_peak = run_move(h, params)
        accepted += 1
        assert duration >= default * (1 - 1e-9), (params, duration, default)
        assert v_peak <= top["vmax"] * (1 + 1e-9), params
        assert a_peak <= top["amax"] * (1 + 1e-9), params
    assert refused >= 5 and accepted >= 5  # both branches exercised (seeded)


def test_a_track_beyond_the_configured_limits_is_refused(harness: Harness) -> None:
    """A track has no limits of its own: it is checked against move.* when planned."""
    h = harness
    hold = h.status()["target"]
    vmax = configured(h)["vmax"]
    amplitude = 0.004
    frequency = 1.01 * vmax / (2 * 3.141592653589793 * amplitude)  # peak speed above vmax
    with pytest.raises(RpcError) as err:
        h.call("track", signal="position", function="sine",
               params={"amplitude": amplitude, "frequency": frequency,
                       "phase": -1.5707963267948966, "offset": hold + amplitude})  # fmt: skip
    assert err.value.code == protocol.INVALID_PARAMS and "exceeds" in err.value.message
