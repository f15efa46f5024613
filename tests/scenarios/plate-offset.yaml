# The nominal job with the simulated camera sitting 0.1 mm off its calibrated mount along the
# tool's z (camera.fake.mount_error_mm: a mount the calipers got wrong, no `cellctl calibrate
# plane` since). Every layer's top reads 0.1 mm high, so the layer-to-layer correction lays
# layer 1 with 0.90x the section (5.77 mm wide where 6 was wanted, in one run): the operator
# is told once, with that effect, after 40 slices of layer 0.
scenario: nominal
set: ["camera.fake.mount_error_mm=[0, 0, 0.1]"]
expect:
  marks: 210
  min_slices: 200
  faults: {CAMERA_PLATE_OFFSET: 1}
  faults_absent: [ACTUATOR_FAILED, CONTROL_STALE, CAMERA_FAILED]
