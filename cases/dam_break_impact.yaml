# Dam-break impact on the downstream wall: Buchner (2002), as used by Colagrossi & Landrini (2003).
# Water column H = 0.6 m high, 2H = 1.2 m wide, against the left wall of a tank 5.366 H = 3.22 m long
# (1.8 m high); pressure sensor P1 on the right wall face, centred 0.16 m above the floor.
# Reference: taichi_mps/data/buchner_2002_dam_break_P1.csv (T = t sqrt(g/H), P = p/(rho g H));
# taichi_mps.validation.dam_break_impact compares a run with it, tools/bench_impact.py plots it.
# l0 = H/60 (3.22 m is 322 l0: the lattice's right face is the sensor's wall; H/l0 a multiple of 30
# keeps it so); T = 7 is t = 1.73 s.
name: dam_break_impact
backend: {arch: cpu, precision: f64, threads: 2}
domain:
  tank: {width: 3.22, height: 1.8}
  particle_spacing: 0.01
fluid:
  density: 1000.0
  kinematic_viscosity: 1.0e-6
  blocks: [{x: [0.0, 1.2], y: [0.0, 0.6]}]
mps: {scheme: cmps-hs}
probes:
  - {name: P1, kind: pressure, position: [3.22, 0.16]}    # Buchner's sensor P1 on the right wall face [Pa]
  - {name: G1, kind: elevation, x: 2.5}                   # wave gauge 0.72 m before the right wall [m]
  - {name: G2, kind: elevation, x: 3.21}                  # wave gauge at the right wall (run-up) [m]
  - {name: V1, kind: velocity, position: [2.5, 0.05]}     # near the floor below G1 [m/s]
gravity: [0.0, -9.81]
time: {end: 1.73, courant: 0.2, dt_max: 1.0e-3}
output: {dir: out/dam_break_impact, interval: 0.02, probe_interval: null,
         frames: {enabled: true, size: [960, 640], color_by: pressure}}
