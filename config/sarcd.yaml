# sarcd configuration. Every key is optional; the values below are the defaults.
# Validated at start (and by `sarcd --check-config FILE`): unknown keys, wrong types and
# out-of-range values are errors naming the key. Flags override: --iface, --interface,
# --bitrate, --node-id, --rate.
bus:
  interface: socketcan      # python-can interface
  channel: vcan0            # can0 on a real machine
  bitrate: null             # bit/s; set on the link with `ip link`, used for the bus-load check
  node_id: 1                # 0..15, the low 4 bits of every frame ID

loop:
  rate_hz: 1000.0           # Hz
  feedback_window: 0.7      # fraction of the period to wait, from the Sync, for feedback
  pipelined: false          # true: Sync after the commands, its answers read at the next deadline
  max_missed_feedback: 5    # consecutive misses -> fault FeedbackLost
  startup_timeout_s: 5.0    # s to wait for the first valid feedback
  status_rate_hz: 10.0      # Hz, ControllerStatus heartbeat
  warn_interval_s: 1.0      # s between repeated warnings of one kind

counts_per_rev: 16384       # counts/rev of the drive's encoder
max_velocity: 200.0         # rad/s; faster-looking feedback is implausible and held
max_following_error: 1.0    # rad; |q - qd| beyond this -> fault FollowingError
keep_seconds: 120.0         # s of history kept for the summary without --record

controller: sarc            # sarc | pd
preset: default             # default | paper (safeguards off)

sarc:
  lam: 4.0                  # 1/s
  K_D: 2.5                  # A s/rad
  K_T: 2.5                  # - (must exceed 1)
  a: 10.0                   # s/rad
  b: 5.0                    # 1/rad
  Omega1: [20.0, 200.0, 200.0]          # J^, (B+k)^, tau_st^ adaptation gains
  Omega2: [5.0, 50.0, 500.0, 5000.0]    # Psi^ adaptation gains
  k_tau: 10.0               # A s/rad
  tau_e_hat: 0.35           # A
  T0_hat: 30.0              # s/rad
  current_limit: 40.0       # A
  initial:
    J: 1.0                  # A s^2/rad
    B_plus_kvis: 25.0       # A s/rad
    tau_st: 1.0             # A
    Psi: [0.0, 0.0, 0.0, 0.0]  # A, A, A s/rad, A s^2/rad^2 (rho^ = X Psi^)
  safeguards:
    tanh_gain_max: 60.0     # s/rad, cap on a + b t (null = none)
    robust_slope_max: 50.0  # A s/rad, cap on rho^ K_T (a + b t), the robust term's slope (null = none)
    phi_sigma: 0.003        # 1/s, leakage of J^, (B+k)^, tau_st^ towards initial (0 = off)
    psi_sigma: 0.0          # rad/s, sigma-modification leakage
    psi_max: 5.0            # per weight (null = none)
    psi_deadzone: 0.04      # rad/s, |r| below which Psi is not driven
    tau_st_min: 0.0         # A (null = none)
    J_min: 0.05             # A s^2/rad (null = none)
    J_max: 10.0             # A s^2/rad (null = none)
    Bk_max: 100.0           # A s/rad, bound on (B+k)^ (null = none)
    J_regressor: desired    # desired (qd'') | v_dot (the paper's v')
    stuck_velocity: 0.005   # rad/s
    stuck_release: 0.01     # rad/s
    freeze_on_saturation: true  # stop adapting while the current is clamped

pd:
  kp: 10.0                  # A/rad
  kd: 2.5                   # A s/rad
  current_limit: 40.0       # A

trajectory:
  kind: cosine              # cosine | sine | step | trapezoid
  amplitude: 0.2            # rad
  omega: 5.0                # rad/s
  offset: -0.2              # rad

# Several axes on this bus (one sarcd for all): one entry per node. An entry takes what it does
# not give (controller, preset, sarc, pd, trajectory, counts_per_rev, max_velocity,
# max_following_error; whole sections) from the top level above. Without axes: one axis, node
# bus.node_id.
# axes:
#   - node_id: 1
#   - node_id: 2
#     trajectory: {kind: sine, amplitude: 0.3, omega: 2.0}
