# A Raspberry Pi 4's speed, as published, for rov-bench pi (sitl/bench/pi_budget.py).
# The n-body benchmark (the Computer Language Benchmarks Game's: the Sun and the four gas giants,
# symplectic Euler at dt = 0.01, energy printed before and after), 5 000 000 steps, run on a
# Raspberry Pi 4 Model B Rev 1.1 (BCM2711, 4 x Cortex-A72, 4 GB), headless, no heatsink, not
# throttled, with the "performance" governor (1.5 GHz fixed). Source: Chaitanya Mehta,
# "Performance Analysis of Languages on Raspberry Pi",
# https://chaitanyamehta.github.io/projects/performance-analysis-of-programming-languages
# The page does not give the programs, the compiler's flags or the Python version: the bench
# runs its own plain version of each (one pass over the pairs per step, no SIMD, gcc -O2) and
# says so. The "on-demand" governor gave within 1 % of these (1.759 s, 158.393 s).
board: Raspberry Pi 4 Model B (Cortex-A72, 1.5 GHz)
steps: 5000000
c_s: 1.743          # C/C++, compiled
python_s: 158.263   # Python, interpreted (CPython)
margin: 0.3         # the tick's p99 may take at most this fraction of the period (issue 26.4)
