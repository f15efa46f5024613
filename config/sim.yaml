# The embedded default: the simulated cell. Every key is optional; this file shows the
# defaults so an operator can see what can be changed. Reference: docs/configuration.md
cell:
  name: sim-cell

logging:
  format: auto        # auto | console | json (auto: console on a terminal, JSON lines otherwise)
  level: info         # debug | info | warning | error

profiler:
  method: fit         # fit (sub-sample model fit) | gradient (the thesis's baseline, section 3.3.5)
  slice_mm: 2.5       # slice length along travel
  span_mm: 15.0       # half-width across travel of a frame slice when the frame has no roi
  min_points: 20
  min_bead_height_mm: 0.3
  shape: auto         # auto | parabolic | cosine | elliptical | box
  max_yaw_deg: 15.0
  fill:
    under_max: 0.25   # groove at or below 25 % of the lower crest: under (a gap or a deep groove)
    over_min: 0.90    # groove at or above 90 %: over (no groove left: plateau or ridge)
  gradient:
    kernel: sobel     # sobel | prewitt
    gaussian: true

camera:
  # Rigid correction applied after each frame's T_world_camera so that z = 0 is the substrate.
  # `cellctl calibrate plane FRAME.npz` prints the value to paste here.
  plane_correction:
    - [1.0, 0.0, 0.0, 0.0]
    - [0.0, 1.0, 0.0, 0.0]
    - [0.0, 0.0, 1.0, 0.0]
    - [0.0, 0.0, 0.0, 1.0]

robot:
  # The IRC5 calls in: the daemon is the TCP server (rapid/README.md).
  listen_host: 127.0.0.1
  listen_port: 5115
  allow: [127.0.0.1]      # robot addresses or CIDR networks; anything else is refused (a fault)
  hello_timeout_s: 2.0
  receive_timeout_s: 1.5  # silence this long: the session is dropped as stalled (> the robot's 1 s frame wait)
  heartbeat_s: 0.25
  max_frame_rate_hz: 5000.0
  gap_s: 0.05             # a pause in the pose stream this long counts as a gap
  history_s: 30.0
  record: null            # cellctl run: append every robot message to this JSON-lines file
