# The camera delivers nothing for 1.5 s mid-job: its marks are gaps, the flow goes safe
# (no measurement for longer than 8 marks' travel), and both come back with the frames.
scenario: camera-dropout
expect:
  marks: 210
  min_slices: 170
  min_gap_marks: 5
  faults: {CAMERA_TIMEOUT: 1, CAPTURE_GAP: 1, CONTROL_STALE: 1}
  corrections: [stale, slice]
  safe_while_laying_min_s: 0.2
  safe_while_laying_max_s: 1.5   # ... and control came back (0.7 s here)
