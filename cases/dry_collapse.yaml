# Dry collapse of the cylinder stack of Zhang et al., J. Comput. Phys. 228 (2009) 2552-2565,
# as reproduced in public codes (we did not have the paper):
# 33 aluminium cylinders, D = 1 cm, rho_s = 2700 kg/m^3, 6 staggered rows (6, 5, 6, 5, 6, 5) in the
# bottom-left corner of a 26 cm tank, held by a gate at x = 6 cm that is lifted at 2 m/s at t = 0.
# No fluid: the DEM runs alone with its own step. Compare diagnostics.csv (dem_com_x, dem_com_y) and
# cylinders.csv with the experiment's snapshots at 0.1, 0.3 and 0.5 s.
name: dry_collapse
backend: {arch: cpu, precision: f64, threads: 2}
domain:
  tank: {width: 0.26, height: 0.2}
  particle_spacing: 0.002          # l0: sets the gate plate thickness (4 l0) and the frame dot size
solids:
  density: 2700.0
  cylinders:
    - stack: {origin: [0.0, 0.0], diameter: 0.01, rows: [6, 5, 6, 5, 6, 5], staggered: true}
  contact:
    normal_stiffness: 1.0e7        # N/m per unit length; 1e7 keeps overlaps below 1 % of D (peak 0.55 %)
    restitution: 0.5
    wall_restitution: 0.5
    friction: 0.3
    wall_friction: 0.3
  substeps: auto
gates:
  - {x: 0.06, height: 0.14, open: {start: 0.0, speed: 2.0}}
gravity: [0.0, -9.81]
time: {end: 0.5, dt_max: 1.0e-3}
output: {dir: out/dry_collapse, interval: 0.01, frames: {enabled: true, size: [960, 640], color_by: type}}
