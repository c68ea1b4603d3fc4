# BlueROV2 Heavy: hydrodynamic model of the paper (eqs. 6-10), coefficients of its Table 3
# (taken there from Wu 2018), read as in shared/notes/paper-notes.md. SI units, body frame FRD,
# CG at the body origin. Damping and added-mass coefficients are negative by convention
# (Fossen's hydrodynamic derivatives); the loader rejects a wrong sign.
name: bluerov2_heavy

rigid_body:
  m: 11.5        # kg, Table 3 (mass)
  Ix: 0.16       # kg m^2, Table 3
  Iy: 0.16       # kg m^2, Table 3
  Iz: 0.16       # kg m^2, Table 3

added_mass:      # eq. (7): M = diag(m - Xud, m - Yvd, m - Zwd, Ix - Kpd, Iy - Mqd, Iz - Nrd)
  Xud: -5.5      # kg, Table 3 ("X_ux" in kg)
  Yvd: -12.7     # kg, Table 3
  Zwd: -14.57    # kg, Table 3
  Kpd: -0.12     # kg m^2, Table 3 ("K_pk" in kg m^2)
  Mqd: -0.12     # kg m^2, Table 3
  Nrd: -0.12     # kg m^2, Table 3

linear_damping:  # eq. (9), linear part
  Xu: -4.03      # kg/s, Table 3
  Yv: -6.22      # kg/s, Table 3
  Zw: -5.18      # kg/s, Table 3
  Kp: -0.07      # kg m^2/(s rad), Table 3
  Mq: -0.07      # kg m^2/(s rad), Table 3
  Nr: -0.07      # kg m^2/(s rad), Table 3

quadratic_damping:  # eq. (9), quadratic part
  Xuu: -18.18    # kg/m, Table 3
  Yvv: -21.66    # kg/m, Table 3 prints +21.66: sign typo (paper-notes), negative is stable
  Zww: -36.99    # kg/m, Table 3 prints +36.99: sign typo (paper-notes)
  Kpp: -1.55     # kg m^2/rad^2, Table 3
  Mqq: -1.55     # kg m^2/rad^2, Table 3
  Nrr: -1.55     # kg m^2/rad^2, Table 3

restoring:       # eq. (10)
  g: 9.81                  # m/s^2, Table 3; weight W = m g
  buoyancy_ratio: 1.0      # B / W; eq. (10) assumes neutral buoyancy B = m g
  r_b: [0.0, 0.0, -0.02]   # m, centre of buoyancy in body FRD: 2 cm above the CG (paper-notes default)
