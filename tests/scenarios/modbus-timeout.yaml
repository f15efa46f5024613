# The valve stops answering for 20 requests mid-job: a fault, the safe value tried, and
# control resumes once it answers; measuring goes on throughout.
scenario: modbus-timeout
expect:
  marks: 210
  min_slices: 200
  faults: {ACTUATOR_FAILED: 1}
  corrections: [actuator, slice]
  width_rms_max_mm: 0.5
