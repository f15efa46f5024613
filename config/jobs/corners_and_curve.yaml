# One bead with two 90 degree corners (a U), one with a curve: a semicircle of 25 mm radius
# given as a polyline of 5 degree segments (2.18 mm each), with straight lead-in and lead-out.
# The corners slow the tool: a 90 degree turn in a 1 mm zone allows sqrt(a * 1 mm) = 31.6 mm/s
# (< 40 mm/s); the curve must not: sqrt(a * 25 mm) = 158 mm/s > 15 mm/s.
name: corners_and_curve
speed_mm_s: 15
acceleration_mm_s2: 1000
width_mm: 6.0
nominal_flow: 1.0
zone_mm: 1.0
layers:
  - height_mm: 2.0
    beads:
      - id: 1            # the U
        points: [[0, 0], [60, 0], [60, 30], [0, 30]]
        speed_mm_s: 40
        nominal_flow: 2.5
      - id: 2            # the arc
        width_mm: 5.5
        height_mm: 1.8
        points: [
          [5, 40],
          [5.000, 60.000], [5.095, 62.179], [5.380, 64.341], [5.852, 66.470],
          [6.508, 68.551], [7.342, 70.565], [8.349, 72.500], [9.521, 74.339],
          [10.849, 76.070], [12.322, 77.678], [13.930, 79.151], [15.661, 80.479],
          [17.500, 81.651], [19.435, 82.658], [21.449, 83.492], [23.530, 84.148],
          [25.659, 84.620], [27.821, 84.905], [30.000, 85.000], [32.179, 84.905],
          [34.341, 84.620], [36.470, 84.148], [38.551, 83.492], [40.565, 82.658],
          [42.500, 81.651], [44.339, 80.479], [46.070, 79.151], [47.678, 77.678],
          [49.151, 76.070], [50.479, 74.339], [51.651, 72.500], [52.658, 70.565],
          [53.492, 68.551], [54.148, 66.470], [54.620, 64.341], [54.905, 62.179],
          [55.000, 60.000],
          [55, 40]]
