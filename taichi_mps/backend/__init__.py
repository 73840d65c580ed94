"""Taichi runtime set-up from the ``backend`` section."""
from __future__ import annotations

import os

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")  # the version check tries the network

import signal as _signal  # noqa: E402

import numpy as np  # noqa: E402

_sigint = _signal.getsignal(_signal.SIGINT)   # the handler before Taichi's import replaces it
import taichi as ti  # noqa: E402

from ..run import interrupt as _interrupt  # noqa: E402

_interrupt.restore_after(_sigint)   # Ctrl-C keeps working after Taichi's import
_interrupt.check()                  # and one that arrived during it is not lost

_ARCHS = {"cpu": "cpu", "cuda": "cuda", "vulkan": "vulkan"}
_current: dict = {}


class BackendError(RuntimeError):
    pass


def init_taichi(arch: str = "cpu", precision: str = "f64", threads: int | None = None,
                debug: bool = False) -> dict:
    """Initialise Taichi once per distinct setting (re-initialising drops every field).

    Always names the arch explicitly; a CUDA/Vulkan request that Taichi cannot honour is an error,
    never a silent fall-back to the CPU.
    """
    want = {"arch": arch, "precision": precision, "threads": threads, "debug": debug}
    if _current == want:
        return dict(_current)
    fp = ti.f64 if precision == "f64" else ti.f32
    kwargs = dict(arch=getattr(ti, _ARCHS[arch]), default_fp=fp, default_ip=ti.i32,
                  log_level=ti.WARN, debug=debug, offline_cache=True)
    if os.environ.get("TAICHI_MPS_FAST_COMPILE", "0") not in ("", "0"):
        # Taichi's IR-level optimisation off: kernels compile ~2x faster and run 4-11 % slower, the same physics to
        # rounding (docs/performance.md "Tests"; the test suite sets it, tests/conftest.py)
        kwargs["advanced_optimization"] = False
    if arch == "cpu" and threads:
        kwargs["cpu_max_num_threads"] = int(threads)
    sigint = _signal.getsignal(_signal.SIGINT)
    ti.init(**kwargs)
    _interrupt.restore_after(sigint)
    _interrupt.check()
    got = ti.lang.impl.current_cfg().arch
    if arch != "cpu" and got == ti.cpu:
        raise BackendError(f"backend.arch: {arch} is not available on this machine (Taichi fell back to the CPU)")
    _current.clear()
    _current.update(want)
    return dict(want)


def numpy_float():
    """The numpy dtype of Taichi's default float (``backend.precision``) in the current runtime."""
    return np.float64 if ti.lang.impl.current_cfg().default_fp == ti.f64 else np.float32


def init_from_config(backend) -> dict:
    return init_taichi(backend.arch, backend.precision, backend.threads)
