# ArduSub 4.7 parameter profile: the 4.5 profile with the names that changed in 4.7
# (docs/ardusub.md [9]: MAV_SYSID, MAV_GCS_SYSID and MAVn_* replace SYSID_THISMAV,
# SYSID_MYGCS and SR(n-1)_*). Same defaults except those under `params:` below; the companion
# must find either name. Real 4.7 SITL has MAV1..MAV3 only; rov-sitl keeps MAV4_* for a 4th endpoint.
version: "4.7"
base: ardusub-4.5.yaml
firmware: [4, 7, 0]
rename:
  SYSID_THISMAV: MAV_SYSID
  SYSID_MYGCS: MAV_GCS_SYSID
rename_prefix:                  # link n is SRn_ in 4.5 and MAV(n+1)_ in 4.7
  SR0_: MAV1_
  SR1_: MAV2_
  SR2_: MAV3_
  SR3_: MAV4_
# Defaults that differ from the 4.5 profile, as the real ArduSub 4.7 SITL binary reports them
# (docs/ardusub.md [8]: V4.7.0-dev 90700977, sub-6dof.parm defaults; full PARAM_REQUEST_LIST
# compared against every parameter this profile lists).
params:
  ARMING_CHECK:     {type: INT32, default: 448}          # real 4.7 SITL: 448 (the 4.5 profile says 1 = all)
  ACRO_YAW_P:       {type: FLOAT, default: 3.375}        # config.h ACRO_YAW_P 3.375: MANUAL scales yaw by ACRO_YAW_P / 3.375
  SERVO10_FUNCTION: {type: INT16, default: 7}            # real 4.7 SITL: 7 (mount tilt); outputs SERVO10_TRIM in rov-sitl
