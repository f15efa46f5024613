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
  sensor:             # the depth camera's correction of a frame slice (docs/profiler.md); fit it
    width:            # with `cellctl calibrate beads`; these defaults change nothing
      offset_mm: 0.0  # q = offset + gain q_measured + across sin^2(baseline, bead) + distance (d/100 mm - 1)
      gain: 1.0
      across_mm: 0.0
      distance_mm: 0.0
    height:
      offset_mm: 0.0
      gain: 1.0
      across_mm: 0.0
      distance_mm: 0.0
    area:             # the area's own correction (reference beads with area_mm2); else it follows width x height
      offset_mm2: 0.0
      gain: 1.0
    smear_px: 2.5     # px the camera smears depth across a step; a later layer's fit skips the flank that close to a gap below
    noise_mm: 0.0     # the camera's depth noise of one point (calibrate beads measures it): a later layer's slice assumes at least this

camera:
  driver: fake          # fake (the simulated camera) | realsense (needs pip install 'cellctl[realsense]')
  model: d405           # d405 | sr300
  width: 848
  height: 480
  fps: 90.0
  depth_units_m: 0.0001 # metres per depth unit (the D405's default 0.1 mm)
  read_timeout_s: 1.0   # no frame for this long: a camera fault
  mount:                # T_tool_camera, the thesis's equation 3.1 (docs/capture.md)
    translation_mm: [0.0, 0.0, -95.0]   # camera origin in the tool frame (tool z points out of the nozzle); why 95 mm: docs/capture.md
    rotation_deg: [0.0, 0.0, 90.0]      # extrinsic x, y, z rotations; 90: the stereo baseline along the job's beads (docs/capture.md)
  fake:                 # camera.driver: fake only; null takes the camera model's preset
    noise_mm_at_100mm: null
    edge_blur_px: null
    shadow_side: null
    dropout: null
    drop_frames: 0.0          # fraction of frames lost (fault injection)
    timestamp_jitter_ms: 0.1  # error of the exposure stamp, RMS
    realtime: true            # false: render as fast as possible (tests)
    raster_mm: 0.1            # height-map cell of the simulated scene
    mount_error_mm: [0.0, 0.0, 0.0]   # the simulated camera's true mount, off camera.mount by this
    mount_error_deg: [0.0, 0.0, 0.0]  # (what `cellctl calibrate plane` finds and corrects)
    seed: 0
    render_process: false     # true: render in a worker process (cellctl simulate turns it on)
    render_priority: normal   # idle: the worker renders only on spare CPU (the latency benchmark)
    sensor: model             # model: exact render + sensor model; stereo: IR pair + StereoSGBM
    stereo_block: 5           # stereo: matcher block, 5 or 7 px
    stereo_near_m: 0.07       # stereo: depth range the matcher searches (from the D405's min-Z)
    stereo_far_m: 0.20
    stereo_texture_mm: 0.4    # stereo: surface texture feature size
    stereo_ir_noise: 2.0      # stereo: IR image noise, grey levels RMS
    stereo_subpixel: refined  # stereo: below a pixel: refined (one Lucas-Kanade step) or sgbm (the matcher's own)
  realsense:            # camera.driver: realsense only (docs/realsense.md)
    serial: null
    visual_preset: null
    exposure_us: null   # null: auto exposure
    laser_power: null
    emitter_enabled: null
    global_time: true
  # Rigid correction applied after each frame's T_world_camera so that z = 0 is the substrate.
  # `cellctl calibrate plane FRAME.npz` prints the value to paste here.
  plane_correction:
    - [1.0, 0.0, 0.0, 0.0]
    - [0.0, 1.0, 0.0, 0.0]
    - [0.0, 0.0, 1.0, 0.0]
    - [0.0, 0.0, 0.0, 1.0]
  # Layer 0's slices see the plate beside each bead; further than this (mm) from where the
  # robot's path puts it, CAMERA_PLATE_OFFSET says to run `cellctl calibrate plane` (the
  # layer-to-layer correction reads every layer that much off). 0: not checked.
  plate_tolerance_mm: 0.02

capture:
  spacing_mm: 2.5             # one slice at every 2.5 mm of arc length along a bead
  behind_min_mm: 8.0          # measured once the nozzle is this far past the mark
  behind_max_mm: 25.0         # further past, unmeasured: a gap (with its length)
  end_clearance_mm: 4.0       # a bead's last marks: measured once the nozzle tip is this far (it lifts off)
  max_tool_speed_mm_s: 100.0  # checked at start: window >= this x frame period
  pose_wait_s: 0.05           # a frame waits this long for poses covering its exposure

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
  egm:                    # ABB EGM position streaming, UDP (docs/egm.md; rapid/CellctlEgm.sys)
    enabled: false        # true: the controller's EGM poses replace the socket's while live
    listen_host: 127.0.0.1
    port: 6510            # the UdpUc transmission protocol's remote port on the controller
    allow: [127.0.0.1]    # controller addresses or CIDR networks; others' datagrams are dropped
    stale_s: 0.1          # no EGM pose this long within a job: a fault, the socket's poses used

actuator:
  # The flow actuator (docs/actuators.md). fake: the simulated valve, in-process.
  driver: fake            # fake | modbus-tcp | modbus-rtu | ultimus
  host: 127.0.0.1         # modbus-tcp
  port: 5020              # modbus-tcp (cellctl fake valve listens on 5020)
  device: /dev/ttyUSB0    # modbus-rtu, ultimus
  baudrate: 19200
  parity: E               # modbus-rtu
  stopbits: 1             # modbus-rtu
  unit_id: 1
  register: 0             # 0-based holding register of the setpoint
  counts_per_unit: 1000.0 # 0-6 bar on 0-6000 counts
  offset_counts: 0.0
  signed: false
  min: 0.0
  max: 6.0
  safe_value: 0.0
  unit: bar
  timeout_s: 0.5
  retries: 1
  heartbeat_register: null  # a watchdog register, written every heartbeat_s
  heartbeat_s: 0.2
  lag_s: 0.15             # valve + hose first-order time constant
  dead_time_s: 0.05       # valve to nozzle transport delay

store:
  path: cellctl-runs.sqlite   # the run database (relative: the working directory)
  durable: false              # true: fsync every slice (power-cut safe, a few ms each)

control:
  enabled: true               # false: feedforward only (open loop); slices are still kept
  nominal_speed_mm_s: 25.0    # the tool speed the program's nominal_flow is meant for
  rate_hz: 100.0              # controller ticks per second (a usable slice ticks it at once)
  stale_slices: 8             # no usable slice for this many marks while laying: safe value
  stale_min_s: 1.0            # ... but never sooner than this
  slew_per_s: 50.0            # largest setpoint change per second (actuator units)
  start_wait: true            # the robot waits at each bead's start for BEAD_GO ...
  start_ready: 0.9            # ... sent when this share of the flow reaches the nozzle ...
  start_max_wait_s: 0.5       # ... or this long after BEAD_START at the latest
  start_go_lead_s: 0.01       # the robot's reaction to BEAD_GO
  retract_s: 0.0              # after BEAD_END hold retract_level this long (0: off) ...
  retract_level: 0.0          # ... a suck-back, within actuator.min..max
  plan_ahead: true            # with the job's plan, the feedforward reads the speed planned ahead (corners)
  plan_job: null              # the job file the robot runs (cellctl simulate gives the daemon its own)
  layer_to_layer: true        # iterative learning on height, layer n -> layer n+1
  layer_from_map: true        # ... read from the as-built map of the layer below, where there is one
  map_under_weight: 1.0       # ... a millimetre under the design counts this much more than one over (2-4: stock to machine)
  own_area: true              # beside a neighbour: the bead's own section (after minus before), not the profiler's
  fill_correction: true       # a gap or crowding beside the bead before: the section changed there
  fill_pitch_mm: null         # the planned distance between neighbours (null: learned from the beads)
  fill_max_scale: 1.6         # the most the fill correction widens a section

service:
  control_socket: cellctl.sock  # `cellctl status` asks here (Unix socket, 0660; relative: the working directory)

asbuilt:
  # Every frame fused into a height map per layer (docs/asbuilt.md; cellctl asbuilt RUN).
  enabled: false          # true: a worker process fuses every frame (off until it has been
                          # through the stress runs; benchmarks/asbuilt_map.py turns it on)
  cell_mm: 0.5
  extent_mm: 500.0        # the grid's side, centred where the job began
  stride: 1               # every pixel: 2 aliases on a 0.5 mm grid
  average_frames: 20      # a cell averages its last looks; a bead laid on it replaces the old
  edge_slope: 2.0         # a pixel this x its footprint off both neighbours hangs across a drop
  edge_weight: 0.05       # ... and weighs this (the camera blurs depth across the drop)
  still_mm: 0.3           # a camera moved less than this (and turned less than still_deg)
  still_deg: 0.5          # since the last frame that did sends the same view ...
  still_weight: 0.1       # ... and its frame weighs this (the robot waiting at a bead's end)
  margin_mm: 15.0         # fused within this of the paths laid so far
  tolerance_mm: 0.3       # as built minus planned beyond this: out of tolerance
  design_job: null        # the part as designed (default: control.plan_job)
  worker: true            # fuse in a worker process; false: in the loop, after the control step
  worker_cpus: null       # the worker's CPUs (null: the daemon's); give it a core of its own

mqtt:
  # The cell's state, slices, faults and layer summaries to an MQTT broker (docs/plant.md).
  enabled: false          # true: publish to host:port; it never holds up capture or control
  host: localhost
  port: 1883              # 8883 with TLS
  prefix: null            # topics under this (null: cellctl/<cell.name>)
  client_id: null         # null: cellctl-<cell.name>
  username: null          # with password_file: the broker's user ...
  password_file: null     # ... and a file holding its password (not in this file)
  tls_ca: null            # a CA file: TLS on, the broker's certificate checked against it
  tls_cert: null          # with tls_key: a client certificate the broker may know the cell by
  tls_key: null
  keepalive_s: 30
  buffer: 20000           # messages kept while the broker is away; then the oldest go (MQTT_DROPPED)
  state_every_s: 1.0      # the retained state: on every job event and at least this often
  reconnect_s: 1.0        # between reconnection attempts

fleet:
  # `cellctl sync`: this cell's runs pushed to the fleet's PostgreSQL (docs/plant.md).
  postgres: null          # e.g. postgresql://cellctl@fleet-db/fleet (the password in ~/.pgpass)
  every_s: 5.0            # `cellctl sync --follow`: between syncs

opcua:
  # An OPC UA server after OPC UA for Machinery (OPC 40001-1) for the plant's MES and SCADA
  # (docs/plant.md): identification, MachineryItemState, the live state, faults as events.
  enabled: false          # true: serve at endpoint, in a thread of its own
  endpoint: opc.tcp://127.0.0.1:4840/cellctl   # anonymous access only on a loopback host
  users_file: null        # name:hash lines (`cellctl opcua-user NAME --file F`): no anonymous
  certificate: null       # the server's certificate (DER/PEM): Basic256Sha256 on
  private_key: null       # its key
  trusted_clients: null   # a directory of the client certificates that may connect
  manufacturer: cellctl   # MachineIdentification
  model: cellctl additive manufacturing cell
  serial_number: null     # default: cell.name
  year_of_construction: null
  update_s: 0.1           # the live values refreshed this often (job events at once)
  start_timeout_s: 30.0   # building the address space takes a few seconds
