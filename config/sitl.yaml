# rov-sitl: the emulated BlueROV2 Heavy. Facts from docs/ardusub.md are cited as
# [section]. Parameter defaults (stream rates, failsafes, SERVOn_FUNCTION) live in
# config/params/ardusub-<version>.yaml, not here.
vehicle: vehicle/bluerov2_heavy.yaml   # hydrodynamics (companion.model) and thrusters (companion.thrusters)
conditions: scenarios/conditions.yaml  # --scenario NAME picks a disturbance condition from this file
physics:
  rate_hz: 400               # fixed physics step, like ArduSub's 400 Hz main loop [6]
  thruster_lag_s: 0.0        # first-order lag of each thruster's command (s); 0 = off (paper preset)
  thruster_outputs: [1, 2, 3, 4, 5, 6, 7, 8]   # servo output wired to thruster 1..8 (Navigator 1-8) [1]
start:                       # initial state; not a paper number (the companion places its reference)
  eta: [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]   # x y z (m, NED) roll pitch yaw (rad): 1 m below the surface
  nu: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]    # u v w (m/s) p q r (rad/s), body FRD
environment:
  water: fresh               # fresh | sea: density for SCALED_PRESSURE2
  density_fresh: 997.0       # kg/m^3, fresh water at 25 C
  density_sea: 1025.0        # kg/m^3, typical sea water
  gravity: 9.80665           # m/s^2 (standard gravity, as ArduPilot's GRAVITY_MSS)
  atmosphere_pa: 101325.0    # Pa at the surface
  surface_z: 0.0             # NED z of the water surface (m): depth = z - surface_z; above it the
                             # hull has no buoyancy, thrusters out of the water give nothing, and
                             # the depth sensor reads the surface
  hull_height_m: 0.254       # BlueROV2 Heavy frame height: buoyancy fades in over it at the surface
  water_temperature_c: 15.0  # SCALED_PRESSURE2.temperature
origin:                      # GLOBAL_POSITION_INT origin (ArduPilot SITL's default home, CMAC)
  lat_deg: -35.363261
  lon_deg: 149.165230
  alt_m: 0.0                 # altitude of the water surface above sea level (m)
rc_input:
  # What a channel reads without an override: 1500 on 1-8 (assumed neutral sticks) and no pulse
  # (0 us) on 9-16, as ArduSub SITL: passthrough outputs drop to 0 us after RC_OVERRIDE_TIME [8].
  radio_pwm: [1500, 1500, 1500, 1500, 1500, 1500, 1500, 1500, 0, 0, 0, 0, 0, 0, 0, 0]
  # radio: an expired override falls back to radio_pwm (ArduSub SITL, observed [8]).
  # hold: it keeps its last value (ArduPilot with no RC receiver at all; unverified on hardware [4]).
  after_override: radio
failsafe:
  # The pilot-input failsafe (FS_PILOT_INPUT / FS_PILOT_TIMEOUT): ArduSub refreshes its timer on
  # MANUAL_CONTROL and on RC_CHANNELS_OVERRIDE from the GCS sysid (GCS_MAVLINK_Sub::handle_message)
  # and checks it at 50 Hz, armed or not (Sub::failsafe_pilot_input_check) [7].
  pilot_input: vehicle       # vehicle: FS_PILOT_INPUT acts as on a vehicle; sitl: compiled out as in ArduSub SITL builds
sensors:
  latency_s: 0.0             # telemetry reports the state this long ago (s); 0 = off (paper preset)
  ekf_origin_delay_s: 0.0    # s after boot until the EKF has an origin: before it no LOCAL_POSITION_NED,
                             # no home, GUIDED/POSHOLD/AUTO/CIRCLE refused (real ArduSub SITL: ~40 s [6]);
                             # 0 for rov-demo and the real-time tests, 40 in the lockstep tests that need it
  noise:                     # standard deviations of white noise on telemetry; 0 = off (paper preset)
    attitude_rad: 0.0
    rate_rad_s: 0.0
    position_m: 0.0
    velocity_m_s: 0.0
    pressure_pa: 0.0
streams:                     # message -> stream group (GCS_MAVLink stream tables); rates from SRn_* params
  SCALED_PRESSURE2: RAW_SENS
  SYS_STATUS: EXT_STAT
  GLOBAL_POSITION_INT: POSITION
  LOCAL_POSITION_NED: POSITION
  SERVO_OUTPUT_RAW: RC_CHAN
  RC_CHANNELS: RC_CHAN
  ATTITUDE: EXTRA1
  VFR_HUD: EXTRA2
heartbeat_hz: 1.0            # HEARTBEAT at 1 Hz [5][8]
max_message_rate_hz: 400.0   # fastest rate SET_MESSAGE_INTERVAL can ask for (one per main-loop step)
network:
  listen: [tcp:127.0.0.1:5760]   # default endpoint, like ArduSub SITL's SERIAL0 [7]
  max_clients: 16            # per endpoint; further TCP connections are closed at once
  rx_bytes_per_poll: 4096    # per client and poll: a flooding client cannot stall the physics
  tx_buffer_bytes: 1048576   # per client; beyond this, messages to a slow client are dropped
  params_per_step: 16        # PARAM_VALUEs per client per physics step while answering a list
  udp_peer_timeout_s: 10.0   # a UDP client silent this long (wall clock) is forgotten
  max_lag_s: 0.25            # real time: if the physics falls this far behind, it skips ahead (and says so)
standin:                     # PD stand-in for ArduSub's controllers in non-MANUAL modes (not ArduSub's)
  attitude_kp: 2.0
  attitude_kd: 0.5
  yaw_kp: 1.0
  yaw_kd: 0.3
  depth_kp: 1.0
  depth_kd: 1.0
  position_kp: 0.5
  position_kd: 1.0
  max_angle: 0.5
  max_yaw_rate: 1.0
  surface_throttle: 0.5
  deadband: 0.05
