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

# Threads a CLI process gives MKL PARDISO (and OpenMP, numba) unless told otherwise: one, so
# that a bake is bit-reproducible and does not fight other processes for the cores (README,
# Speed, has the measurements on 2 cores, quiet and busy).
DEFAULT_THREADS = 1

_LIMITS = None
_CHOSEN: dict = {}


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


def configure(threads: int | None = None) -> dict:
    """Choose this process's thread counts before the numeric libraries load: ``threads``
    (default :data:`DEFAULT_THREADS`) for MKL (PARDISO), OpenMP and numba, one for the BLAS
    numpy uses (:func:`single_threaded_blas`). A variable the user set wins. Returns what was
    chosen (also in :func:`describe`)."""
    n = DEFAULT_THREADS if threads is None else int(threads)
    if n < 1:
        raise ValueError(f"threads must be at least 1, got {n}")
    chosen = {"MKL_NUM_THREADS": str(n), "OMP_NUM_THREADS": str(n),
              "NUMBA_NUM_THREADS": str(n), "OPENBLAS_NUM_THREADS": "1"}
    given = {k: os.environ[k] for k in chosen if k in os.environ}
    if threads is not None:        # an explicit --threads overrides the environment
        given = {k: v for k, v in given.items() if k == "OPENBLAS_NUM_THREADS"}
    if "numba" in sys.modules:
        # numba reads NUMBA_NUM_THREADS when it loads and refuses a different value once its
        # threads run: in a process that has it loaded already, set the count at run time
        # (at most the threads it launched with) and leave the variable as it is
        import numba

        del chosen["NUMBA_NUM_THREADS"]
        given.pop("NUMBA_NUM_THREADS", None)
        numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    os.environ.update({**chosen, **given})
    single_threaded_blas()
    _CHOSEN.clear()
    _CHOSEN.update(threads=n, source="--threads" if threads is not None else "default",
                   kept_from_environment=sorted(given))
    return dict(_CHOSEN)


def describe() -> dict:
    """The thread counts in force: what :func:`configure` chose, the variables, and each
    thread pool loaded so far (threadpoolctl: library, API, threads, the library's file
    name and version), sorted: the order libraries were loaded in varies between runs."""
    from threadpoolctl import threadpool_info

    env = {k: os.environ.get(k) for k in ("MKL_NUM_THREADS", "OMP_NUM_THREADS",
                                           "NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    pools = [{"library": p.get("internal_api"), "api": p.get("user_api"),
              "threads": p.get("num_threads"),
              "file": os.path.basename(str(p.get("filepath") or "")),
              "version": p.get("version")} for p in threadpool_info()]
    pools.sort(key=lambda p: tuple(str(p[k]) for k in ("library", "api", "file", "version")))
    return {**_CHOSEN, "environment": env, "pools": pools}
