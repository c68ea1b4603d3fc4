# The paper's only numbers: the reduction of the mean position error (eq. 42) achieved by
# L1+NMPC over NMPC alone, in percent, from "An adaptive NMPC for ROVs trajectory tracking with
# environmental disturbances and model uncertainties", section 3.2.1 (sine; repeated in the
# conclusion) and section 3.2.2 (helix: "19.1 %, 27.3 %, 23.2 %, and 18.0 %" in the order
# current, random, waves, model; 23.3 % without disturbance). The paper gives no absolute errors.
reduction_pct:
  sine:
    none: 23.4
    current: 17.2
    random: 21.8
    waves: 22.6
    model: 19.2
  helix:
    none: 23.3
    current: 19.1
    random: 27.3
    waves: 23.2
    model: 18.0
