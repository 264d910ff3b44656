# dmcd configuration for the real cart: two EPOS3 drives on socketcan can0 at 1 Mbit/s.
# Bring the interface up first (the system does, not dmcd):
#   ip link set can0 up type can bitrate 1000000
# Every key not given here takes the built-in default (config/sim.yaml spells them out).
# The mechanics below are the reference cart of docs/model.md §6: measure yours and set them.

drives:
  bus: socketcan
  channel: can0
  node_ids: [1, 2]
  master_node_id: 127
  mode: cst                    # CiA 402 cyclic synchronous torque; maxon current mode: current
  rated_torque_nm: 0.25        # 0x6076 of the motors (N·m)
  torque_max_nm: 0.5           # per motor (N·m), written to 0x6072
  torque_constant_nm_per_a: 0.025   # current mode only (N·m/A)
  gear_ratio: 5.0              # motor turns per pinion turn
  pinion_radius_m: 0.01
  encoder_counts_per_turn: 8192     # quadrature counts (4 × 2048 pulses)
  master_heartbeat_ms: 100
  drive_heartbeat_ms: 100
  heartbeat_timeout_ms: 500    # the drives quick-stop when the master is silent this long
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
