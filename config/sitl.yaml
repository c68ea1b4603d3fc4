# rov-sitl: the emulated BlueROV2 Heavy. Facts from docs/ardusub.md are cited as
# [section]. Parameter defaults (stream rates, failsafes, SERVOn_FUNCTION) live in
# config/params/ardusub-<version>.yaml, not here.
vehicle: vehicle/bluerov2_heavy.yaml   # hydrodynamics (companion.model) and thrusters (companion.thrust.thrusters)
conditions: scenarios/conditions.yaml  # --scenario NAME picks a disturbance condition from this file
physics:
  rate_hz: 400               # fixed physics step, like ArduSub's 400 Hz main loop [6]
  thruster_lag_s: 0.0        # first-order lag of each thruster's command (s); 0 = off (paper preset)
  thruster_outputs: [1, 2, 3, 4, 5, 6, 7, 8]   # servo output wired to thruster 1..8 (Navigator 1-8) [1]
vehicle_setup:                 # parameters the README's vehicle setup changes from ArduSub's defaults
                               # (config/params/): the emulated Heavy is one set up for the companion
  RC_OVERRIDE_TIME: 1.0        # s (default 3): companion/vehicle/preflight.py refuses more than output.max_override_time
  SCR_ENABLE: 1                # (default 0) with the reboot guard installed: a boot gives Motor1..8 back (docs/reboot.md)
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
  profile: ideal             # sensor profile used unless rov-sitl --sensors NAME / Emulator(sensors=NAME)
  profiles:                  # named sensor models, added to the keys above; all seeded by --seed and
                             # in simulated time (deterministic in lockstep). A missing key is 0 (off).
    ideal: {}                # perfect telemetry, instant thrusters: the paper benches (adds nothing)
    realistic:               # a BlueROV2 Heavy with a DVL, through ArduSub's EKF, a tether and a router.
                             # Values are assumptions of the right order, not measurements (issue 14):
      position:              # LOCAL_POSITION_NED / GLOBAL_POSITION_INT x, y and velocity: DVL-like fixes
        rate_hz: 5.0         # fixes per second (DVLs: ~4-15 Hz); held between fixes at the stream rate
                             # (ArduSub's EKF would predict between them: holding is the harsher choice)
        noise_m: 0.01        # white noise of each fix, per horizontal axis (std)
        drift_m_sqrt_s: 0.005  # random walk of the fixes (dead reckoning): ~4 cm after 1 min, ~12 cm after 10
        velocity_noise_m_s: 0.01   # white noise of each velocity fix, per axis (std)
        dropout_per_s: 0.02  # DVL dropouts (lost bottom lock) start as a Poisson process: ~1 per 50 s
        dropout_mean_s: 2.0  # exponential length; no fix meanwhile
        dropout: hold        # hold: the last fix is reported (the EKF dead-reckons on); silent: no
                             # LOCAL_POSITION_NED (ArduSub once position aiding has timed out)
      attitude:              # ATTITUDE white noise (std), IMU / AHRS level
        angle_noise_rad: 0.003   # ~0.2 deg
        rate_noise_rad_s: 0.005  # ~0.3 deg/s
      depth:
        noise_m: 0.005       # pressure-sensor (Bar30) depth noise (std): z, altitudes and SCALED_PRESSURE2
      link:                  # tether + mavlink-router, one way; streamed telemetry is sent late
        telemetry_latency_s: 0.03  # (command replies, parameters and statustexts are not delayed)
        command_latency_s: 0.03    # RC_CHANNELS_OVERRIDE / MANUAL_CONTROL applied this late
        jitter_s: 0.01       # plus U(0, jitter_s) per message; order kept (FIFO)
      thrusters:
        # first-order lag of the T200 thrust (replaces physics.thruster_lag_s). Not in Blue Robotics'
        # data (config/thrusters/t200_performance.csv is static). Assumed 0.1 s: a Blue Robotics
        # forum user measured ~110 ms (+-10 ms) from a 1500->1700 us step until a Basic ESC's output
        # changed (discuss.bluerobotics.com, "Response time and minimum rotation speed for T200 with
        # Basic ESC"); no published thrust step response was found. Low confidence.
        time_constant_s: 0.1
battery:                     # the emulated pack (sitl/world/battery.py): its terminal voltage drives the
                             # T200 curve of the truth plant and is what SYS_STATUS / BATTERY_STATUS report
  full_v: 16.8               # V open-circuit when full: Blue Robotics' 4S lithium-ion battery (4 x 4.2 V)
  empty_v: 13.0              # V open-circuit when empty (4 x 3.25 V); linear in between (no knee modelled)
  capacity_ah: 18.0          # Blue Robotics' 14.8 V 18 Ah lithium-ion battery
  internal_resistance_ohm: 0.02  # assumed: 4S6P of 3 Ah 18650 cells at ~30 mOhm each (4 x 30 / 6)
  hotel_current_a: 1.0       # assumed: Raspberry Pi, Navigator, camera (~16 W); the thrusters add the
                             # T200 data's current_a (config/thrusters/t200_performance.csv) at the pack's voltage
  charge: 1.0                # state of charge at boot (0..1): 1 = full
streams:                     # message -> stream group (GCS_MAVLink stream tables); rates from SRn_* params
  SCALED_PRESSURE2: RAW_SENS
  SYS_STATUS: EXT_STAT
  MISSION_CURRENT: EXT_STAT   # ArduSub 4.7 SITL: 2 Hz, with SYS_STATUS (observed)
  GLOBAL_POSITION_INT: POSITION
  LOCAL_POSITION_NED: POSITION
  SERVO_OUTPUT_RAW: RC_CHAN
  RC_CHANNELS: RC_CHAN
  ATTITUDE: EXTRA1
  VFR_HUD: EXTRA2
  BATTERY_STATUS: EXTRA3      # GCS_MAVLINK's STREAM_EXTRA3 (battery 0 only is emulated)
heartbeat_hz: 1.0            # HEARTBEAT at 1 Hz [5][8]
reboot_s: 2.0                # s from a reboot command to the first message of the new boot: silent, thrusters
                             # stopped, commands unheard, time_boot_ms from 0, stream requests forgotten
                             # (ArduSub 4.7 SITL: the link back 1.74-2.07 s after the reboot, docs/reboot.md)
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
