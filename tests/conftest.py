import os

# Taichi's version check tries the network; subprocesses started by the tests inherit this too.
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
# The suite compiles its kernels with Taichi's IR-level optimisation off (taichi_mps/backend/): about half of a
# cold run is compilation, and this halves the compile of a simulation for 4-11 % slower steps. The shipped default
# (optimised) build is checked against it in tests/test_compile_modes.py; benchmarks and tools keep the default.
os.environ.setdefault("TAICHI_MPS_FAST_COMPILE", "1")
