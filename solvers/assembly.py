"""Assembly of the implicit system into a sparsity pattern computed once per model.

The full 3n × 3n pattern is the union of every term's block pattern plus the diagonal
blocks (for the mass). Each step only the values change: one sparse product per derivative
kind maps the terms' raw 3×3 blocks onto the CSR data array (the scatter matrices are built
here, once). The reduced system over the free vertices takes its data by a precomputed
gather, so no sparse structure is rebuilt during a shot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .forces import SpringSet
from .kernels import spring_jacobians, system_values, use_compiled
from .model import ClothModel

_I3 = np.arange(3)
_NO_DATA = np.zeros(0)   # stands in for D where a spring set has no damping


def _expand(pattern_rows, pattern_cols):
    """Scalar (row, col) of the 9 entries of each block, shape (e*9,)."""
    r = (3 * pattern_rows[:, None, None] + _I3[None, :, None]) * np.ones((1, 1, 3), np.int64)
    c = (3 * pattern_cols[:, None, None] + _I3[None, None, :]) * np.ones((1, 3, 1), np.int64)
    return r.ravel(), c.ravel()


@dataclass
class _Channel:
    """One derivative kind (x or v): which terms contribute and the scatter onto CSR data."""

    terms: list
    offsets: np.ndarray      # start of each term's raw blocks in the stacked raw array
    scatter: sp.csr_matrix   # (nnz, 9 * n_raw)


class SystemAssembler:
    """Builds ``K = df/dx`` (definite part) and ``D = df/dv`` into a fixed CSR pattern, and the
    implicit matrix ``A = M - a D - b K`` restricted to the free degrees of freedom.

    ``compiled`` selects the numba kernel for the spring blocks (None: where numba is
    available, see ``solvers.kernels``); other terms always take the vectorized scatter.

    Work counters: ``n_assemblies``.
    """

    def __init__(self, model: ClothModel, compiled: bool | None = None):
        self.model = model
        n = model.n
        self.n = n
        rows, cols = [np.arange(n)], [np.arange(n)]   # diagonal blocks always present
        for term in model.terms:
            for p in (term.pattern_x, term.pattern_v):
                if p is not None:
                    rows.append(p.rows)
                    cols.append(p.cols)
        r, c = _expand(np.concatenate(rows), np.concatenate(cols))
        key = r * (3 * n) + c
        ukey = np.unique(key)
        self.indptr = np.searchsorted(ukey // (3 * n), np.arange(3 * n + 1)).astype(np.int64)
        self.indices = (ukey % (3 * n)).astype(np.int64)
        self.nnz = len(ukey)

        def channel(kind, skip_springs=False):
            terms, offsets, data_idx, raw_idx, signs = [], [], [], [], []
            off = 0
            for term in model.terms:
                p = term.pattern_x if kind == "x" else term.pattern_v
                if p is None or (skip_springs and type(term) is SpringSet):
                    continue
                n_raw = int(p.src.max()) + 1 if len(p.src) else 0
                r, c = _expand(p.rows, p.cols)
                data_idx.append(np.searchsorted(ukey, r * (3 * n) + c))
                # raw entry (src, a, b) sits at 9*(off+src) + 3a + b
                rr = (9 * (off + p.src))[:, None] + np.arange(9)[None, :]
                raw_idx.append(rr.ravel())
                signs.append(np.repeat(p.sign, 9))
                terms.append(term)
                offsets.append(off)
                off += n_raw
            if not terms:
                return None
            S = sp.csr_matrix((np.concatenate(signs),
                               (np.concatenate(data_idx), np.concatenate(raw_idx))),
                              shape=(self.nnz, 9 * off))
            return _Channel(terms, np.array(offsets), S)

        self._x = channel("x")
        self._v = channel("v")
        self.compiled = use_compiled(compiled)
        if self.compiled:
            # springs: blocks written by the kernel; the other terms keep their scatter
            self._springs = []
            for s in (t for t in model.terms if type(t) is SpringSet):
                i, j = (np.ascontiguousarray(s.edges[:, c]) for c in (0, 1))
                blocks = [(i, i), (i, j), (j, i), (j, j)]
                pos = np.stack([np.searchsorted(
                    ukey, (3 * r[:, None] + _I3) * (3 * n) + 3 * c[:, None])
                    for r, c in blocks], axis=1)                     # (k, 4, 3)
                self._springs.append((s, i, j, pos))
            self._x_rest = channel("x", skip_springs=True)
            self._v_rest = channel("v", skip_springs=True)
        diag_r = np.repeat(3 * np.arange(n), 3) + np.tile(_I3, n)
        self._diag = np.searchsorted(ukey, diag_r * (3 * n) + diag_r)
        self._mass_data = np.zeros(self.nnz)
        self._mass_data[self._diag] = np.repeat(model.mass, 3)

        # reduced (free) pattern: gather of the full data
        free_dof = np.repeat(model.free, 3)
        probe = sp.csr_matrix((np.arange(1, self.nnz + 1, dtype=np.float64),
                               self.indices, self.indptr), shape=(3 * n, 3 * n))
        sub = probe[free_dof][:, free_dof].tocsr()
        sub.sort_indices()
        self._free_gather = (sub.data - 1).astype(np.int64)
        self._free_indptr, self._free_indices = sub.indptr, sub.indices
        self.free_dof = free_dof
        self.n_free = int(free_dof.sum())
        self.n_assemblies = 0

    def _values(self, ch: _Channel | None, x, v, t, kind) -> np.ndarray | None:
        if ch is None:
            return None
        raws = []
        for term in ch.terms:
            raw = term.jacobian_x(x, v, t) if kind == "x" else term.jacobian_v(x, v, t)
            raws.append(raw.reshape(-1))
        return ch.scatter @ np.concatenate(raws)

    def full(self, data: np.ndarray) -> sp.csr_matrix:
        """A full 3n × 3n CSR matrix on the shared pattern with the given data."""
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(3 * self.n, 3 * self.n))

    def jacobians(self, x, v, t):
        """CSR data arrays (K, D) of ``df/dx`` (definite part) and ``df/dv``; either may be
        None when no term contributes."""
        self.n_assemblies += 1
        if self.compiled:
            return self._compiled_values(x, v, t)
        return self._values(self._x, x, v, t, "x"), self._values(self._v, x, v, t, "v")

    def _compiled_values(self, x, v, t):
        K = np.zeros(self.nnz) if self._x is not None else None
        D = np.zeros(self.nnz) if self._v is not None else None
        x = np.ascontiguousarray(x, dtype=np.float64)
        for s, i, j, pos in self._springs:
            with_d = s.pattern_v is not None
            spring_jacobians(x, v, i, j, s.l0, s.ks, s.kd, pos, K,
                             D if with_d else _NO_DATA, with_d)
        for data, ch, kind in ((K, self._x_rest, "x"), (D, self._v_rest, "v")):
            if ch is not None:
                data += self._values(ch, x, v, t, kind)
        return K, D

    def system(self, K, D, a: float, b: float):
        """Full data of ``A = M - a D - b K`` (pass the arrays from ``jacobians``)."""
        if self.compiled:
            A = np.empty(self.nnz)
            system_values(self._mass_data, D if D is not None and a else _NO_DATA,
                          K if K is not None and b else _NO_DATA, float(a), float(b), A)
            return A
        A = self._mass_data.copy()
        if D is not None and a:
            A -= a * D
        if K is not None and b:
            A -= b * K
        return A

    def reduced(self, A_data: np.ndarray) -> sp.csr_matrix:
        """The free-free block of the full matrix with data ``A_data``; same pattern every
        call (solvers may cache symbolic work on ``pattern_id``)."""
        return sp.csr_matrix((A_data[self._free_gather], self._free_indices, self._free_indptr),
                             shape=(self.n_free, self.n_free))

    @property
    def pattern_id(self) -> int:
        return id(self)
