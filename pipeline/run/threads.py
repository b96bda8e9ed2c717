"""Thread pools of the numerical libraries in a pipeline process.

numpy's OpenBLAS keeps worker threads that spin between calls. On a machine with few cores
they compete with MKL PARDISO's threads and with the single-threaded assembly, and can double
a backward-Euler step (README, Speed). The pipeline's own numpy work is sparse or
small-dense, so a single BLAS thread loses nothing; PARDISO (MKL, loaded later by pypardiso)
keeps its threads.
"""

from __future__ import annotations

import os
import sys

THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}

_LIMITS = None


def single_threaded_blas() -> None:
    """Limit the BLAS libraries loaded so far (numpy's) to one thread, once per process."""
    global _LIMITS
    if _LIMITS is None:
        import numpy  # noqa: F401  (loads the BLAS the limit applies to)
        from threadpoolctl import threadpool_limits

        _LIMITS = threadpool_limits(limits=1, user_api="blas")


def set_thread_env() -> dict:
    """Pin the BLAS/OpenMP pools of this process to one thread.

    Returns the variables as they were before (``before``), whether numpy was already loaded
    (then OpenBLAS/MKL have read their setting already and only ``before`` counts) and
    ``effective``: whether one thread really applies to the BLAS numpy uses.
    """
    before = {k: os.environ.get(k) for k in THREAD_ENV}
    preloaded = "numpy" in sys.modules
    os.environ.update(THREAD_ENV)
    effective = not preloaded or before == THREAD_ENV
    return {"before": before, "numpy_preloaded": preloaded, "effective": effective}


def pin_threads() -> dict:
    """:func:`set_thread_env`, and if MKL is loaded already (pypardiso imports it), set its
    thread count at run time too.

    Multithreaded MKL PARDISO does not reduce in a fixed order: two runs of a stiff shot with
    MKL's default thread count can differ in the last bits, and are bit-identical with one
    thread. Golden checks and batch workers
    therefore always run with one MKL thread.
    """
    info = set_thread_env()
    if "pypardiso" in sys.modules:
        import pypardiso

        pypardiso.ps.libmkl.MKL_Set_Num_Threads(1)
        info["mkl_set_at_runtime"] = True
    return info
