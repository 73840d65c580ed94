"""Liquid: particle storage and neighbour search, MPS / CMPS-HS operators, pressure Poisson solvers."""
