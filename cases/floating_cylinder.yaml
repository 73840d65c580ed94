# A floating cylinder: D = 1 cm, density ratio 0.5, released 0.3 R above its Archimedes position (half
# immersed, centre on the water line) in water 4 cm deep. Compare cylinders.csv (y) with the Archimedes
# draft R: the submerged area fraction (theta - sin theta) / (2 pi) equals the density ratio.
# (tests/test_coupling.py runs this set-up at D/l0 = 6 after 0.1 s of settling with the disk held.)
name: floating_cylinder
backend: {arch: cpu, precision: f64, threads: 2}
domain:
  tank: {width: 0.08, height: 0.07}
  particle_spacing: 0.001667       # D / l0 = 6
fluid:
  blocks: [{x: [0.0, 0.08], y: [0.0, 0.04]}]
solids:
  density: 500.0
  cylinders: [{center: [0.04, 0.0415], diameter: 0.01}]
coupling: {model: overlap_mixed}
time: {end: 0.6}
output: {dir: out/floating_cylinder, interval: 0.01,
         frames: {enabled: true, size: [960, 640], color_by: pressure}}
