# Environmental conditions of section 3.1. A disturbance is a water velocity v_c in the earth
# frame (m/s) acting through the relative velocity (docs/paper-notes.md). 'model' is the
# model-uncertainty condition: no current, the controller's model at a fraction of the truth.
none:
  kind: none
current:                 # eq. (40): constant ocean current
  kind: current
  velocity: [0.3, 0.1, 0.1]
random:                  # eq. (39): v_c = gain * U(0,1), drawn anew every physics step, seeded
  kind: random
  gain: [0.1, 0.3, 0.4]
waves:                   # eq. (41), as printed: per axis sum of amp * sin(omega t)
  kind: waves
  components:
    - {axis: 0, amp: 0.2, omega: 5.0}
    - {axis: 0, amp: 0.1, omega: 10.0}
    - {axis: 1, amp: 0.1, omega: 5.0}
    - {axis: 1, amp: 0.1, omega: 5.0}
    - {axis: 2, amp: 0.1, omega: 5.0}
model:                   # section 3.1: controller model parameters at 80 % of the true values
  kind: none
  controller_model_scale: 0.8
