# dmcd configuration for a cart on CAN: two maxon EPOS4 drives on socketcan can0 at 1 Mbit/s
# (the seed's own EPOS3 70/10 are EtherCAT drives: config/cart.yaml). Commissioning, the
# motor data and what dmcd checks at set-up: docs/commissioning.md.
# Bring the interface up first (the system does, not dmcd):
#   ip link set can0 up type can bitrate 1000000
# Every key not given here takes the built-in default (config/sim.yaml spells them out).
# The motor data and mechanics below are the reference cart of docs/model.md §6: set yours.

drives:
  bus: socketcan
  channel: can0
  bitrate: 1000000             # the interface's, as brought up above (bus time is checked at it)
  node_ids: [1, 2]
  master_node_id: 127
  mode: cst                    # CiA 402 cyclic synchronous torque (0x6071, ‰ of 0x6076)
  # the drive (dmcd.drives.profiles): epos4-can reads 0x1018 (vendor 0xFB, an EPOS4 CAN
  # hardware version in 0x1018:2) and the drive's own rated torque 0x6076, which must be
  # rated_torque_nm below (the motor data are set in EPOS Studio). An EPOS2: profile
  # epos2-can with mode current (0x2030 mA; no CST on an EPOS2), polarity normal
  profile: epos4-can
  polarity: [normal, normal]   # 0x607E per motor; reversed for a mirror-mounted motor
  #
  # YOUR MOTORS' DATA -- fill these in from the motor's and the drive's data sheets. The
  # values below are the simulated reference cart's (docs/model.md §6), placeholders, not facts about
  # your hardware. dmcd checks torque_max_nm <= current_limit_a x torque_constant_nm_per_a.
  rated_torque_nm: 0.25        # = the drive's 0x6076 (nominal current x torque constant)
  torque_constant_nm_per_a: 0.025   # motor data sheet: torque constant (current mode: mA -> N.m)
  current_limit_a: 20.0        # drive output current limit, <= the motor's and drive's peak
  torque_max_nm: 0.5           # the most torque dmcd may ask per motor (N.m) -> 0x6072
  #
  # the mechanics: measure yours
  gear_ratio: 5.0              # motor turns per pinion turn
  pinion_radius_m: 0.01
  encoder_counts_per_turn: 8192     # quadrature counts (4 x 2048 pulses)
  #
  # protection when the master dies or its cycle hangs: the drives keep the last torque
  # until their heartbeat consumer (heartbeat_timeout_ms after the last master heartbeat)
  # quick-stops them. At 2 x 0.5 N.m the reference cart accelerates at 38.5 m/s^2: 10 ms
  # is 1.9 mm from rest (2.3 mm from 0.04 m/s); 500 ms would be 4.8 m. A master stall
  # over 8 ms (timeout - heartbeat period) stops the drives. The heartbeat every 2 ms
  # costs 27.5 us of bus time per 1 ms cycle (456 of 1000 us in all).
  # Figures: python -m dmcd.drives.safety config/cart-can.yaml
  master_heartbeat_ms: 2
  heartbeat_timeout_ms: 10
  drive_heartbeat_ms: 100
  abort_connection: quick_stop
  rx_timeout_s: 0.0004         # how long a cycle waits for both TPDOs

# moves: the seed's Figure 3 limits (SI); a move may ask for less
move:
  profile: optimal
  vmax: 0.04
  amax: 0.02
  jmax: 0.03
  smax: 0.1

# the gains of the simulated reference cart: a starting point, tune on the cart
controller:
  scheme: ppi
  antiwindup: conditioned
  compliance_m_per_n: 5.0e-07

split:
  eps_th: 0.001
  eps_bw: 0.05

daemon:
  socket_path: /run/dmcd/dmcd.sock
  soft_min_m: 0.0              # the travel of the cart: set yours
  soft_max_m: 0.5
  homed_at_start: false        # incremental encoders: set_position at the mark before moves
  fifo_priority: 80
  lock_memory: true
  state_dir: /var/lib/dmcd     # flight recordings (systemd StateDirectory=dmcd)

# a real-time host keeps its period: a few deadlines skipped in a row is already a fault
# (the simulation's defaults, config/sim.yaml, ride out the stalls of a laptop or a VM)
supervisor:
  overrun_skipped: 100         # this many deadlines skipped ...
  overrun_window_cycles: 1000  # ... within this many cycles: a quick stop
