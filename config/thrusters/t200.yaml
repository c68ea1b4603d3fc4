# Blue Robotics T200 thruster: thrust against ESC pulse width at several supply voltages.
# Source: Blue Robotics, "T200 Public Performance Data 10-20V, September 2019" (public spreadsheet),
# as converted in the project's shared data (t200_performance.csv there, 4 significant digits);
# copied here trimmed to the columns the companion and the emulator use (voltage, PWM, force,
# current), because the shared folder is not on the vehicle. Force in kgf, negative = reverse;
# 1 kgf = 9.80665 N; current in A, drawn by one thruster (the emulator's battery drains with it).
# Read by companion.thrust.thrusters.T200Curve.load(voltage).
name: t200
data: t200_performance.csv   # relative to this file: columns voltage_v, pwm_us, force_kgf, current_a
pwm_min: 1100                # us, lowest pulse in the data (= ArduSub MOT_PWM_MIN default)
pwm_max: 1900                # us, highest pulse in the data (= ArduSub MOT_PWM_MAX default)
pwm_neutral: 1500            # us, stopped (the data's zero band contains it)
