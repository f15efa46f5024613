# Beads 3-5 of each layer laid 1.5 mm further out: the gap beside bead 2 widens. Not
# corrected yet (issue 5); the profiler must see it as under-filled.
scenario: underfill
expect:
  marks: 210
  min_slices: 200
  fill_under_beads_min: 1    # beads with most of their slices 'under' against the neighbour
