# Beads 3-5 of each layer laid 1.5 mm further out: the gap beside bead 2 widens. The profiler
# must see it as under-filled, and the fill correction must widen bead 3 where it lies beside
# the gap (a correction with cause `fill`), once the first pair has taught it the pitch.
# With the as-built map on, layer 1 takes its layer-to-layer factors from layer 0's map
# (cause `layer_map`), not only from the slices' crests.
scenario: underfill
set: [asbuilt.enabled=true]
expect:
  marks: 210
  min_slices: 200
  fill_under_beads_min: 1    # beads with most of their slices 'under' against the neighbour
  corrections: [slice, fill, layer_map]
  faults_absent: [CONTROL_NO_MAP]
