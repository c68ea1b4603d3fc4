# rov-bench campaign: 12 cells (2 trajectories x 2 sensor profiles x 3 thruster states)
# x 42 seeds x 2 controllers = 1008 runs of 10 s. Format: sitl/campaign/spec.py.
# Flown as the companion flies: the Kalman filter + delay compensation (estimator: kalman) at
# companion.yaml's loop.rate_hz (rate_hz not set: 20 Hz). Drawn over the companion's working range: 0-0.15 s extra delay each way (link.
# max_rtt 0.4 s), 0-0.8 m/s of current, failed thruster none / 1 / 5, both sensor profiles.
# Cost: ~0.7 s CPU a run (20 runs measured), the whole campaign ~12-15 min on 1 worker.
# Flown through the companion's allocation at the vehicle file's 16 V (battery_v); each row says
# whether the run was feasible (the truth vehicle's wrench within its working thrusters).
# Measured after (--only 0-1007/12, the nmpc rows): 53/84 failed, 34/64 of the feasible ones;
# before (the +-50 box, B diag(alive) B+ tau): 56/84.
# Where it breaks (a 41-run slice, --only 0-1007/25): 10/21 ideal-sensor and 15/20 realistic runs
# failed: on realistic sensors 7/8 runs with a dead vertical thruster (5) and, of the others,
# all 8 with a current above ~0.35 m/s (the 4 below pass, at delays up to 0.13 s): the filter
# loses the position under a strong current (its attitude re-initialisations reset the
# disturbance estimate), while delay alone (0-0.15 s) no longer breaks it. Before (the
# controller at 200 Hz on the raw samples, delay 0-0.08 s): 6/21 and 17/20.
name: full
master_seed: 16
duration_s: 10                 # 5 s transient + 5 s judged (most releases come at 5 s)
seeds: 42
controllers: [nmpc, l1_nmpc]
presets: [realtime]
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
