# Half the flow for 2 s, a third of the way in. The issue's target: back within 0.2 mm of the
# target width in <= 1 s. So on the beads laid through the clog, leaving out the second after
# its onset and after its clearing, the width stays within 0.2 mm RMS (0.08-0.09 here); the
# whole job's RMS carries the transients, and the layer above the extra width of its height
# correction over the low spot.
scenario: clog
expect:
  marks: 210
  min_slices: 200
  width_rms_settled_max_mm: 0.2
  faults_absent: [ACTUATOR_FAILED, CONTROL_STALE]
  corrections: [slice]
