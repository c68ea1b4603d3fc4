# Controller presets: NMPC (eqs. 14-18, companion/control/nmpc.py) and L1 augmentation (eqs. 22-31,
# companion/control/l1.py), composed by companion/control/controller.py. Select with `rov-bench paper --preset`.
#
# control_dt   the control tick, s: L1 law, predictor and tau = sat(tau_b + tau_L1) run every tick.
#              0.005 s in the benches: the paper's law (l1.law: paper) settles at exp(A_s Ts) sigma,
#              at Ts = 0.005 97.5 % of a force and 95 % of a torque (at 0.05 s only 78 % / 61 %);
#              l1.law: unbiased recovers 100 % at any tick (companion/control/l1.py), as the companion's 20 Hz needs.
# nmpc.dt      the shooting interval, s; a whole multiple of control_dt. The NMPC is solved once
#              per interval and tau_b held over it, exactly the zero-order hold the OCP assumes.
# nmpc.substeps  RK4 steps per shooting interval (integration step dt / substeps).
# Q1           pose-error weight, diagonal, on [x y z phi theta psi] (m, rad).
# Q2, Rd       input and increment weights, diagonal. input_weight_units: normalised -> the
#              weight is on tau / tau_max, i.e. R = Q2 / tau_max^2 on N and N m; newton -> on N.
# input_cost   absolute: |tau|^2 (the paper); feedforward: |tau - tau_ff|^2 with tau_ff the
#              model's inverse dynamics along the reference.
# terminal     riccati: Q3 = P of the discrete algebraic Riccati equation of the RK4
#              linearisation at hover (scipy.linalg.solve_discrete_are) with Q = blkdiag(Q1, 0)
#              and R; P is also the Lyapunov solution of the LQR closed loop. none: no Q3.
# tau_max      |tau_i| <= tau_max, eqs. (35)-(36).
# state_bounds optional [lo, hi] per state by name (x y z phi theta psi u v w p q r), on every
#              node but the first.
# delta_tau    the increment form: Rd on tau_k - tau_{k-1}; dtau_max optionally bounds it.
# solver       ipopt: full convergence (the reference). max_iter, tol, max_cpu_time per solve;
#              a solve that does not converge is reported not ok and not applied.
#              rti: real-time iteration (Gauss-Newton SQP, HPIPM QP, compiled QP data cached
#              under ~/.cache/rov-companion): sqp_iterations QPs per tick (1 = RTI), up to
#              max_iter QPs on a cold start, max_cpu_time budget; no delta_tau.
# l1.A_s       diagonal of the Hurwitz predictor matrix; l1.omega_co: low-pass bandwidth, rad/s.
# l1.law       paper: the piecewise-constant law of eq. (28), which settles at exp(A_s Ts) sigma;
#              unbiased: the same predictor with a first-order hold of the measured velocity and
#              the estimate corrected by the error it did not predict (companion/control/l1.py), which
#              settles at sigma at any Ts (also at the companion's 20 Hz tick).
# inputs       wrench (default): the inputs are tau, bounded by tau_max. thrusts: the inputs are
#              the eight thrusts f (N), tau = B f (B from companion/thrust/allocation.py), bounded by
#              the T200's asymmetric limits at the battery voltage of the vehicle file (and at run
#              time the measured one; failed thrusters 0); Q2 then weighs B (f - f_ff) like the
#              wrench presets' tau - tau_ff (tau_max only normalises it), f_ff the minimum-norm
#              thrusts of tau_ff. thrust_weight: rho, 1/N^2, on the part of f - f_ff in the null
#              space of B (no wrench: it only picks among thrusts of equal wrench). thrust_rate_max: N/s per thruster (spin-up), optional.
# yaw.rate_max the yaw reference seen by the NMPC leaves the current heading at most this fast,
#              rad/s (companion/control/controller.py: govern_yaw); 0 = off. Without it a large yaw error
#              makes the plan spin at several rad/s, where the quadratic yaw damping (Nrr)
#              makes the RK4 step at dt = 0.05 s unstable and the RTI QP fails.
# yaw.hysteresis  rad beyond pi of yaw error before the measured heading is re-expressed on
#              the other branch (companion/control/controller.py: continuous_heading).

paper:
  # The published setting: N = 5, Q1 = Q2 = 20 I (eqs. 37-38), |tau| <= 50.
  # Sampling period (not given in the paper): dt = 0.2 s, a 1 s look-ahead. With N = 5 fixed the
  # look-ahead is N dt, and this cost makes the NMPC lag more the shorter it looks ahead.
  # Measured here (NMPC alone, undisturbed sine, 60 s, RK4 at 0.05 s inside each interval):
  #   dt = 0.05 s: mean error 0.34 m, 0.1 s: 0.26 m, 0.2 s: 0.17 m, 0.5 s: 0.07 m,
  # with IPOPT solves of about 28, 59, 136 and 270 ms (median, two runs per core) and one
  # failed solve at 0.5 s. The paper's figures show close tracking, so its period was long;
  # 0.2 s tracks closely while the solve stays well inside the interval and tau_b is re-planned
  # at 5 Hz; at 0.5 s the solve takes half the interval and the plan holds tau for 0.5 s.
  # Q2 units: on tau / tau_max (R = 20 / 50^2 I), see docs/paper-notes.md: on raw newtons the vehicle
  # barely moves.
  control_dt: 0.005
  nmpc:
    solver: ipopt
    N: 5
    dt: 0.2
    substeps: 4            # RK4 at 0.05 s inside each interval: at 0.2 s the angular rates
                           # (inertia 0.28 kg m^2) make RK4 inaccurate and IPOPT diverge
    Q1: [20, 20, 20, 20, 20, 20]
    Q2: [20, 20, 20, 20, 20, 20]
    input_weight_units: normalised
    input_cost: absolute
    terminal: riccati
    tau_max: [50, 50, 50, 50, 50, 50]
    delta_tau: false
    state_bounds:          # roll and pitch within +-80 deg keep T_zyx (eq. 5) away from its singularity
      phi: [-1.4, 1.4]
      theta: [-1.4, 1.4]
    max_iter: 100          # measured (100 s helix runs): median 6-8 iterations, at most 63
                           # (helix, model); the warm start's last node is the model's step
                           # (companion/control/nmpc.py, IpoptBackend): held, 2 solves hit 100
    tol: 1.0e-6
    max_cpu_time: 2.0
  l1:
    A_s: [-5, -5, -5, -10, -10, -10]
    omega_co: [2, 2, 2, 2, 2, 2]
    law: paper             # the paper preset stays the paper (eq. 28)
  yaw:
    rate_max: 0.5          # rad/s (29 deg/s): 180 deg in about 6.5 s; the vehicle's own top
                           # rate is ~4 rad/s (N 31 N m against Nrr), RK4 fails from ~5 rad/s
    hysteresis: 0.5        # rad

tracking: &tracking
  # Beyond the paper: the input cost on tau - tau_ff (tau_ff = inverse dynamics of the
  # controller's model along the reference), so that the wrench needed to follow the
  # reference is not penalised and the NMPC does not lag. N = 20, dt = 0.05 s (a 1 s look-ahead).
  # Q1's position weight is 30, not the paper's 20: the feed-forward knows no current, so the
  # plan's stiffness sets how far a current pushes the vehicle off the path. Full campaign
  # (config/campaigns/full.yaml, with the cold start's half steps): feasible runs failed NMPC
  # 15 -> 5 and L1 + NMPC 15 -> 12 of 404; paired mean error after the start, current or model
  # error, 0.291 -> 0.242 m and 0.124 -> 0.098 m (README, "Robustness campaigns").
  control_dt: 0.005
  nmpc: &tracking_nmpc
    solver: ipopt
    N: 20
    dt: 0.05
    substeps: 1
    Q1: [30, 30, 30, 20, 20, 20]
    Q2: [20, 20, 20, 20, 20, 20]
    input_weight_units: normalised
    input_cost: feedforward
    terminal: riccati
    tau_max: [50, 50, 50, 50, 50, 50]
    delta_tau: false
    state_bounds:
      phi: [-1.4, 1.4]
      theta: [-1.4, 1.4]
    max_iter: 100
    tol: 1.0e-6
    max_cpu_time: 2.0
  l1:                      # (inherited by realtime)
    A_s: [-5, -5, -5, -10, -10, -10]
    omega_co: [2, 2, 2, 2, 2, 2]
    law: unbiased          # unbiased at any tick (companion/control/l1.py)
  yaw:                     # (inherited by realtime)
    rate_max: 0.5          # rad/s, as paper
    hysteresis: 0.5        # rad

realtime:
  # The companion's fast path: the tracking OCP solved by real-time iteration, one
  # QP per NMPC interval after a converged cold start. Same N, dt, weights and limits.
  <<: *tracking
  nmpc:
    <<: *tracking_nmpc
    solver: rti
    sqp_iterations: 1
    max_iter: 20
    max_cpu_time: 0.02

thrusters:
  # The realtime fast path planning the eight thrusts instead of the wrench (issue 15): the
  # NMPC only plans what the thrusters can do (at 16 V: K 34, M 19, N 31 N m; X 129, Y 127,
  # Z 160 up / 206 down N, and the reachable set is not a box), so no allocation after it
  # changes the wrench. Same N, dt, Q1, Q2, input cost, terminal and L1 as realtime.
  <<: *tracking
  nmpc:
    <<: *tracking_nmpc
    solver: rti
    sqp_iterations: 1
    max_iter: 20
    max_cpu_time: 0.02
    inputs: thrusts
    thrust_weight: 1.0e-4  # 1/N^2, on null-space thrusts only; 1 % of Q2's 20 / 50^2 = 8e-3 N^-2
    thrust_rate_max: 1000  # N/s: a full reverse-to-forward swing (91 N at 16 V) in 0.09 s;
                           # an assumed spin-up limit (not measured here), per 0.05 s interval 50 N
