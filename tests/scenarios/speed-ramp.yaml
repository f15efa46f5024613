# A U with two corners and an arc: accelerations and corners (config/jobs/corners_and_curve.yaml).
scenario: speed-ramp
expect:
  min_slices: 20
  width_rms_max_mm: 0.4
  faults_absent: [ACTUATOR_FAILED, CONTROL_STALE]
