# The paper's simulation (Section 6, Table I): true plant, a-priori estimates, reference.
# Units are the paper's: torque is expressed as current (eq. 4 divides by k_m), so "A" below
# means "torque per torque constant".
duration: 10.0            # s
mode: sampled             # sampled | continuous
control_rate_hz: 1000.0   # Hz, sampled mode only
controller: sarc          # sarc | pd
preset: default           # default | paper (safeguards off)

plant:
  rate_hz: 20000.0        # Hz, plant integration and drive velocity tracker
  current_limit: 40.0     # A, drive clamp (the paper's peak is about 25)
  motor:
    J: 2.0                # A s^2/rad
    B: 10.0               # A s/rad
    friction:
      tau_st: 1.5         # A, Coulomb / breakaway
      k_vis: 7.5          # A s/rad
      tau_e: 0.4          # A, Stribeck dip
      T0: 10.0            # s/rad
      beta: [0.35, 0.0, 0.5]   # A, 1/rad, rad: beta1 sin(beta2 q + beta3)
      hysteresis:
        enabled: false      # true: tau_e, T0 differ while decelerating
      model:
        kind: static        # static: the map above | lugre: dynamic friction whose steady
                            # state is the map (sarc-sim --friction lugre), with:
        # sigma0: 1000.0      # A/rad, bristle stiffness (presliding 4 counts at breakaway)
        # sigma1: 45.0        # A s/rad, bristle damping
        # sigma1_velocity: 0.03   # rad/s, sigma1 fades as exp(-(v/vd)^2); null = constant
  encoder:
    counts_per_rev: 16384       # counts/rev
    velocity_bandwidth: 200.0   # rad/s, drive-side type-3 tracking loop

sarc:
  lam: 4.0                # 1/s
  K_D: 2.5                # A s/rad  (K_D r = 2.5 e' + 10 e: the PD gains of Fig. 3)
  K_T: 2.5                # -
  a: 10.0                 # s/rad
  b: 5.0                  # 1/rad
  Omega1: [20.0, 200.0, 200.0]          # J^, (B+k)^, tau_st^ adaptation gains
  Omega2: [5.0, 50.0, 500.0, 5000.0]    # Psi^ adaptation gains
  k_tau: 10.0             # A s/rad
  tau_e_hat: 0.35         # A
  T0_hat: 30.0            # s/rad
  current_limit: 40.0     # A
  initial:
    J: 1.0                # A s^2/rad
    B_plus_kvis: 25.0     # A s/rad (B^ 20 + k_vis^ 5)
    tau_st: 1.0           # A
    Psi: [0.0, 0.0, 0.0, 0.0]  # A, A, A s/rad, A s^2/rad^2 (rho^ = X Psi^)

pd:
  kp: 10.0                # A/rad
  kd: 2.5                 # A s/rad
  current_limit: 40.0     # A

trajectory:
  kind: cosine            # qd = 0.2 cos(5 t) - 0.2
  amplitude: 0.2          # rad
  omega: 5.0              # rad/s
  offset: -0.2            # rad
