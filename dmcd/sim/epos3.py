"""One simulated maxon EPOS3: CiA 301 + CiA 402 on a canopen LocalNode, torque modes only.

canopen's ``LocalNode`` answers SDO from the EDS's object dictionary; this class adds what
it lacks: live objects (statusword, actual values, errors) through a read callback,
reactions to writes (controlword, modes, PDO and heartbeat parameters) through a write
callback, PDOs with precompiled ``struct`` codecs, NMT, its own heartbeat in simulated
time, the heartbeat consumer with the abort-connection option 0x6007, EMCY and the
error history, and fault injection. The object-dictionary side (what an SDO read or
write does) lives in ``dmcd.sim.objects``; this module is the drive's behaviour.

Where the drive's behaviour is a choice, it is this:
- torque acts only in Operation enabled; |target| beyond 0x6072 is clipped (statusword
  bit 11 "internal limit active"); in CST statusword bit 12 "drive follows the command
  value" is set in Operation enabled (CiA 402), clear with ``Faults.not_following`` (a
  halt input or a safety function: no torque then);
- a mirror-mounted motor (``mirrored``: its positive rotation moves the cart the
  negative way) reports counts and speed with the opposite sign and turns a positive
  torque into a negative force; polarity 0x607E = 0xC0 reverses position, velocity and
  torque (targets and actual values) again, so that it behaves as an unmirrored one.
  0x607E takes 0 or 0xC0 only (one bit alone would reverse the position but not the
  torque: a positive feedback loop in a torque mode), outside Operation enabled;
- 0x1006 (communication cycle period, µs) and 0x60C2 (interpolation time period) are
  kept and read back (``cycle_period_us``, ``interpolation_period_s``); the simulation
  does not monitor the SYNC with them; a target beyond ``overcurrent_torque_nm`` is an
  overcurrent: EMCY 0x2310 and FAULT;
- a fault goes straight to FAULT (the reaction, torque off, is instantaneous here);
- quick stop: zero torque in QUICK_STOP_ACTIVE, then SWITCH_ON_DISABLED once the motor is
  slower than ``quick_stop_speed_m_s`` (or after ``quick_stop_timeout_s``); 0x605A
  options 5..8 stay in QUICK_STOP_ACTIVE;
- NMT pre-operational and stopped only stop the PDOs (CiA 301): the power stage keeps
  its last torque;
- after a heartbeat timeout, fault reset is refused until NMT reset communication (an
  EPOS does the same, docs/canopen.md "EMCY codes");
- NMT reset communication (0x82) puts the communication area 0x1000-0x1FFF back to its
  power-on values. CiA 301 makes those the *stored* values (0x1010 "store parameters")
  where there are any; this EDS has no 0x1010, so the sim has nothing stored and they
  are the EDS defaults: heartbeat consumer 0x1016 off, producer heartbeat 0x1017 = 0, PDO
  communication and mapping as on power-up. The master must write them again (run its
  whole set-up). 0x6000+ objects (0x6007, 0x6060, 0x6072, 0x6076...), the CiA 402 state
  and the torque acting are untouched; the errors are cleared unless in FAULT. A real
  EPOS whose parameters were saved (EPOS Studio "save all", 0x1010) comes back with the
  saved values instead: whatever they are, the master's read-back is what tells;
- NMT reset node (0x81) and ``reboot()`` (a power cycle): every object to its power-on
  value, CiA 402 through NOT_READY_TO_SWITCH_ON to SWITCH_ON_DISABLED, torque 0, errors
  cleared, boot-up frame, pre-operational; with an incremental encoder
  (``SimDriveConfig.absolute_encoder`` False) position actual restarts from 0 there;
- a following-error check (0x8611) needs a position demand, which torque modes do not
  have: the master supervises it; ``raise_fault(0x8611)`` simulates one.
"""

from __future__ import annotations

import struct
from collections import deque
from collections.abc import Callable
from typing import Any

import canopen

from dmcd.drives.cia402 import SW_INTERNAL_LIMIT, State, drive_transition, statusword
from dmcd.sim.bus import SimClock, SimNetwork
from dmcd.sim.config import (
    EMCY_GENERIC,
    EMCY_HEARTBEAT,
    EMCY_OVERCURRENT,
    MODE_CST,
    MODE_CURRENT,
    NMT_BOOT,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    NMT_STOPPED,
    Faults,
    HeartbeatWatch,
    SimDriveConfig,
    error_register_bits,
)
from dmcd.sim.objects import ObjectGlue
from dmcd.sim.pdo import RxPdo, TxPdo
from dmcd.sim.profiles import profile_od

SW_FOLLOWS = 0x1000  # statusword bit 12 in CST: the drive follows the command value
_EMCY = struct.Struct("<HB5x")
_HB_STATE = {s: bytes((s,)) for s in (NMT_BOOT, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL)}
_I32_MIN, _I32_MAX = -(1 << 31), (1 << 31) - 1
_I16_MIN, _I16_MAX = -(1 << 15), (1 << 15) - 1
# drive_transition is a function of its arguments alone: the ones met are kept (a master
# sends the same controlword cycle after cycle), up to a bound against a fuzzing master
_TRANSITIONS: dict[tuple[State, int, int, bool], State] = {}
_TRANSITIONS_KEPT = 4096


class SimulatedEpos3:
    """One simulated EPOS3 node on a shared ``SimNetwork``; ``SimulatedCart`` drives it.

    Live values are plain attributes (read by SDO and by the TPDO getters):
    ``statusword``, ``controlword``, ``position_counts``, ``velocity_rpm``,
    ``torque_permille``, ``current_ma``, ``mode``, ``error_register``, ``error_code``;
    ``torque_nm`` is the torque acting on the plant now, ``state`` the CiA 402 state,
    ``nmt_state`` the NMT state byte.
    """

    def __init__(
        self,
        node_id: int,
        network: SimNetwork,
        clock: SimClock,
        config: SimDriveConfig,
        *,
        encoder_pulses_per_turn: int,
        rpm_per_m_s: float,
        on_sync_cob_change: Callable[[], None] | None = None,
        mirrored: bool = False,
    ) -> None:
        self.node_id = node_id
        self.mirrored = mirrored
        self._motor_sign = -1 if mirrored else 1  # the motor's direction against the cart's
        self._polarity_sign = 1  # 0x607E: -1 with 0xC0
        self._sign = self._motor_sign  # reported and commanded values against the cart's
        self.cycle_period_us = 0  # 0x1006
        self.interpolation_period_s = 0.0  # 0x60C2 value × 10^index
        self._not_following = False  # Faults.not_following, as last applied
        self.config = config
        self.faults = Faults()
        self.clock = clock
        self._send = network.send_stamped
        self._rpm_per_m_s = rpm_per_m_s
        self._on_sync_cob_change = on_sync_cob_change
        self.node: Any = canopen.LocalNode(node_id, profile_od(node_id, config.profile))
        # Counters: frames refused or lost, never exceptions.
        self.malformed_frames = 0
        self.ignored_pdos = 0
        self.dropped_tpdos = 0
        self.refused_rpdo_writes = 0
        self.ignored_sdo_writes = 0  # dropped by Faults.ignore_sdo_writes
        # Live state.
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.nmt_state = NMT_BOOT
        self.statusword = statusword(self.state)
        self.controlword = 0
        self.position_counts = 0
        self.velocity_rpm = 0
        self.torque_permille = 0
        self.current_ma = 0
        self.target_permille = 0
        self.current_setting_ma = 0
        self.mode = 0
        self.error_register = 0
        self.error_code = 0
        self.history: list[int] = []
        self.torque_nm = 0.0
        self._encoder_raw = 0  # counts + injected offset at the last latch
        self._encoder_home = 0  # subtracted: the raw count at the last power-up
        self.limited = False
        self.fault_reset_blocked = False
        self.speed_m_s = 0.0
        self._qs_start_ns = 0
        self._qs_timeout_ns = round(config.quick_stop_timeout_s * 1e9)
        # Configuration caches (rebuilt from the object dictionary on change).
        self.sync_cob: int | None = 0x80
        self.emcy_cob: int | None = 0x80 + node_id
        self.hb_period_ns = 0
        self.hb_next_ns = 0
        self.watches: tuple[HeartbeatWatch, ...] = ()
        self.tx: tuple[TxPdo, ...] = ()
        self.rx_sync: tuple[RxPdo, ...] = ()
        self.rx_by_cob: dict[int, RxPdo] = {}
        self.abort_option = 0
        self.quick_stop_option = 0
        self.max_permille = 1000
        self.current_limit_ma = 0
        self.nm_per_permille = 0.0
        self.nm_per_ma = 0.0
        self._permille_per_nm = 0.0
        self._ma_per_nm = 0.0
        self._delayed: deque[tuple[int, int, bytes]] = deque()
        self.glue = ObjectGlue(self, encoder_pulses_per_turn)
        network.add_node(self.node)
        self.glue.attach(network)
        self.reset(application=True)

    # ------------------------------------------------------------------ the SYNC path

    def latch_and_transmit(self, sync_cob: int, counts: int, speed_m_s: float) -> None:
        """Phase 2 of a SYNC: latch the encoder (counts) and motor speed (m/s, cart units),
        supervise heartbeats and the quick stop, send the due TPDOs and the heartbeat."""
        now = self.clock.time_ns
        faults = self.faults
        if not faults.freeze_encoder:  # latch_encoder(counts), inlined (every SYNC)
            raw = self._motor_sign * counts + faults.encoder_offset_counts
            self._encoder_raw = raw
            c = self._polarity_sign * (raw - self._encoder_home)
            self.position_counts = ((c + 0x80000000) & 0xFFFFFFFF) - 0x80000000
        if faults.not_following is not self._not_following:
            self._not_following = faults.not_following
            self.refresh_statusword()
            self.update_torque()
        self.speed_m_s = speed_m_s
        rpm = round(self._sign * speed_m_s * self._rpm_per_m_s)
        self.velocity_rpm = _I32_MIN if rpm < _I32_MIN else (_I32_MAX if rpm > _I32_MAX else rpm)
        for watch in self.watches:
            if watch.armed and now - watch.last_ns > watch.timeout_ns:
                self._heartbeat_lost(watch)
        if self.state == State.QUICK_STOP_ACTIVE and self._quick_stop_done():
            self.set_state(State.SWITCH_ON_DISABLED)  # transition 12: the ramp is over
        if self.nmt_state == NMT_OPERATIONAL and sync_cob == self.sync_cob:
            self._transmit_tpdos()
        if self.hb_period_ns and now >= self.hb_next_ns:
            if not faults.mute_heartbeat:
                self._send(0x700 + self.node_id, _HB_STATE[self.nmt_state])
            self.hb_next_ns += self.hb_period_ns
            if self.hb_next_ns <= now:  # a period shorter than the heartbeat: no burst
                self.hb_next_ns = now + self.hb_period_ns

    def latch_encoder(self, counts: int) -> None:
        """Position actual from the motor's encoder count (the plant's, in the cart's
        direction; the motor's own is reversed if ``mirrored``): injected offset added,
        the count at the last power-up subtracted, polarity 0x607E applied, wrapped to
        int32."""
        raw = self._motor_sign * counts + self.faults.encoder_offset_counts
        self._encoder_raw = raw
        c = self._polarity_sign * (raw - self._encoder_home)
        self.position_counts = ((c + 0x80000000) & 0xFFFFFFFF) - 0x80000000

    def apply_sync_rpdos(self, sync_cob: int) -> None:
        """Phase 3 of a SYNC: the synchronous RPDOs received since the last SYNC take effect."""
        if self.nmt_state != NMT_OPERATIONAL or sync_cob != self.sync_cob:
            return
        applied = False
        for rx in self.rx_sync:
            data = rx.pending
            if data is not None:
                rx.pending = None
                rx.apply(data)
                applied = True
        if applied:
            self.update_torque()

    def release_late_tpdos(self) -> None:
        """Between two SYNCs: the delayed TPDOs due by the next SYNC go out now, so that
        a master sees them before it sends that SYNC, late (a real late frame arrives
        after the master's receive deadline, not in step with its next SYNC)."""
        delayed = self._delayed
        due = self.clock.syncs + 1
        while delayed and delayed[0][0] <= due:
            _, cob, payload = delayed.popleft()
            self._send(cob, payload)

    def _transmit_tpdos(self) -> None:
        faults = self.faults
        syncs = self.clock.syncs
        delayed = self._delayed
        while delayed and (delayed[0][0] <= syncs or not faults.delay_tpdo_syncs):
            _, cob, payload = delayed.popleft()
            self._send(cob, payload)
        for tx in self.tx:
            if tx.every:
                tx.count += 1
                if tx.count < tx.every:
                    continue
                tx.count = 0
            payload = tx.read()
            if not tx.every and payload == tx.last:
                continue  # acyclic synchronous: only when it changed
            tx.last = payload
            if faults.drop_tpdos > 0:
                faults.drop_tpdos -= 1
                self.dropped_tpdos += 1
            elif faults.delay_tpdo_syncs > 0:
                delayed.append((syncs + faults.delay_tpdo_syncs, tx.cob_id, payload))
            else:
                self._send(tx.cob_id, payload)

    def on_rpdo(self, cob_id: int, data: bytes | bytearray, timestamp: float) -> None:
        """An RPDO frame: kept for the next SYNC (synchronous) or applied at once (254/255)."""
        rx = self.rx_by_cob.get(cob_id)
        if rx is None or self.nmt_state != NMT_OPERATIONAL:
            self.ignored_pdos += 1
            return
        if len(data) != rx.codec.size:
            self.malformed_frames += 1
            return
        if rx.synchronous:
            rx.pending = bytes(data)
        else:
            rx.apply(data)
            self.update_torque()

    def on_heartbeat(self, cob_id: int, data: bytes | bytearray, timestamp: float) -> None:
        """A heartbeat of a watched producer: (re)arms its watch at the current sim time."""
        if len(data) < 1:
            self.malformed_frames += 1
            return
        producer = cob_id - 0x700
        for watch in self.watches:
            if watch.producer == producer:
                watch.last_ns = self.clock.time_ns
                watch.armed = True

    # ------------------------------------------------------------------ torque

    def set_target_permille(self, value: int) -> None:
        """0x6071 target torque (‰ of rated), from an RPDO or SDO."""
        self.target_permille = value

    def set_current_setting_ma(self, value: int) -> None:
        """0x2030 current mode setting value (mA), from an RPDO or SDO."""
        self.current_setting_ma = value

    def update_torque(self) -> None:
        """Recompute the torque acting on the plant from state, mode and targets."""
        limited = False
        torque = 0.0
        if self.state == State.OPERATION_ENABLED and not self._not_following:
            mode = self.mode
            if mode == MODE_CST:
                torque = self.target_permille * self.nm_per_permille
            elif mode == MODE_CURRENT:
                torque = self.current_setting_ma * self.nm_per_ma
            hard = self.config.overcurrent_torque_nm
            if torque > hard or torque < -hard:
                self.error(EMCY_OVERCURRENT, fault=True)  # → FAULT → torque 0
                return
            if mode == MODE_CURRENT:  # maxon current mode: 0x6410:2 limits, not 0x6072
                limit = self.current_limit_ma * self.nm_per_ma
            else:
                limit = self.max_permille * self.nm_per_permille
            if torque > limit or torque < -limit:
                limited = True
                torque = limit if torque > 0.0 else -limit
        self.torque_nm = self._sign * torque  # on the plant, in the cart's direction
        permille = round(torque * self._permille_per_nm)  # clamped to int16, inlined
        self.torque_permille = (
            _I16_MIN if permille < _I16_MIN else (_I16_MAX if permille > _I16_MAX else permille)
        )
        ma = round(torque * self._ma_per_nm)
        self.current_ma = _I16_MIN if ma < _I16_MIN else (_I16_MAX if ma > _I16_MAX else ma)
        if limited != self.limited:
            self.limited = limited
            self.refresh_statusword()

    def set_scales(
        self,
        rated_mnm: float,
        kt_unm_per_a: float,
        max_permille: int,
        current_limit_ma: int = 0,
    ) -> None:
        """New 0x6076, 0x6410:6, 0x6072 and 0x6410:2: the torque path's scales and limits."""
        self.current_limit_ma = current_limit_ma
        self.nm_per_permille = rated_mnm * 1e-6
        self.nm_per_ma = kt_unm_per_a * 1e-9
        self._permille_per_nm = 1.0 / self.nm_per_permille if rated_mnm else 0.0
        self._ma_per_nm = 1e3 / (kt_unm_per_a * 1e-6) if kt_unm_per_a else 0.0
        self.max_permille = max_permille

    # ------------------------------------------------------------------ CiA 402

    def set_controlword(self, cw: int) -> None:
        """0x6040 from an RPDO or SDO: the device side of the CiA 402 machine."""
        last = self.controlword
        self.controlword = cw
        state = self.state
        if state == State.FAULT and self.fault_reset_blocked and cw & 0x80 and not last & 0x80:
            return  # after a heartbeat loss, fault reset waits for NMT reset communication
        # the quick stop's end matters in QUICK_STOP_ACTIVE only (and costs a call)
        done = self._quick_stop_done() if state is State.QUICK_STOP_ACTIVE else True
        key = (state, cw, last, done)
        new = _TRANSITIONS.get(key)
        if new is None:
            new = drive_transition(state, cw, last, quick_stop_done=done)
            if len(_TRANSITIONS) < _TRANSITIONS_KEPT:
                _TRANSITIONS[key] = new
        if new != state:
            self.set_state(new)
            if state == State.FAULT:
                self.clear_errors()

    def set_state(self, new: State) -> None:
        """Enter a CiA 402 state: statusword, quick-stop clock and torque follow."""
        if new == self.state:
            return
        self.state = new
        if new == State.QUICK_STOP_ACTIVE:
            self._qs_start_ns = self.clock.time_ns
        self.refresh_statusword()
        self.update_torque()

    def refresh_statusword(self) -> None:
        extra = SW_INTERNAL_LIMIT if self.limited else 0
        cst_enabled = self.state == State.OPERATION_ENABLED and self.mode == MODE_CST
        if cst_enabled and not self._not_following:
            extra |= SW_FOLLOWS
        self.statusword = statusword(self.state, extra)

    def set_polarity(self, polarity: int) -> None:
        """0x607E: 0 normal, 0xC0 reversed (position, velocity and torque)."""
        self._polarity_sign = -1 if polarity & 0xC0 else 1
        self._sign = self._motor_sign * self._polarity_sign
        self.latch_encoder_again()

    def latch_encoder_again(self) -> None:
        """Position actual from the last raw count under the current polarity."""
        c = self._polarity_sign * (self._encoder_raw - self._encoder_home)
        self.position_counts = ((c + 0x80000000) & 0xFFFFFFFF) - 0x80000000

    def _quick_stop_done(self) -> bool:
        """Has the quick stop finished? Options 5..8 hold it; 0 ends it at once; otherwise
        the motor must be slower than the threshold, or the timeout must have passed."""
        option = self.quick_stop_option
        if 5 <= option <= 8:
            return False
        if option == 0 or abs(self.speed_m_s) < self.config.quick_stop_speed_m_s:
            return True
        return self.clock.time_ns - self._qs_start_ns >= self._qs_timeout_ns

    # ------------------------------------------------------------------ errors

    def error(self, code: int, *, fault: bool) -> None:
        """Record an error: register, error code 0x603F, history 0x1003, EMCY; FAULT if asked."""
        self.error_register |= error_register_bits(code)
        self.error_code = code & 0xFFFF
        self.history.insert(0, code & 0xFFFF)
        del self.history[self.glue.history_length :]
        self.send_emcy(code & 0xFFFF)
        if fault:
            self.set_state(State.FAULT)

    def clear_errors(self) -> None:
        """Errors gone (fault reset): register and code to 0, EMCY "error reset" (code 0)."""
        if self.error_register or self.error_code:
            self.error_register = 0
            self.error_code = 0
            self.send_emcy(0)

    def send_emcy(self, code: int) -> None:
        """EMCY on 0x1014's COB-ID: code u16, error register u8, 5 zero vendor bytes."""
        if self.emcy_cob is not None:
            self._send(self.emcy_cob, _EMCY.pack(code, self.error_register))

    def _heartbeat_lost(self, watch: HeartbeatWatch) -> None:
        watch.armed = False
        self.fault_reset_blocked = True
        option = self.abort_option
        self.error(EMCY_HEARTBEAT, fault=option == 1)
        state = self.state
        if option == 2 and state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
                                     State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):  # fmt: skip
            self.set_state(State.SWITCH_ON_DISABLED)
        elif option == 3:
            if state == State.OPERATION_ENABLED:
                self.set_state(State.QUICK_STOP_ACTIVE)
            elif state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON):
                self.set_state(State.SWITCH_ON_DISABLED)

    # ------------------------------------------------------------------ NMT and faults

    def nmt_command(self, command: int) -> bool:
        """An NMT command addressed to this node; False if the command specifier is unknown."""
        if command == 0x01:
            self._set_nmt(NMT_OPERATIONAL)
        elif command == 0x02:
            self._set_nmt(NMT_STOPPED)
        elif command == 0x80:
            self._set_nmt(NMT_PRE_OPERATIONAL)
        elif command == 0x81:
            self.reset(application=True)
        elif command == 0x82:
            self.reset(application=False)
        else:
            return False
        return True

    def _set_nmt(self, state: int) -> None:
        if state == self.nmt_state:
            return
        self.nmt_state = state
        for tx in self.tx:
            tx.count = 0
            tx.last = b""
        for rx in self.rx_by_cob.values():
            rx.pending = None

    def reset(self, *, application: bool) -> None:
        """NMT reset node (``application``) or reset communication: objects back to their
        power-on values (all, or 0x1000-0x1FFF; nothing is stored, so the EDS defaults),
        boot-up frame (0x700 + node, [0x00]), then pre-operational. Reset node also
        restarts the CiA 402 machine (SWITCH_ON_DISABLED, torque 0, errors cleared) and,
        with an incremental encoder, position actual from 0. See the module docstring."""
        self.nmt_state = NMT_BOOT
        self._delayed.clear()
        self.fault_reset_blocked = False
        if application:
            self.controlword = 0
            self.target_permille = 0
            self.current_setting_ma = 0
            self.error_register = 0
            self.error_code = 0
            self.history.clear()
            self.limited = False
            self.state = State.NOT_READY_TO_SWITCH_ON
            self.refresh_statusword()
            self.torque_nm = 0.0
            if not self.config.absolute_encoder:  # an incremental count starts at 0
                self._encoder_home = self._encoder_raw
                self.position_counts = 0
        self.glue.reset_objects(application=application)
        self._send(0x700 + self.node_id, _HB_STATE[NMT_BOOT])
        self.nmt_state = NMT_PRE_OPERATIONAL
        if application:
            self.set_state(State.SWITCH_ON_DISABLED)  # initialisation done (transition 1)
        elif self.state != State.FAULT:
            self.clear_errors()
        self.update_torque()

    def sync_cob_changed(self) -> None:
        """0x1005 changed: the owner re-subscribes its SYNC handler."""
        if self._on_sync_cob_change is not None:
            self._on_sync_cob_change()

    def raise_fault(self, code: int = EMCY_GENERIC) -> None:
        """Fault injection: a drive fault with this EMCY code, as a real EPOS reports one.

        At once: error register 0x1001 (bits of the code's group, bit 0 always), error
        code 0x603F, history 0x1003 (newest first), an EMCY frame on 0x080 + node (code
        u16 LE, error register u8, 5 zero bytes, docs/canopen.md "CiA 301 essentials"), CiA
        402 FAULT and torque 0 (the fault reaction is instantaneous here). The master
        sees the EMCY, then the statusword in FAULT (mask 0x4F = 0x08) in the next TPDO.
        Fault reset (0x00 then 0x80) clears it and sends EMCY code 0 ("error reset").
        """
        self.error(code, fault=True)

    def jump_encoder(self, counts: int) -> None:
        """Fault injection: the encoder jumps by ``counts`` (from the next SYNC on)."""
        self.faults.encoder_offset_counts += counts

    def reboot(self) -> None:
        """Fault injection: a power cycle, i.e. exactly NMT reset node (0x81).

        At once: every object back to its power-on value (the EDS defaults: PDO
        communication and mapping, heartbeat consumer 0x1016 off, producer 0x1017 = 0,
        abort option 0x6007 = 1, mode 0x6060 = 0, ...); CiA 402 NOT_READY_TO_SWITCH_ON →
        SWITCH_ON_DISABLED; torque 0; errors, history and the heartbeat-loss fault-reset
        block cleared; position actual from 0 unless ``config.absolute_encoder``; the
        boot-up frame (COB-ID 0x700 + node, data [0x00]) sent; NMT pre-operational, so
        no TPDO answers a SYNC and RPDOs are ignored until NMT start (0x01) -- and then
        only the EDS default PDOs exist (their TPDO1 is event-driven: none on SYNC). The
        fault-injection settings (``faults``) are kept. A real drive is silent for a
        while (seconds) before its boot-up; here there is no such gap.
        """
        self.reset(application=True)

    def detach(self) -> None:
        """Stop listening on the network (the owner closes)."""
        self.glue.detach()
