# The simulated cell's model camera (camera.fake.sensor: model), calibrated as a cell engineer would:
#   cellctl fake reference-beads --out ref/
#   cellctl calibrate beads ref/REFERENCE.yaml --out config/sim-model-cal.yaml
# (12 single beads, seed 7; tests/test_fake_reference.py checks this file is what they give).
# Apply it after the cell's configuration: cellctl simulate --config config/sim.yaml --config config/sim-model-cal.yaml
# cellctl calibrate beads ref/REFERENCE.yaml: fitted on 12 beads
# width residual RMS 0.235 -> 0.011 mm, height 0.016 -> 0.008 mm; apply with --config (after the cell's configuration)
profiler:
  shape: cosine
  sensor:
    width:
      offset_mm: -0.09188
      gain: 0.978
      across_mm: 0.0
      distance_mm: 0.0
    height:
      offset_mm: 0.00968
      gain: 0.98899
      across_mm: 0.0
      distance_mm: 0.0
    area:
      offset_mm2: -0.0261
      gain: 1.00511
    smear_px: 2.5
    noise_mm: 0.0641
