"""Simulated EPOS3 CANopen slaves on a python-can bus, two drives sharing one plant.

``SimulatedCart(bus, params, x0_m, period_s)`` puts the cart of ``dmcd.plant`` behind two
simulated drives (node ids 1 and 2 by default) that answer SDO and NMT, run CiA 402 in
CST (mode 10) or maxon current mode (−3), send their TPDOs on SYNC and apply received
torques at the next SYNC, produce and consume heartbeats and send EMCY. ``pump()`` runs
it deterministically in the caller's thread (lockstep); ``start_thread()`` serves a
blocking master. See ``dmcd.sim.cart`` for the timing of a SYNC. Fault injection:
``sim.drives[i].faults`` (``Faults``), ``sim.drives[i].raise_fault(code)`` and
``.reboot()``; bus faults ``sim.inject_error_frame(kind)``, ``sim.bus_off()``,
``sim.bus_on()``.
"""

from dmcd.sim.bus import SimClock, SimNetwork
from dmcd.sim.cart import SimulatedCart
from dmcd.sim.config import Faults, SimDriveConfig, cst_torque_nm, current_mode_torque_nm
from dmcd.sim.epos3 import SimulatedEpos3

__all__ = [
    "Faults",
    "SimClock",
    "SimDriveConfig",
    "SimNetwork",
    "SimulatedCart",
    "SimulatedEpos3",
    "cst_torque_nm",
    "current_mode_torque_nm",
]
