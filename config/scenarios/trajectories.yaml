# Reference trajectories (earth frame NED, metres, seconds). Each axis is
#   offset + rate * t + amp * fn(omega * t),  fn in {sin, cos};
# attitude reference 0 unless given (docs/paper-notes.md). eta0 is the vehicle's start pose
# [x, y, z, phi, theta, psi] for the paper's experiment; nu0 = 0.
sine:                    # eq. (33)
  x: {rate: 0.5}         # x_R = 0.5 t
  y: {rate: 0.5}         # y_R = 0.5 t
  z: {amp: 10.0, omega: 0.1, fn: sin}   # z_R = 10 sin(0.1 t)
  eta0: [1.0, 1.0, 1.0, 0.0, 0.0, 0.0]  # the paper's section 3.1 (docs/paper-notes.md)
helix:                   # eq. (34)
  x: {rate: 1.0}         # x_R = t
  y: {amp: 10.0, omega: 0.1, fn: sin}   # y_R = 10 sin(0.1 t)
  z: {amp: 10.0, omega: 0.1, fn: cos}   # z_R = 10 cos(0.1 t)
  eta0: [1.0, 1.0, 9.0, 0.0, 0.0, 0.0]  # the paper's section 3.1 (docs/paper-notes.md)
hold:                    # station keeping at the origin (placed at the engage pose by the companion)
  eta0: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
