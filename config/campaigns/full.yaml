# rov-bench campaign: 12 cells (2 trajectories x 2 sensor profiles x 3 thruster states)
# x 42 seeds x 2 controllers = 1008 runs of 10 s. Format: sitl/campaign/spec.py.
# Tuned so that it shows where things break (issue 16): one lever per grid axis, the rest drawn
# over a range the companion is meant to fly in. Measured edges (10 s runs, no current, no model
# error, no failed thruster): extra delay breaks the NMPC's roll/pitch (tilt release in the first
# second) from ~0.08 s on ideal sensors and ~0.02-0.06 s on the realistic profile (which already
# has 0.03 s each way, 5 Hz DVL fixes and 0.1 s thruster lag); a dead vertical thruster (5) alone
# sits at the 1 m release line, a dead horizontal one (1) costs little. On a 40-run slice
# (--only 0-1007/25, 12 s runs) 7/21 ideal-sensor runs failed and 17/20 realistic ones: the
# realistic profile, not the other axes, is where this controller breaks (tilts of ~0.8 rad
# even in runs that pass).
name: full
master_seed: 16
duration_s: 10                 # 5 s transient + 5 s judged (most releases come at 5 s); ~1.1 s CPU a run
seeds: 42
controllers: [nmpc, l1_nmpc]
presets: [realtime]
transient_s: 5
release_error_m: 1.0
axes:
  trajectory: {grid: [sine, helix]}
  sensors: {grid: [ideal, realistic]}
  failed_thruster: {grid: [none, 1, 5]}   # intact, a horizontal and a vertical motor dead (not told)
  delay_s: {uniform: [0.0, 0.08]}         # one way, on top of the profile's; the edge lies inside
  current_speed_m_s: {uniform: [0.0, 0.8]}
  current_direction_deg: {uniform: [0, 360]}
  model_error: {uniform: [0.0, 0.4]}
  heading_deg: {uniform: [-180, 180]}
