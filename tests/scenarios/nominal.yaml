# The job as planned: 2 layers x 5 beads of 50 mm at 25 mm/s, 7 mm apart, on a busy machine:
# both CPUs kept busy by a hog at normal priority while the daemon, the cell's process and
# its camera run (issue 12). The cell must hold all of it there.
scenario: nominal
busy_cpus: 2
expect:
  marks: 210                 # 21 marks per bead (0, 2.5 ... 50 mm), each a slice or a gap
  min_slices: 200
  width_rms_max_mm: 0.15     # the beads as laid, against the target (open loop drifts nowhere here)
  height_rms_max_mm: 0.15
  # the flow brought up while the robot waits at each start (BEAD_GO): 0.33 mm on an idle
  # machine, 2.2 mm before it (the valve's lag and the hose's delay along the first 6 mm)
  width_start_max_mm: 0.6
  width_end_max_mm: 0.3
  faults_absent: [ACTUATOR_FAILED, CONTROL_STALE, CONTROL_LINK_LOST, CAMERA_TIMEOUT, CAMERA_FAILED,
                  CAMERA_PLATE_OFFSET]  # the model camera sees the plate 0.007 mm off
  # only the first tick of each bead starts from the safe value: ~0.1 s over the 10 beads on
  # an idle machine, 0.39 s seen beside the hog; a bead laid at the safe value costs 2 s
  safe_while_laying_max_s: 1.0
  corrections_absent: [fill] # a row at its planned pitch is left alone by the fill correction
