# ArduSub 4.7 parameter profile: the 4.5 profile with the names that changed in 4.7
# (shared/notes/ardusub-facts.md [8]: MAV_SYSID, MAV_GCS_SYSID and MAVn_* replace SYSID_THISMAV,
# SYSID_MYGCS and SR(n-1)_*). Same defaults; the companion must find either name.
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
