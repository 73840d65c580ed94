# A settling aluminium cylinder: D = 1 cm, rho_s = 2700 kg/m^3, released at rest 8 cm above the floor of a
# tank 8 cm wide with water 10 cm deep. From cylinders.csv: the terminal speed U (mean fall speed between
# y = 5 D and 3 D) and C_D = 2 (rho_s - rho_l) g (pi D / 4) / (rho_l U^2); then the disk rests on the floor.
# (tests/test_coupling.py runs this set-up at D/l0 = 4 and 5 for each model.)
name: settling_cylinder
backend: {arch: cpu, precision: f64, threads: 2}
domain:
  tank: {width: 0.08, height: 0.11}
  particle_spacing: 0.002          # D / l0 = 5
fluid:
  blocks: [{x: [0.0, 0.08], y: [0.0, 0.10]}]
solids:
  density: 2700.0
  cylinders: [{center: [0.04, 0.08], diameter: 0.01}]
  contact: {normal_stiffness: 1.0e6}
coupling: {model: overlap_mixed}
time: {end: 0.55}
output: {dir: out/settling_cylinder, interval: 0.01,
         frames: {enabled: true, size: [960, 640], color_by: velocity}}
