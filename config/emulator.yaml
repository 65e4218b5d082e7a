# drive-emulator configuration: the paper's plant (Table I) behind the sarcd frames.
# Every key is optional; the values below are the defaults.
bus:
  interface: socketcan      # python-can interface
  channel: vcan0            # can0 on a real machine
  bitrate: null             # bit/s
  node_id: 1                # 0..15

drive:
  watchdog_ms: 50.0         # ms without a valid CurrentCommand -> output off, CommandTimeout
  heartbeat_hz: 10.0        # Hz, DriveStatus
  overcurrent: null         # A, a set-point beyond this trips OverCurrent (null = clamp only)
  position_offset: 0        # counts, Position at the motor's q = 0; rolls over at INT32's ends

plant:
  rate_hz: 20000.0          # Hz, plant integration and velocity tracker
  current_limit: 40.0       # A, output clamp
  motor:
    J: 2.0                  # A s^2/rad
    B: 10.0                 # A s/rad
    friction:
      tau_st: 1.5           # A
      k_vis: 7.5            # A s/rad
      tau_e: 0.4            # A
      T0: 10.0              # s/rad
      beta: [0.35, 0.0, 0.5]    # A, 1/rad, rad
      hysteresis:
        enabled: false      # true: tau_e, T0 differ while decelerating
        tau_e_decel: 0.3    # A
        T0_decel: 20.0      # s/rad
        speed_band: 0.01    # rad/s, curve switch only past this speed band
      model:
        kind: static        # static: the map above | lugre: dynamic friction whose steady
                            # state is the map (hysteresis must then be off), with:
        # sigma0: 1000.0      # A/rad, bristle stiffness (presliding 4 counts at breakaway)
        # sigma1: 45.0        # A s/rad, bristle damping
        # sigma1_velocity: 0.03   # rad/s, sigma1 fades as exp(-(v/vd)^2); null = constant
  encoder:
    counts_per_rev: 16384       # counts/rev
    velocity_bandwidth: 200.0   # rad/s

# Several drives in one process (drive-emulator --nodes 1,2): an entry gives node_id and any of
# plant, drive, faults (whole sections); the rest is the top level above.
# axes:
#   - node_id: 2
#     plant: {motor: {J: 1.2, B: 6.0}}
