# Two layers of five parallel straight beads: 100 mm long, 6 mm pitch, 2.5 mm layers.
# Beads run back and forth (boustrophedon) so each travel move is a short step across.
# Bead ids are integers (BEAD_START.bead_id is a RAPID num): layer * 100 + bead.
# Load it with `cellctl.link.jobs.load_job`; it is tested in tests/test_motion.py.
name: two_layers_straight
speed_mm_s: 20              # bead speed unless a bead sets its own
acceleration_mm_s2: 1000    # along the path and in corners
width_mm: 6.5               # target width: 0.5 mm overlap at a 6 mm pitch
nominal_flow: 1.0           # feed-forward set-point, in the flow actuator's unit
travel_speed_mm_s: 100
travel_lift_mm: 5
zone_mm: 1.0                # as RAPID z1
travel_zone_mm: 5.0
z0_mm: 0.0
layers:
  - height_mm: 2.5
    beads:
      - id: 101
        points: [[0, 0], [100, 0]]
      - id: 102
        points: [[100, 6], [0, 6]]
      - id: 103
        points: [[0, 12], [100, 12]]
      - id: 104
        points: [[100, 18], [0, 18]]
      - id: 105
        points: [[0, 24], [100, 24]]
  - height_mm: 2.5
    beads:
      - id: 201
        points: [[0, 0], [100, 0]]
      - id: 202
        points: [[100, 6], [0, 6]]
      - id: 203
        points: [[0, 12], [100, 12]]
      - id: 204
        points: [[100, 18], [0, 18]]
      - id: 205
        points: [[0, 24], [100, 24]]
