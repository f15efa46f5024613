# The process gain falls 30 % over the job: open loop the beads are laid >= 0.35 mm RMS off
# (tests/test_process.py, the disturbance without feedback), so this bound means something.
scenario: flow-drift
expect:
  marks: 210
  min_slices: 200
  width_rms_max_mm: 0.25     # closed loop 0.04-0.05 here; the bound leaves room for a loaded machine
  faults_absent: [ACTUATOR_FAILED, CONTROL_STALE]
  corrections: [slice]       # the gain estimate moved, and every move is in the store
