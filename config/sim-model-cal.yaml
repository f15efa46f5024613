# The simulated cell's model camera (camera.fake.sensor: model), calibrated as a cell engineer would:
#   cellctl fake reference-beads --out ref/
#   cellctl calibrate beads ref/REFERENCE.yaml --out config/sim-model-cal.yaml
# (12 single beads, seed 7; tests/test_fake_reference.py checks this file is what they give).
# Apply it after the cell's configuration: cellctl simulate --config config/sim.yaml --config config/sim-model-cal.yaml
# cellctl calibrate beads ref/REFERENCE.yaml: fitted on 12 beads
# width residual RMS 0.039 -> 0.012 mm, height 0.020 -> 0.006 mm; apply with --config (after the cell's configuration)
profiler:
  shape: parabolic
  sensor:
    width:
      offset_mm: -0.12024
      gain: 1.01363
      across_mm: 0.0
      distance_mm: 0.0
    height:
      offset_mm: 0.01802
      gain: 1.00046
      across_mm: 0.0
      distance_mm: 0.0
    area:
      offset_mm2: -0.0085
      gain: 1.00419
    smear_px: 2.5
    noise_mm: 0.0635
