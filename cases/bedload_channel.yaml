# Bed load in a periodic open channel: 1,000 glass grains 2.5-3.5 mm across (D = 3 mm mean, s = 2.5), settled into
# a bed about 4.3 cm deep (cases/bedload_bed.yaml poured it: cases/beds/channel_bed.csv), under water 6 cm deep
# (about 1.7 cm = 6 D above the bed), in a channel 0.2 m long, periodic along the slope (domain.periodic: x wraps).
# Slope sin(beta) = 0.05 (gravity tilted): the steady, uniform flow's bed shear tau_b = rho g S (h_s - y_b) = 8 Pa,
# a Shields number theta = tau_b / ((rho_s - rho) g D) = 0.18, about 3.6 x the threshold. The grains resting on
# the floor (61, centres below 2.5 mm) are fixed: a rough layer under the mobile bed. The liquid settles for
# 0.2 s (time.start: damped, the grains held by their contacts) before the flow starts at t = 0.
#   taichi-mps run cases/bedload_channel.yaml -o out/bedload_channel
#   taichi-mps bedload out/bedload_channel --from 0.5      # bed level, transport rate, q*, theta, profiles
# overlap_mixed or overlap_single: two_fluid diverges in this bed in its first steps (its solid particles of
# touching grains come too close at D/l0 = 4-5.6). The flow above the bed has a mixing-length eddy viscosity
# (fluid.turbulence; docs/methods.md "Turbulence closure"): without it the liquid keeps accelerating and never
# reaches a steady transport. The transport rate against the Shields number: cases/sweeps/bedload.yaml and
# docs/validation.md.
name: bedload_channel
backend: {arch: cpu, precision: f64, threads: 2}
domain:
  tank: {width: 0.2, height: 0.12}
  particle_spacing: 0.000625       # D / l0 = 4 for the smallest grain (4.8 for the mean)
  periodic: true
fluid:
  blocks: [{x: [0.0, 0.2], y: [0.0, 0.06]}]
  turbulence: {model: mixing_length}   # nu_t = l_m^2 |dU/dy|, l_m = 0.41 x the height of open liquid above the floor
solids:
  density: 2500.0                  # glass [kg/m^3]
  cylinders: [{file: beds/channel_bed.csv, fixed_below: 0.0025}]   # the 61 grains on the floor: a rough fixed layer
  contact:
    normal_stiffness: 5.0e5
    restitution: 0.3
    wall_restitution: 0.3
    friction: 0.4
    wall_friction: 0.4
    rolling_friction: 0.05
coupling: {model: overlap_mixed}
gravity: [0.4905, -9.7977]         # 9.81 m/s^2 at sin(beta) = 0.05
time: {start: -0.2, end: 1.0}           # 30,720 liquid particles: about 25 min on 2 cores
output: {dir: out/bedload_channel, interval: 0.02, checkpoint_every: 10,
         frames: {enabled: true, size: [960, 640], color_by: velocity}}
