# dmcd configuration for the simulated reference cart (docs/model.md §6): the gains behind the
# README's results. Every key is optional (the built-in defaults are these values) and
# any value can be overridden on the command line: --set split.eps_bw=0

# control period (s)
period_s: 0.001

# bounds of planned moves (SI) and the planner profile; defaults: the seed's Figure 3
move:
  profile: optimal
  vmax: 0.04
  amax: 0.02
  jmax: 0.03
  smax: 0.1

# the control law, in forces at the cart (N; docs/model.md §4). scheme: ppi | ppipi | ffpid;
# antiwindup: conditioned | conditional | off. compliance_m_per_n = 1/(2k): the motors
# lead the cart by F/2k through the two gear contacts in parallel (k = 1e6 N/m).
controller:
  scheme: ppi
  antiwindup: conditioned
  compliance_m_per_n: 5.0e-07
  observer_input: auto
  position_source: motors
  cascade:
    pos_kp: 60.0
    vel:
      kp: 1200.0
      ki: 36000.0
      kd: 0.0
      n: 100.0
    vel_nested:
      kp: 120.0
      ki: 2400.0
      kd: 0.0
      n: 100.0
    acc:
      kp: 8.0
      ki: 0.0
      kd: 0.0
      n: 100.0
  # near the target at standstill (issue 15): the velocity gain x0.1 within 0.3 um of the
  # target (on the hold's averaged position), the position gain and the integrator kept: a
  # quieter torque at standstill. The seed's x0.01 on both P gains within 2 mm starves the
  # integrator (README: the schedule scenario)
  schedule:
    enabled: true
    near_position_m: 3.0e-07
    near_pos_scale: 1.0
    near_vel_scale: 0.1
    drop_velocity_error: false
    hold_velocity_m_s: 0.0005
    hysteresis: 2.0
    max_switch_jump_nm: 0.002
  # at standstill within near_m of the target (issue 15): the preload dithered (a triangle
  # sweeping each motor sweep_counts counts, period_cycles long), the position the mean of
  # the last period_cycles readings (restarted when one is moved_counts off it), and the
  # integrator's force taken across the static-friction band at friction_skip_n_per_s
  hold:
    enabled: true
    sweep_counts: 1
    period_cycles: 8
    near_m: 1.0e-05
    friction_skip_n_per_s: 200.0
    moved_counts: 1.0
  feedforward:
    velocity_gain: 1.0
    mass_kg: 13.0
    coulomb_n: 4.0
    viscous_ns_per_m: 20.0
    sign_velocity_m_s: 0.0002
  ffpid:
    k_pos: 1.0
    k_vel: 0.02
    k_acc: 0.0
    pid:
      kp: 80000.0
      ki: 800000.0
      kd: 0.0
      n: 100.0

# the C^N torque split (docs/model.md §2): eps_th on the position error to the target (m),
# eps_bw the full preload T_a - T_b at rest (N·m)
split:
  enabled: true
  form: cosine
  derivatives:
  - 0
  weights:
  - 1.0
  - 1.0
  - 1.0
  eps_th: 0.001
  eps_bw: 0.05
  reference: target

# velocity/acceleration estimation from the encoders: difference | abg | kalman
observer:
  kind: difference
  bandwidth_hz: 30.0
  process_snap_std: 10.0
  measurement_std_m: 2.214110552043723e-07
  velocity_filter_hz: 200.0

# the drives: bus virtual (simulated EPOS3 on a virtual CAN bus) | direct (no bus); CANopen
# set-up (node ids, mode cst | current, heartbeats) and what the controller believes of the
# mechanics (the real cart's data)
drives:
  bus: virtual
  bitrate: 1000000            # bit/s: dmcd checks the PDO traffic fits the period at it
  node_ids:
  - 1
  - 2
  master_node_id: 127
  mode: cst
  torque_constant_nm_per_a: 0.025
  # lenient for a non-real-time host (a laptop, a VM): the simulated drives notice a
  # master stall only beyond 0.9 s (config/cart.yaml: the real cart's strict figures)
  master_heartbeat_ms: 100
  drive_heartbeat_ms: 100
  heartbeat_timeout_ms: 1000
  abort_connection: quick_stop
  sdo_timeout_s: 0.5
  enable_timeout_cycles: 100
  gear_ratio: 5.0
  pinion_radius_m: 0.01
  encoder_counts_per_turn: 8192
  torque_max_nm: 0.5
  rated_torque_nm: 0.25
  current_limit_a: 20.0
  polarity:                   # 0x607E per motor: normal | reversed (mirror-mounted)
  - normal
  - normal
  torque_delay_cycles: 1
  linear_scale_resolution_m: 0.0

# the simulated reference cart of docs/model.md §6 (only the simulation reads this section)
plant:
  mass_kg: 8.0
  pinion_radius_m: 0.01
  gear_ratio: 5.0
  rotor_inertia_kgm2: 1.0e-05
  torque_max_nm: 0.5
  backlash_m: 0.0002
  contact_stiffness_n_per_m: 1000000.0
  contact_damping_ns_per_m: 200.0
  coulomb_n: 4.0
  static_n: 6.0
  stribeck_velocity_m_s: 0.001
  viscous_ns_per_m: 20.0
  encoder_counts_per_turn: 8192
  linear_scale_resolution_m: 0.0
  noise_std_counts: 0.0
  seed: 0
  substeps: 16
  motor_viscous_nms_per_rad: 0.0

# how `dmcd simulate` judges a run, on the plant's true cart position
simulation:
  settle_tolerance_m: 3.0e-06
  standstill_window_s: 0.5
  after_move_s: 1.0

# how `dmcd run` serves: the command socket (empty: $DMCD_SOCKET, $XDG_RUNTIME_DIR/dmcd.sock
# or /run/dmcd/dmcd.sock), soft limits of moves, the simulated cart's start, real-time set-up
daemon:
  socket_path: ''
  soft_min_m: -1.0
  soft_max_m: 1.0
  start_position_m: 0.0
  homed_at_start: true         # the simulator knows where its cart is
  fifo_priority: 80
  lock_memory: true
  settle_window_s: 0.05
  state_dir: ''               # flight recordings; empty: $STATE_DIRECTORY, $XDG_STATE_HOME/dmcd
  recorder_seconds: 10.0

# what the supervisor checks every cycle; a fault ends in a planned quick stop within the
# quickstop_* limits while the drives are healthy, else the torque off at once
supervisor:
  min_ferror_m: 0.0005         # following-error limit at standstill ...
  ferror_m: 0.002              # ... rising linearly to this at move.vmax
  saturation_s: 0.5            # the force at its limit this long
  max_speed_m_s: 0.5           # an encoder step implying more is garbage
  max_disagreement_m: 0.001    # the two motors' positions apart by more
  frozen_cycles: 20            # an encoder unchanged this long while the reference moves
  frozen_speed_m_s: 0.005
  drive_heartbeat_factor: 2.5  # a drive heartbeat lost after this x drives.drive_heartbeat_ms
  # a non-real-time host (a laptop, a VM): a single stall under 0.4 s passes (the
  # simulated drives' heartbeat consumers, 1 s, quick-stop beyond 0.9 s as real ones
  # would), losing 40 % of the deadlines does not; the real cart (cart.yaml): 100 in 1000
  overrun_skipped: 400         # this many deadlines skipped ...
  overrun_window_cycles: 1000  # ... within this many cycles
  quickstop_amax: 0.2
  quickstop_jmax: 2.0
  quickstop_smax: 50.0

# the test motion of `dmcd identify` (docs/identify.md): torques per motor (N·m), forces
# at the cart (N); the whole motion stays in travel_m centred on the start
identify:
  travel_m: 0.1
  preload_nm:                  # opposed preload levels: the gap at zero, the stiffness
  - 0.01
  - 0.02
  - 0.04
  - 0.06
  - 0.08
  - 0.1
  ramp_s: 0.05
  hold_s: 0.15
  average_s: 0.05
  contact_nm: 0.0005           # closes the gaps before a breakaway ramp
  ramp_n_per_s: 5.0            # the breakaway ramp of the total force
  breakaway_max_n: 40.0
  breakaway_counts: 3
  settle_s: 0.3
  probe_fraction: 0.3          # the gap phase's force, of the static friction found
  speeds_m_s:                  # cruise speeds of the velocity runs, each way
  - 0.01
  - 0.04
  - 0.025
  cruise_s: 0.3
  transition_s: 0.06
