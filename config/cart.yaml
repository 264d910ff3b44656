# dmcd configuration for the seed's cart: two maxon EPOS3 70/10 EtherCAT drives in one
# EtherCAT chain on a network interface of its own, through dmcd's EtherCAT master (SOEM,
# pip install 'dmcd[ethercat]'; root or CAP_NET_RAW). Commissioning, the motor data and
# what dmcd checks at set-up: docs/commissioning.md. A cart with CAN drives:
# config/cart-can.yaml.
# Every key not given here takes the built-in default (config/sim.yaml spells them out).
# The motor data and mechanics below are the reference cart of docs/model.md §6: set yours.

drives:
  bus: ethercat
  # the NIC the chain hangs on (`ip -br link`), dedicated to it: SET YOURS. EtherCAT frames
  # are broadcasts that any other device on that port would see
  channel: enp2s0
  node_ids: [1, 2]             # chain positions: 1 next to the master (motor a), then 2
  mode: cst                    # CiA 402 cyclic synchronous torque (0x6071, ‰ of 0x2076)
  # the drive (dmcd.drives.profiles): epos3-ethercat checks each slave's identity (SII and
  # 0x1018: vendor 0xFB, product 0x64400000) and reads its rated torque 0x2076 (µN·m,
  # read-only, nominal current x torque constant of the motor data set in EPOS Studio),
  # which must be rated_torque_nm below within 1 %
  profile: epos3-ethercat
  # the real EPOS3 has no 0x607E: a motor mounted the other way round is set in EPOS Studio
  # (its direction setting); dmcd refuses reversed here
  polarity: [normal, normal]
  #
  # YOUR MOTORS' DATA -- fill these in from the motor's and the drive's data sheets. The
  # values below are the simulated reference cart's (docs/model.md §6), placeholders, not facts about
  # your hardware. dmcd checks torque_max_nm <= current_limit_a x torque_constant_nm_per_a.
  rated_torque_nm: 0.25        # = the drive's 0x2076 (nominal current x torque constant)
  torque_constant_nm_per_a: 0.025   # motor data sheet: torque constant
  current_limit_a: 20.0        # -> 0x6410:2 output current limit: the drive's own torque limit
  torque_max_nm: 0.5           # the most torque dmcd may ask per motor (N.m): dmcd's clamp
  #
  # the mechanics: measure yours
  gear_ratio: 5.0              # motor turns per pinion turn
  pinion_radius_m: 0.01
  encoder_counts_per_turn: 8192     # quadrature counts (4 x 2048 pulses)
  #
  # protection when the master dies or its cycle hangs: the drives keep the last torque
  # until their sync-manager watchdog (heartbeat_timeout_ms after the last process-data
  # frame; ESC 0x0420, written and read back at set-up) takes them to SAFE-OP with AL
  # status code 0x001B and the torque off. At 2 x 0.5 N.m the reference cart accelerates
  # at 38.5 m/s^2: 10 ms is 1.9 mm from rest (2.3 mm from 0.04 m/s); 500 ms would be
  # 4.8 m. A master stall over 9 ms (watchdog - one period) stops the drives.
  # Figures: python -m dmcd.drives.safety config/cart.yaml
  heartbeat_timeout_ms: 10     # on EtherCAT: the SM watchdog time
  abort_connection: quick_stop # 0x6007, where the drive has it (written, else skipped)
  rx_timeout_s: 0.0004         # how long a cycle waits for its process-data frame back
  # bitrate, master_node_id, master_heartbeat_ms and drive_heartbeat_ms are CAN's (the
  # heartbeats): unused on EtherCAT, whose one frame a cycle is the master's sign of life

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
