# rov-bench campaign: 12 cells (2 trajectories x 2 sensor profiles x 3 thruster states)
# x 42 seeds x 2 controllers = 1008 runs of 10 s. Format: sitl/campaign/spec.py.
# Flown as the companion flies: the Kalman filter + delay compensation (estimator: kalman) at
# companion.yaml's loop.rate_hz (rate_hz not set: 20 Hz). Drawn over the companion's working range: 0-0.15 s extra delay each way (link.
# max_rtt 0.4 s), 0-0.8 m/s of current, failed thruster none / 1 / 5, both sensor profiles.
# Flown through the companion's allocation at the vehicle file's 16 V (battery_v), the thruster
# watch re-planning, the service's round trip; each row says whether the run was feasible (the
# truth vehicle's wrench within its working thrusters' T200 bounds).
# Measured (issue 22, 2 workers, 407 s, the engage check with its moments' phase, vertical
# twins judged as one candidate and a strong fit's lower gain bar, the twin of a vertical motor
# it names left out of the plan, the NMPC's plan first at the thrust bounds): 87/1008 failed
# (NMPC 43, L1 + NMPC 44), 30/808 of the feasible ones (NMPC 16, 96.0 % pass; L1 + NMPC 14,
# 96.5 %); before the plan first and the strong fit 95 (48 / 47) and 37 (19 / 18); twins judged
# apart 105 (54 / 51) and 42 (24 / 18); naming one only 113
# (57 / 56) and 46 (27 / 19); the check without the phase 118 (59 / 59) and 50 (29 / 21); without the
# check 143 (74 / 69) and 48 (27 / 21). Before (the +-50 box, B diag(alive) B+ tau, the one-sample
# L1 on the look-ahead state, the tight filter tuning): 690/1008 (64 % / 73 %).
name: full
master_seed: 16
duration_s: 10                 # 5 s transient + 5 s judged (most releases come at 5 s)
seeds: 42
controllers: [nmpc, l1_nmpc]
presets: [thrusters]
transient_s: 5
release_error_m: 1.0
axes:
  trajectory: {grid: [sine, helix]}
  sensors: {grid: [ideal, realistic]}
  failed_thruster: {grid: [none, 1, 5]}   # intact, a horizontal and a vertical motor dead
  failure_t_s: 0                          # dead from the start: the companion's watch seldom names it
  delay_s: {uniform: [0.0, 0.15]}         # one way, on top of the profile's: the companion's range
  current_speed_m_s: {uniform: [0.0, 0.8]}
  current_direction_deg: {uniform: [0, 360]}
  model_error: {uniform: [0.0, 0.4]}
  heading_deg: {uniform: [-180, 180]}
  estimator: kalman          # the companion's filter + delay compensation, as rov-bench latency flies it
                             # (companion.yaml estimator.filter: kalman, compensate_delay: true);
                             # without this key the campaign follows companion.yaml (spec module doc)
