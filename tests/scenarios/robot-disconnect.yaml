# The robot link drops mid-job; the robot calls in again. While it is down the flow is safe.
scenario: robot-disconnect
expect:
  marks: 210
  min_slices: 150
  faults: {LINK_LOST: 1, CONTROL_LINK_LOST: 1}
  corrections: [link]        # the safe value, recorded with its cause
  safe_while_laying_min_s: 0.05  # and the valve really held it
  safe_while_laying_max_s: 1.5   # ... and control came back (0.7 s here)
