"""Thread pools of the numerical libraries in a pipeline process.

numpy's OpenBLAS keeps worker threads that spin between calls. On the 2-core machines this
runs on they compete with MKL PARDISO's threads and with the single-threaded assembly:
measured on the 65² reference sheet, a backward-Euler step (PARDISO) takes 99 ms with
OpenBLAS at its default of one thread per core and 49 ms with one thread, the linear solve
alone 66 → 29 ms. The pipeline's own numpy work is sparse or small-dense, so a single BLAS
thread loses nothing; PARDISO (MKL, loaded later by pypardiso) keeps its threads.
"""

from __future__ import annotations

_LIMITS = None


def single_threaded_blas() -> None:
    """Limit the BLAS libraries loaded so far (numpy's) to one thread, once per process."""
    global _LIMITS
    if _LIMITS is None:
        import numpy  # noqa: F401  (loads the BLAS the limit applies to)
        from threadpoolctl import threadpool_limits

        _LIMITS = threadpool_limits(limits=1, user_api="blas")
