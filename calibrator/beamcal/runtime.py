"""Process settings for the command line (calibrate.py, python -m beamcal), applied before numpy
is imported. Not applied when the package is used as a library: a host program keeps its own.

- One BLAS thread. The adjustment's dense algebra is small (an 820 × 820 normal matrix for 64
  lasers and 36 scans) and its large work is numpy element-wise; OpenBLAS threads then only wait
  for each other, and the extraction already runs one process per core. On the 2-core machine an
  820² eigh took 0.70 s of CPU with two threads against 0.14 s with one.
- glibc keeps freed memory for reuse instead of returning it (no mmap for large blocks, trim
  only above 2 GiB, mallopt's largest; 256 MiB top pad). Each Gauss-Helmert iteration allocates
  and frees arrays of millions of rows; with glibc's defaults every one was fresh pages the
  kernel had to clear: the 10 M-return job spent 32–47 s of system time in page faults (1.9 M),
  6 s with these settings (0.48 M), for 0.4 GB more peak memory (4.3 GB).
A variable already set in the environment (OPENBLAS_NUM_THREADS, or any MALLOC_*_ tunable) is
left as the user set it.
"""
from __future__ import annotations

import ctypes
import os
import sys

# mallopt(3) parameters (glibc <malloc.h>)
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_MAX = -4

_MALLOC_SETTINGS = ((_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, 2**31 - 1), (_M_TOP_PAD, 256 << 20))


def tune_process() -> dict:
    """Apply the settings above to this process; returns what was applied."""
    applied = {}
    if "numpy" not in sys.modules and "OPENBLAS_NUM_THREADS" not in os.environ:
        os.environ["OPENBLAS_NUM_THREADS"] = "1"
        applied["OPENBLAS_NUM_THREADS"] = "1"
    if sys.platform.startswith("linux") and not any(k.startswith("MALLOC_") for k in os.environ):
        try:
            mallopt = ctypes.CDLL(None).mallopt     # the malloc this process runs on
        except (OSError, AttributeError):
            return applied          # not glibc (musl has no mallopt): its defaults stay
        mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
        if all(mallopt(param, value) == 1 for param, value in _MALLOC_SETTINGS):
            applied["mallopt"] = "mmap_max=0 trim_threshold=2GiB top_pad=256MiB"
    return applied
