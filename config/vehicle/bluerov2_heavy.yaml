# BlueROV2 Heavy: hydrodynamic model of the paper (eqs. 6-10), coefficients of its Table 3
# (taken there from Wu 2018), read as in docs/paper-notes.md. SI units, body frame FRD,
# CG at the body origin. Damping and added-mass coefficients are negative by convention
# (Fossen's hydrodynamic derivatives); the loader rejects a wrong sign.
name: bluerov2_heavy

rigid_body:
  m: 11.5        # kg, Table 3 (mass)
  Ix: 0.16       # kg m^2, Table 3
  Iy: 0.16       # kg m^2, Table 3
  Iz: 0.16       # kg m^2, Table 3

added_mass:      # eq. (7): M = diag(m - Xud, m - Yvd, m - Zwd, Ix - Kpd, Iy - Mqd, Iz - Nrd)
  Xud: -5.5      # kg, Table 3 ("X_ux" in kg)
  Yvd: -12.7     # kg, Table 3
  Zwd: -14.57    # kg, Table 3
  Kpd: -0.12     # kg m^2, Table 3 ("K_pk" in kg m^2)
  Mqd: -0.12     # kg m^2, Table 3
  Nrd: -0.12     # kg m^2, Table 3

linear_damping:  # eq. (9), linear part
  Xu: -4.03      # kg/s, Table 3
  Yv: -6.22      # kg/s, Table 3
  Zw: -5.18      # kg/s, Table 3
  Kp: -0.07      # kg m^2/(s rad), Table 3
  Mq: -0.07      # kg m^2/(s rad), Table 3
  Nr: -0.07      # kg m^2/(s rad), Table 3

quadratic_damping:  # eq. (9), quadratic part
  Xuu: -18.18    # kg/m, Table 3
  Yvv: -21.66    # kg/m, Table 3 prints +21.66: sign typo (docs/paper-notes.md), negative is stable
  Zww: -36.99    # kg/m, Table 3 prints +36.99: sign typo (docs/paper-notes.md)
  Kpp: -1.55     # kg m^2/rad^2, Table 3
  Mqq: -1.55     # kg m^2/rad^2, Table 3
  Nrr: -1.55     # kg m^2/rad^2, Table 3

restoring:       # eq. (10)
  g: 9.81                  # m/s^2, Table 3; weight W = m g
  buoyancy_ratio: 1.0      # B / W; eq. (10) assumes neutral buoyancy B = m g
  r_b: [0.0, 0.0, -0.02]   # m, centre of buoyancy in body FRD: 2 cm above the CG (default, docs/paper-notes.md)

# Thrusters (companion.thrust.thrusters.load_thrusters): eight Blue Robotics T200 in ArduSub's
# FRAME_CONFIG 2 (VECTORED_6DOF, the Heavy). Geometry from the BlueROV2 Heavy URDF
# (Robotic-Decision-Making-Lab/blue, blue_description/description/bluerov2_heavy/urdf.xacro) as
# tabulated in docs/ardusub.md section 2; B = [d; r x d] built from it reproduces the
# signs of ArduSub's motor-factor table (libraries/AP_Motors/AP_Motors6DOF.cpp), tested.
thrusters:
  model: t200
  curve: ../thrusters/t200.yaml   # (relative to this file) T200 thrust against PWM, Blue Robotics public data (Sept. 2019)
  motors:                      # position: body FRD, m; direction: unit thrust for a positive output
    - {motor: 1, position: [0.14, 0.092, 0.0], direction: [-0.707, 0.707, 0.0]}
    - {motor: 2, position: [0.14, -0.092, 0.0], direction: [-0.707, -0.707, 0.0]}
    - {motor: 3, position: [-0.15, 0.092, 0.0], direction: [0.707, 0.707, 0.0]}
    - {motor: 4, position: [-0.15, -0.092, 0.0], direction: [0.707, -0.707, 0.0]}
    - {motor: 5, position: [0.118, 0.215, -0.064], direction: [0.0, 0.0, 1.0]}
    - {motor: 6, position: [0.118, -0.215, -0.064], direction: [0.0, 0.0, 1.0]}
    - {motor: 7, position: [-0.118, 0.215, -0.064], direction: [0.0, 0.0, 1.0]}
    - {motor: 8, position: [-0.118, -0.215, -0.064], direction: [0.0, 0.0, 1.0]}
  # MOT_1..8_DIRECTION: ArduSub's default 1. A per-vehicle calibration that Blue Robotics' parameter
  # sets never overwrite: at run time the companion reads the vehicle's own values and applies them
  # itself (ThrusterConfig.with_params), since RC passthrough bypasses ArduSub's mixer.
  motor_directions: [1, 1, 1, 1, 1, 1, 1, 1]
  failed: []                   # motor numbers the allocation must not use

battery:
  # V, picks the T200 curve (interpolated between the published 10-20 V curves) until the vehicle
  # reports its battery. Blue Robotics' 4S lithium-ion battery: 14.8 V nominal, 16.8 V full; 16 V
  # is also the voltage of Blue Robotics' headline T200 figures (docs/ardusub.md section 3).
  voltage: 16.0
  # At run time the thrust bounds follow the pack voltage ArduSub reports (BATTERY_STATUS of
  # battery 0, SYS_STATUS.voltage_battery), judged by companion.vehicle.battery: a sample outside
  # the T200 data's voltage range, missing (0, UINT16_MAX) or non-finite is ignored, and so is one
  # this far from the smoothed voltage until enough samples in a row confirm it.
  monitor:
    time_constant_s: 10.0    # s, low-pass of the samples: a sag under a thrust burst is real but brief
                             # (1 V for 1 s moves it < 0.1 V); a dive drains ~1 mV/s
    hysteresis_v: 0.15       # the bounds move once the smoothed voltage is this far from theirs
    max_jump_v: 1.5          # V from the smoothed voltage: a glitch, unless confirmed
    confirm_samples: 5       # consistent samples in a row that confirm a jump (or the first voltage)
    request_hz: 1.0          # BATTERY_STATUS asked for at this rate (SYS_STATUS streams anyway)
