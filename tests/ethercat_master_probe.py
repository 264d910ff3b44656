"""dmcd's EtherCAT master against the simulated slaves; prints one JSON object.

Run inside a private network namespace (``ip netns exec NS python THIS MASTER_IF
SLAVES_IF``) by tests/test_ethercat_backend.py: starts ``dmcd sim-drives --bus ethercat``
on SLAVES_IF, opens the backend on MASTER_IF (set-up, OP, enable), runs 300 cycles at
1 ms with a small positive torque, then SIGKILLs the slaves and runs 20 more cycles.
With ``--refusals``: the set-up refused, a wrong identity and a wrong rated torque.
The receive timeout is generous (50 ms): the verdict must not depend on how the shared
host schedules the two processes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

from dmcd.runtime.backends import open_backend
from dmcd.schema import Config


def start_slaves(slaves_if: str, *sets: str) -> subprocess.Popen[str]:
    argv = [sys.executable, "-m", "dmcd.cli", "sim-drives", "--bus", "ethercat",
            "--channel", slaves_if, "--fifo-priority", "70",  # below the master, as a drive
            *(a for s in sets for a in ("--set", s))]  # fmt: skip
    sim = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, env=dict(os.environ))
    assert sim.stdout is not None
    line = sim.stdout.readline()  # the slaves answer from their "ready" on
    if not line.startswith('{"event": "ready"'):
        sim.kill()
        sim.wait(10)
        raise AssertionError(f"dmcd sim-drives did not start: {line!r}")
    return sim


def refusals(master_if: str, slaves_if: str) -> int:
    """``--refusals``: the slaves' motor data say 0.2 N·m (0x2076 = 200000 µN·m); the
    master, with the default 0.25 N·m, is set up twice: with drives.product_code pinned
    to another product (refused at the SII identity), then as it is (refused at the
    rated torque). Prints each error message."""
    from dmcd.drives.epos3 import DriveSetupError

    sim = start_slaves(slaves_if, "drives.rated_torque_nm=0.2")
    out: dict[str, object] = {}
    try:
        base = Config()
        for key, product_code in (("identity", 0x64400001), ("rated_torque", 0)):
            drives = dataclasses.replace(base.drives, bus="ethercat", channel=master_if,
                                         rx_timeout_s=0.05, product_code=product_code)  # fmt: skip
            try:
                open_backend(dataclasses.replace(base, drives=drives), 0.0).close()
                out[key] = None
            except DriveSetupError as exc:
                out[key] = str(exc)
    finally:
        sim.terminate()
        sim.wait(10)
    print(json.dumps(out))
    return 0


def main() -> int:
    master_if, slaves_if = sys.argv[1], sys.argv[2]
    if sys.argv[3:] == ["--refusals"]:
        return refusals(master_if, slaves_if)
    sim = start_slaves(slaves_if)
    out: dict[str, object] = {}
    try:
        base = Config()
        config = dataclasses.replace(base, drives=dataclasses.replace(
            base.drives, bus="ethercat", channel=master_if, rx_timeout_s=0.05))  # fmt: skip
        backend = open_backend(config, 0.0)
        drives = backend.drives
        out["enabled"] = drives.enabled
        not_ok = 0
        first = last = None
        for k in range(300):
            fb = drives.sync(k * config.period_s)
            not_ok += not fb.ok
            first = fb.counts_a if first is None else first
            last = fb.counts_a
            drives.command(0.01, 0.01)
            time.sleep(config.period_s)
        out["cycles"] = 300
        out["not_ok"] = not_ok
        out["wrong_wkc"] = drives.anomalies["wrong_wkc"]
        out["moved_counts"] = (last or 0) - (first or 0)
        out["report"] = backend.report()
        sim.send_signal(signal.SIGKILL)
        sim.wait(10)
        before = drives.anomalies["wrong_wkc"]
        missing = 0
        for k in range(300, 320):
            missing += not drives.sync(k * config.period_s).ok
            drives.command(0.0, 0.0)
        out["after_kill"] = {"cycles": 20, "not_ok": missing,
                             "wrong_wkc": drives.anomalies["wrong_wkc"] - before}  # fmt: skip
        backend.report()
        out["fault"] = drives.fault
        backend.close()
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait(10)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
