# rov-bench campaign --quick: 2 cells x 12 seeds x 2 controllers = 48 runs of 10 s, a CI-sized
# look at the tail (~1 s CPU a run: about a minute on 1 worker). Format: sitl/campaign/spec.py.
# Flown as the companion flies: the Kalman filter + delay compensation (estimator: kalman) at
# companion.yaml's loop rate (rate_hz not set: 20 Hz), over its working range: 0-0.15 s extra
# delay each way, 0-0.8 m/s of current, failed thruster none / 1 / 5, both sensor profiles.
# Measured: 26/48 failed (13 per controller; 20/24 realistic), mostly a current above ~0.4 m/s
# or a dead thruster 5; the same file on the raw samples at 200 Hz (before): 36/48.
# Through the companion's allocation at 16 V with its thruster watch: 25/48 (l1_nmpc 13, nmpc
# 12), every run feasible; no motor dead from the start was named (failure_t_s: 0).
# With the L1 on the filter's disturbance estimate and the filter tuned for model error
# (issue 22): 12/48 (6 per controller), 70 s on 2 workers.
name: quick
master_seed: 16
duration_s: 10
seeds: 12                      # random draws per grid cell, shared by every controller
controllers: [nmpc, l1_nmpc]
presets: [thrusters]           # the companion's fast path (RTI on the thrusts)
transient_s: 5                 # the start transient excluded from the release check (s)
release_error_m: 1.0           # after it, an error beyond this is a release (the pilot takes over)
axes:
  trajectory: sine
  sensors: {grid: [ideal, realistic]}
  failed_thruster: {choice: [none, none, 1, 5]}   # repeated values weigh more: half the runs intact
  failure_t_s: 0                                  # dead from the start (fixed: draws nothing)
  delay_s: {choice: [0.0, 0.05, 0.1, 0.15]}
  current_speed_m_s: {uniform: [0.0, 0.8]}
  current_direction_deg: {uniform: [0, 360]}
  model_error: {uniform: [0.0, 0.4]}
  heading_deg: {uniform: [-180, 180]}
  estimator: kalman          # the companion's filter + delay compensation, as rov-bench latency flies it
                             # (companion.yaml estimator.filter: kalman, compensate_delay: true);
                             # without this key the campaign follows companion.yaml (spec module doc)
