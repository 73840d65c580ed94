# Still water column: after the start-up transient the pressure must be p = rho g (H - y).
name: hydrostatic
backend: {arch: cpu, precision: f64, threads: 2}
domain:
  tank: {width: 0.1, height: 0.12}
  particle_spacing: 0.005
fluid:
  density: 1000.0
  kinematic_viscosity: 1.0e-6
  blocks: [{x: [0.0, 0.1], y: [0.0, 0.1]}]
mps: {scheme: cmps-hs}
probes:                                   # -> probes.csv; expected rho g (H - y) and H (README "Probes")
  - {name: p_mid, kind: pressure, position: [0.05, 0.05]}   # 490.5 Pa
  - {name: p_floor, kind: pressure, position: [0.05, 0.0]}  # on the floor face: 981 Pa
  - {name: level, kind: elevation, x: 0.05}                 # 0.1 m
gravity: [0.0, -9.81]
time: {end: 2.0}
output: {dir: out/hydrostatic, interval: 0.05, frames: {color_by: pressure}}
