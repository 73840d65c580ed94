"""Liquid: particle storage and neighbour search, MPS / CMPS-HS operators, probes (the pressure solvers are in
taichi_mps.pressure)."""
