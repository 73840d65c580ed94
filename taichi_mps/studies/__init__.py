"""Studies over many runs: the parameter sweep (``taichi-mps sweep``) and the stability map
(``taichi-mps stability``)."""
