# rov-companion service configuration. On the vehicle this file lives in /etc/rov-companion/.
# Facts cited from docs/ardusub.md (section numbers in brackets).
vehicle: vehicle/bluerov2_heavy.yaml     # model + thrusters, relative to the config folder
link:
  connect: tcp:127.0.0.1:5777   # BlueOS mavlink-router internal TCP server [7]; rov-sitl: tcp:127.0.0.1:5760
  source_system: 255            # ArduSub obeys overrides only from SYSID_MYGCS (default 255) [4]
  source_component: 191         # MAV_COMP_ID_ONBOARD_COMPUTER
  target_system: 1              # SYSID_THISMAV default [5]
  target_component: 1
  heartbeat_timeout: 3.5        # s without a vehicle HEARTBEAT (1 Hz [8]) = link lost; > 3 periods so one
                                # lost heartbeat is not a loss (a dead link is caught by stale_after first)
  reconnect_period: 2.0         # s between reconnect attempts
  signing_key: null             # MAVLink 2 signing key file (mode 600), e.g. /etc/rov-companion/signing.key; null = off
  max_rtt: 0.4                  # s: round trip measured with TIMESYNC (median of the last 9) above which the
                                # companion releases ("link latency") and refuses to engage: commands land late.
                                # rov-bench latency: stable with the filter and compensation up to 150 ms each
                                # way (a 350 ms round trip as measured: + one 50 ms tick), not at 200 ms
  max_delay: 0.175              # s one way: half the round trip seen within ticks from the vehicle's own stamps
                                # (ATTITUDE / LOCAL_POSITION_NED arrival - time_boot_ms) and its reports of our
                                # overrides (RC_CHANNELS, SERVO_OUTPUT_RAW), above which the companion releases
                                # ("link latency") and refuses to engage; below it the filter and the L1 follow the
                                # measured delay at once (docs/link-delay.md). rov-bench l1-delay: the loop loses
                                # stability at 190 ms each way in surge with a 40 % lighter truth; rov-bench latency
                                # flies 150 ms each way, not 200 ms
  delay_window: 0.25            # s of samples whose median is the sample way (robust to jitter and loss)
  topside: required             # required: engage only while the topside GCS (another component of system 255,
                                # e.g. QGroundControl 255/190) is heard; a topside lost for FS_GCS_TIMEOUT releases and
                                # the companion goes quiet so that ArduSub's GCS failsafe acts [4.4].
                                # optional: missions without a topside (opt-in: nobody can take over from the surface)
telemetry:
  attitude_hz: 50               # ATTITUDE rate requested with SET_MESSAGE_INTERVAL [6]
  position_hz: 50               # LOCAL_POSITION_NED rate requested [6]
  servo_hz: 10                  # SERVO_OUTPUT_RAW: what reaches each thruster, checked against what was
                                # sent (companion/safety/takeover.py; RC_CHANNELS at loop.rate_hz shows every override)
  output_latency: 0.25          # s: command -> vehicle -> report allowed before an output counts as not following
  stale_after: 0.3              # s: a source older than this releases control
  fix_stale_after: 10           # s: a DVL fix held longer while moving (ArduSub repeating the last x, y and
                                # velocity: lost bottom lock) releases, or refuses to engage; the filter
                                # dead-reckons through shorter ones (held at rest, under 1 cm/s, it never ages)
loop:
  rate_hz: 20                   # control rate (the default; rov-bench loop justifies more)
  stall_after: 0.25             # s between two ticks while engaged = the companion stalled: neutral, release
output:
  mode: passthrough             # passthrough (SERVO1..8 -> RCIN9..16, channels 9-16), script (the output script,
                                # companion/vehicle/lua/rov_output.lua: ArduSub 4.5 with the joystick on,
                                # docs/script-output.md) or mixer (channels 1-6)
  neutral_ticks: 3              # neutral frames sent before the SERVO functions are restored
  param_timeout: 2.0            # s to see PARAM_VALUE confirm a SERVOn_FUNCTION change
  release_mode: MANUAL          # after a fault or stop, switch to this before ArduSub gets the motors
                                # back (GUIDED would fly to its stale target; MANUAL without sticks is neutral)
  max_override_time: 1.0        # s: preflight refuses a longer RC_OVERRIDE_TIME (ArduSub's default is 3): the
                                # vehicle holds the last override that long if the companion dies [4.1]
                                # (with the script: the longest ROVOUT_TIMEOUT)
engage:
  mode: GUIDED                  # the pilot engages the companion by selecting this ArduSub mode [5]
  thruster_check_s: 3.0         # s after the mission starts: thrusts that cancel on a working vehicle (null
                                # space of the allocation) find a thruster dead before engage within ~1.5 s
                                # (companion/thrust/check.py); 0 = no check
  thruster_check_n: 10.0        # N per thruster at most (less near a thrust bound)
limits:
  max_depth: 100.0              # m (z down), BlueROV2 rated depth; release below this
  min_depth: -0.5               # m: release if the vehicle is more than 0.5 m above the surface datum
  max_radius: 200.0             # m horizontal distance from the engage point
  max_tilt: 1.0                 # rad roll or pitch
  margin: 0.5                   # m: before engage the whole mission must stay this far inside the depth
                                # limits (surface or min_depth, max_depth) and max_radius (companion/mission/check.py)
  wrench_fraction: 0.8          # of each axis' thruster wrench the mission's feed-forward (inverse dynamics
                                # along the reference, no current) may need; the rest is left to the feedback
mission:
  trajectory: sine              # sine | helix | hold | waypoints (config/scenarios/trajectories.yaml) |
                                # autopilot (the mission uploaded to ArduSub from QGroundControl or Cockpit) |
                                # lawnmower (the survey below); autopilot and lawnmower start from the engage pose
  placement: relative           # relative: the trajectory's t=0 point and heading are the pose at engage
                                # (rotated by the engage yaw); absolute: as written, after an approach
  duration: 100.0               # s of trajectory, then hold its last point
  fit: refuse                   # a mission leaving the depth envelope (limits + margin) at engage: refuse
                                # (one line saying what to change) | shift (relative missions: moved down or
                                # up just enough, reached by an approach at approach.speed; logged)
  waypoints:                    # used when trajectory = waypoints (relative to the engage pose if relative)
    - {p: [0.0, 0.0, 0.0]}
    - {p: [2.0, 0.0, 0.0], speed: 0.3}
    - {p: [2.0, 2.0, 1.0], speed: 0.3}
  approach:                     # absolute placement: first a straight line from the engage pose to the
                                # trajectory's start (min-jerk: starts and ends at rest), then the trajectory
    speed: 0.25                 # m/s, peak speed along the line
    yaw_rate: 0.3               # rad/s, peak yaw rate turning (the short way) to the trajectory's heading;
                                # below controller.yaml yaw.rate_max so that the limiter does not cut it
                                # (autopilot and lawnmower turns too)
  autopilot:                    # trajectories autopilot and lawnmower (companion/mission/autopilot.py): a smooth timed
                                # path through the items, within what the thrusters give at that speed
    speed: 0.3                  # m/s until a DO_CHANGE_SPEED (never more than the thrusters give)
    accel: 0.2                  # m/s^2 at most along and across the path (never more than the thrusters give)
    radius: 0.5                 # m: a waypoint's acceptance radius when the item gives none (ArduSub keeps
                                # none: a downloaded NAV_WAYPOINT's param2 is always 0)
    at_end: hold                # hold: hold the last point until the pilot takes over; release: release to the
                                # pilot at the end (STANDBY, "mission complete"); a NAV_LOITER_UNLIM always holds
  lawnmower:                    # trajectory lawnmower (companion/mission/survey.py): lines from the engage point
    length: 10.0                # m along each line
    width: 6.0                  # m across the lines, to the right of the heading
    spacing: 2.0                # m between lines
    heading: null               # deg of the lines (NED, 0 = north); null: the heading at engage
    depth: null                 # m (z down); null: the depth at engage
controller:
  file: controller.yaml         # NMPC + L1 presets
  preset: thrusters             # RTI planning the eight thrusts within what they give (battery, dead motors); "realtime" = the wrench in the paper's box
  l1: true
  max_failed_solves: 3          # consecutive failed solves bridged by the shifted previous plan, then release
web:                            # the companion's own web page (companion/web), also on the GCS through BlueOS
  enabled: true                 # false: no page (the service flies the same)
  host: 127.0.0.1               # 127.0.0.1: reachable from this machine only (BlueOS's proxy, an SSH tunnel);
                                # 0.0.0.0: from the tether's network too (the BlueOS extension: BlueOS finds
                                # the page only on 0.0.0.0), then also follow it in systemd's IPAddressAllow
  port: 8420                    # TCP port of the page and its API (/docs, /openapi.json)
  token: null                   # changing the mission or a setting from the page needs this token (>= 16
                                # characters; null: no changes from the page). Release never needs it
estimator:
  filter: kalman                # none: the gated samples as they are (companion/estimation/gates.py); kalman: a Kalman
                                # filter on the vehicle model behind the same gates (companion/estimation/kalman.py):
                                # each sample fused at its own time, velocities between 5 Hz DVL fixes
  compensate_delay: true        # true: the controller starts from the state predicted over the telemetry ->
                                # actuation delay (half the TIMESYNC round trip + half a control period)
  velocity_check: false         # true: also check the horizontal position's change against the integral of its
                                # velocity over 20 s (companion/estimation/crosscheck.py). Off: on ArduSub 4.7
                                # SITL the EKF's position moves 0.7-0.8 m per 20 s more than its velocity while
                                # holding, the size of the slow spoof the check is for. The depth check is always on
  # kalman:                     # filter tuning (companion.estimation.kalman.KalmanTuning; defaults shown), once the
  #                             # loader accepts the key:
  #   accel_noise: 0.3          # m/s^2/sqrt(Hz): white linear acceleration the model misses
  #   alpha_noise: 0.3          # rad/s^2/sqrt(Hz): white angular acceleration
  #   force_walk: 10.0          # N/sqrt(s): random walk of the disturbance forces (current, model error:
  #                             # the L1's sigma; the filter estimates it slowly, the L1 fast)
  #   torque_walk: 2.0          # N m/sqrt(s): the same for torques (the current's Munk moments)
  #   unknown_force_walk: 50.0  # N/sqrt(s) while the applied wrench is unknown (the pilot flies)
  #   unknown_torque_walk: 5.0  # N m/sqrt(s)
  #   angle_std: 0.005          # rad: ATTITUDE roll, pitch, yaw noise (std)
  #   rate_std: 0.01            # rad/s: ATTITUDE p, q, r
  #   position_std: 0.02        # m: LOCAL_POSITION_NED x, y (DVL fix noise, drift, timing)
  #   depth_std: 0.01           # m: LOCAL_POSITION_NED z (pressure sensor)
  #   velocity_std: 0.02        # m/s: LOCAL_POSITION_NED vx, vy, vz
  #   actuator_lag: 0.1         # s: first-order lag of the thrust (T200 ~0.1 s); 0 = instantaneous
  #   timing_std: 0.01          # s: uncertainty of when a wrench change acts (latency jitter, clock offset)
  #   gate_probability: 0.9999  # chi-square innovation gate per block (angles, rates, position, velocity)
  #   reinit_after: 5           # consecutive rejected samples re-initialise a source, only while not engaged
  #   history: 1.0              # s of posteriors kept to fuse late samples at their own time
  #   max_step: 0.02            # s: longest RK4 step of the prediction
