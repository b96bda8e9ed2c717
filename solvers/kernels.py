"""Compiled (numba) hot loops, used where a benchmark shows they pay.

numba is an optional extra (``pip install muslin[fast]``). Without it, or with the
environment variable ``MUSLIN_NO_NUMBA=1`` set before import, ``HAVE_NUMBA`` is False and the
callers use their vectorized numpy versions, which stay the test oracle: both give the same
results to round-off (only the order of the floating-point sums differs).

Kernels are compiled with ``cache=True``, so the compile cost (a few seconds, paid on the
first call of a fresh install) is cached on disk beside this file; later processes load the
machine code in milliseconds.

Measured at 65² on the 1 m reference sheet (24,702 springs, 2 shared cores): the spring
Jacobian blocks plus their scatter into the fixed CSR pattern take 8.3 ms vectorized and
~1.5 ms here; the projective local step with its scatter onto the right-hand side 0.9 ms
vectorized and ~0.15 ms here. See ``pipeline/bench.py``.
"""

from __future__ import annotations

import os

import numpy as np

_DISABLED = os.environ.get("MUSLIN_NO_NUMBA", "").strip() not in ("", "0")

try:
    if _DISABLED:
        raise ImportError("MUSLIN_NO_NUMBA is set")
    import numba
except ImportError:
    numba = None

HAVE_NUMBA = numba is not None


def use_compiled(compiled: bool | None) -> bool:
    """Resolve a ``compiled`` flag: None means "where available"; True without numba (or with
    ``MUSLIN_NO_NUMBA`` set) is an error rather than a silent fallback."""
    if compiled is None:
        return HAVE_NUMBA
    if compiled and not HAVE_NUMBA:
        raise RuntimeError("compiled kernels requested but numba is unavailable "
                           "(not installed, or MUSLIN_NO_NUMBA is set)")
    return bool(compiled)


def _jit(fn):
    return numba.njit(cache=True, fastmath=False, nogil=True)(fn) if HAVE_NUMBA else None


def _spring_projection_rhs(x, x0, ei, ej, l0, ks, kdh, w, wd, rhs):
    """Projective local step of every spring, scattered onto the global right-hand side.

    For spring s between i and j with ``e = x_i - x_j``, ``l = |e|``: the elastic projection
    onto the rest length ``p = l0 e / l``, and the damping projection ``q = e0 + P (e - e0)``
    with ``e0`` the spring at the start of the step (positions ``x0``), ``n0 = e0/|e0|`` and
    ``P = I - n0 n0ᵀ``. Adds ``w_s p + wd_s q`` to ``rhs[i]`` and subtracts it from ``rhs[j]``
    (``w = h² k_s``, ``wd = h k_d``). Returns the springs' share of the incremental potential
    at ``x`` in J: ``Σ ½ k_s (l - l0)² + ½ (k_d/h) ((e - e0)·n0)²`` (``kdh = k_d / h``).
    """
    energy = 0.0
    for s in range(ei.shape[0]):
        i = ei[s]
        j = ej[s]
        e0 = x[i, 0] - x[j, 0]
        e1 = x[i, 1] - x[j, 1]
        e2 = x[i, 2] - x[j, 2]
        length = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        stretch = length - l0[s]
        energy += 0.5 * ks[s] * stretch * stretch
        c = w[s] * l0[s] / length if length > 0.0 else 0.0
        p0 = c * e0
        p1 = c * e1
        p2 = c * e2
        if wd[s] != 0.0:
            a0 = x0[i, 0] - x0[j, 0]
            a1 = x0[i, 1] - x0[j, 1]
            a2 = x0[i, 2] - x0[j, 2]
            la = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            if la > 0.0:
                n0 = a0 / la
                n1 = a1 / la
                n2 = a2 / la
                rate = (e0 - a0) * n0 + (e1 - a1) * n1 + (e2 - a2) * n2
                energy += 0.5 * kdh[s] * rate * rate
                # q = e - (r·n0) n0
                p0 += wd[s] * (e0 - rate * n0)
                p1 += wd[s] * (e1 - rate * n1)
                p2 += wd[s] * (e2 - rate * n2)
            else:
                p0 += wd[s] * e0
                p1 += wd[s] * e1
                p2 += wd[s] * e2
        rhs[i, 0] += p0
        rhs[i, 1] += p1
        rhs[i, 2] += p2
        rhs[j, 0] -= p0
        rhs[j, 1] -= p1
        rhs[j, 2] -= p2
    return energy


def _spring_jacobians(x, v, ei, ej, l0, ks, kd, pos, K, D, with_d):
    """Spring Jacobian blocks written straight into CSR data arrays.

    Per spring ``J_x = -k_s [d dᵀ + max(1 - l0/l, 0) (I - d dᵀ)]`` and ``J_v = -k_d d dᵀ``
    (``SpringSet.jacobian_x`` with ``exact=False`` and ``jacobian_v``), added with signs
    ``+, -, -, +`` to the blocks (i,i), (i,j), (j,i), (j,j). ``pos[s, b, a]`` is the CSR data
    index of row ``a`` of block ``b``'s first column; the block's three columns are adjacent.
    ``K`` and ``D`` are accumulated into (zero them first). ``v`` is unused: the definite
    spring Jacobians do not depend on it.
    """
    for s in range(ei.shape[0]):
        i = ei[s]
        j = ej[s]
        e0 = x[i, 0] - x[j, 0]
        e1 = x[i, 1] - x[j, 1]
        e2 = x[i, 2] - x[j, 2]
        length = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        d = (e0 / length, e1 / length, e2 / length)
        geo = 1.0 - l0[s] / length
        if geo < 0.0:
            geo = 0.0
        k = ks[s]
        c = kd[s]
        for a in range(3):
            for b in range(3):
                ddt = d[a] * d[b]
                eye = 1.0 if a == b else 0.0
                jx = -k * (ddt + geo * (eye - ddt))
                K[pos[s, 0, a] + b] += jx
                K[pos[s, 1, a] + b] -= jx
                K[pos[s, 2, a] + b] -= jx
                K[pos[s, 3, a] + b] += jx
                if with_d:
                    jv = -c * ddt
                    D[pos[s, 0, a] + b] += jv
                    D[pos[s, 1, a] + b] -= jv
                    D[pos[s, 2, a] + b] -= jv
                    D[pos[s, 3, a] + b] += jv


spring_projection_rhs = _jit(_spring_projection_rhs)
spring_jacobians = _jit(_spring_jacobians)
