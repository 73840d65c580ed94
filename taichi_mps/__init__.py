"""taichi-mps: MPS (CMPS-HS) liquid + DEM cylinders for solid-liquid two-phase flow, on Taichi.

The package, by role:

* ``config`` (the case file's typed tree, ``load_case``), ``case/`` (reading it within limits, ``safeyaml``; what
  a run of it costs, ``limits``), ``geometry`` (the initial particle lattice and cylinder packings);
* ``simulation`` (the scene: builds the components a case needs and advances them) and the physics it couples:
  ``fluid/`` (particles and neighbour lists, the MPS / CMPS-HS step, probes), ``pressure/`` (the PPE solvers,
  one module each, and their elimination order), ``solids/`` (DEM, gates), ``coupling/`` (the three
  solid-liquid models);
* ``backend/`` (the Taichi runtime, and what the GPU code paths share: the parallel counting sort, the per-step
  status field);
* ``run/`` (a run as a user meets it: output folder, checkpoints, Ctrl-C, the invariants of a stable run),
  ``io/`` (the files a run writes and reads back: VTU, CSV, checkpoints, frames, the figures of a finished run
  and the report), ``cli`` (the ``taichi-mps`` command);
* ``studies/`` (many runs: the parameter sweep, the stability map), ``validation`` (the reference scenarios the
  docs quote), ``data/`` (the experiments' reference data).
"""
__version__ = "0.1.0"
