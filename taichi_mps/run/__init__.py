"""A run as a user meets it (``taichi-mps run``), and what keeps it honest:

* ``runner``: the output folder, diagnostics, VTU and PNG per output time, checkpoints and restarts, exit codes;
* ``interrupt``: Ctrl-C (and SIGTERM, SIGHUP) at every moment of a run;
* ``invariants``: the invariants a stable run keeps (finite state, inside the tank, overlap, compression,
  energy), sampled by the stability map and, for the bodies, by every step.
"""
