# The same drift without feedback: the check that the closed-loop bound above means something.
scenario: flow-drift
open_loop: true
expect:
  marks: 210
  width_rms_min_mm: 0.35     # open loop is 0.55 mm RMS: a broken feedback would pass here and fail above
  corrections_absent: [slice]
