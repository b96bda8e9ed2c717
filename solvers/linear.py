"""Linear solvers for the symmetric positive definite implicit system.

Each solver keeps its symbolic work (orderings, analyses, index maps) for as long as the
matrix pattern stays the same, and reports every solve: iterations, relative residual and
whether it converged. A solve that does not reach its tolerance is counted in ``n_failed``
and flagged in ``converged``; the integrators pass it up, it is never silent.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cache

# MKL's conditional numerical reproducibility: PARDISO's threaded reductions otherwise differ
# between identical runs. Set before MKL is first loaded (pypardiso loads it lazily); a
# user's own MKL_CBWR wins.
os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
import scipy.sparse.linalg as spla


@dataclass
class SolveInfo:
    """What the last solve did."""

    iterations: int = 0
    residual: float = 0.0
    converged: bool = True


class LinearSolver:
    """Base class: ``solve(A, b, x0=None, pattern=None) -> x``.

    ``pattern`` is a key that is the same for matrices of identical sparsity (the assembler's
    ``pattern_id``); solvers reuse symbolic work while it is unchanged.

    Work counters: ``n_solves``, ``n_failed``, ``total_iterations``, ``n_symbolic``.
    """

    name = "base"

    def __init__(self, tolerance: float = 1e-6, max_iterations: int = 1000):
        self.tolerance = float(tolerance)
        self.max_iterations = int(max_iterations)
        self.info = SolveInfo()
        self.n_solves = 0
        self.n_failed = 0
        self.total_iterations = 0
        self.n_symbolic = 0
        self._pattern = None
        self._last = None

    def _new_pattern(self, A: sp.csr_matrix, pattern) -> bool:
        if pattern is None or pattern != self._pattern:
            self._pattern = pattern
            self.n_symbolic += 1
            self._analyse(A)
            return True
        return False

    def _analyse(self, A):
        pass

    def solve(self, A: sp.csr_matrix, b: np.ndarray, x0: np.ndarray | None = None,
              pattern=None) -> np.ndarray:
        if A.shape[0] == 0:
            self.info = SolveInfo()
            return np.zeros_like(b)
        self._new_pattern(A, pattern)
        self._last = A
        x, iterations = self._solve(A, b, x0)
        bnorm = np.linalg.norm(b)
        res = np.linalg.norm(A @ x - b) / bnorm if bnorm > 0 else float(np.linalg.norm(A @ x))
        ok = bool(np.isfinite(res) and res <= max(self.tolerance, self._residual_floor))
        self.info = SolveInfo(iterations, float(res), ok)
        self.n_solves += 1
        self.total_iterations += iterations
        self.n_failed += not ok
        return x

    def resolve(self, b: np.ndarray) -> np.ndarray:
        """Solve with the matrix of the last ``solve`` again (its factorization, where the
        solver keeps one: a chord-Newton correction costs a back-substitution)."""
        A = self._last
        if A is None or A.shape[0] == 0:
            return np.zeros_like(b)
        x, iterations = self._resolve(A, b)
        self.n_solves += 1
        self.total_iterations += iterations
        return x

    def _resolve(self, A, b):
        return self._solve(A, b, None)

    # direct solvers are judged against round-off, not the iterative tolerance
    _residual_floor = 0.0


class DirectSolver(LinearSolver):
    """SuperLU in symmetric mode (minimum-degree ordering on AᵀA + A, diagonal pivots).

    Measured at 65² (12,669 unknowns): the ordering is ~2 % of a factorization, so reusing it
    across steps does not pay and each solve orders afresh; SuperLU offers no reusable
    symbolic factorization.
    """

    name = "direct"
    _residual_floor = 1e-8

    def _solve(self, A, b, x0):
        self._lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                             options={"SymmetricMode": True})
        return self._lu.solve(b), 1

    def _resolve(self, A, b):
        return self._lu.solve(b), 1


class CGSolver(LinearSolver):
    """Conjugate gradients preconditioned by the inverse 3×3 diagonal blocks (block Jacobi),
    warm-started from ``x0``; stops at ``|r| <= tolerance |b|`` or ``max_iterations``."""

    name = "cg"

    def _analyse(self, A):
        nb = A.shape[0] // 3
        r = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
        c = A.indices
        in_block = (r // 3) == (c // 3)
        self._block_pos = np.flatnonzero(in_block)
        self._block_dst = (r[in_block] // 3) * 9 + (r[in_block] % 3) * 3 + (c[in_block] % 3)
        self._nb = nb

    def _solve(self, A, b, x0):
        blocks = np.zeros(self._nb * 9)
        blocks[self._block_dst] = A.data[self._block_pos]
        Minv = np.linalg.inv(blocks.reshape(-1, 3, 3))

        def precond(r):
            return np.einsum("kij,kj->ki", Minv, r.reshape(-1, 3)).ravel()

        x = np.zeros_like(b) if x0 is None else x0.copy()
        r = b - A @ x
        target = self.tolerance * np.linalg.norm(b)
        z = precond(r)
        p = z.copy()
        rz = r @ z
        it = 0
        while np.linalg.norm(r) > target and it < self.max_iterations:
            Ap = A @ p
            alpha = rz / (p @ Ap)
            x += alpha * p
            r -= alpha * Ap
            z = precond(r)
            rz_new = r @ z
            p = z + (rz_new / rz) * p
            rz = rz_new
            it += 1
        return x, it


def _remember_mkl(ps):
    """pypardiso searches sys.prefix for mkl_rt on every construction (0.3-0.8 s, more than a
    whole small shot): point later constructions in this process at the library ``ps``
    loaded. Returns ``ps``."""
    os.environ.setdefault("PYPARDISO_MKL_RT", ps.libmkl._name)
    return ps


class PardisoSolver(LinearSolver):
    """Intel MKL PARDISO (through pypardiso) for real SPD matrices: the analysis (ordering and
    symbolic factorization, phase 11) runs once per pattern, each solve does the numerical
    factorization and the solve (phase 23) on the upper triangle."""

    name = "pardiso"
    _residual_floor = 1e-8

    def __init__(self, tolerance=1e-6, max_iterations=1000):
        super().__init__(tolerance, max_iterations)
        import pypardiso  # optional dependency: `pip install muslin[fast]`

        self._ps = _remember_mkl(pypardiso.PyPardisoSolver(mtype=2))
        self._ps.set_iparm(1, 1)    # use the iparm values given here, not the defaults
        # minimum-degree ordering (AMD): on cloth meshes it factors faster than METIS nested
        # dissection (iparm 2 = 2); README, Speed
        self._ps.set_iparm(2, 0)
        self._ps.set_iparm(10, 8)   # pivot perturbation 1e-8

    def _analyse(self, A):
        probe = sp.csr_matrix((np.arange(1, A.nnz + 1, dtype=np.float64), A.indices, A.indptr),
                              shape=A.shape)
        U = sp.triu(probe, format="csr")
        U.sort_indices()
        self._gather = (U.data - 1).astype(np.int64)
        self._U = sp.csr_matrix((A.data[self._gather], U.indices, U.indptr), shape=A.shape)
        self._ps.set_phase(11)
        self._ps._call_pardiso(self._U, np.zeros((A.shape[0], 1)))

    def _solve(self, A, b, x0):
        self._U.data[:] = A.data[self._gather]
        self._ps.set_phase(23)
        x = self._ps._call_pardiso(self._U, np.asfortranarray(b.reshape(-1, 1)))
        return x.reshape(-1), 1

    def _resolve(self, A, b):
        self._ps.set_phase(33)   # solve with the factors of the last phase 23
        x = self._ps._call_pardiso(self._U, np.asfortranarray(b.reshape(-1, 1)))
        return x.reshape(-1), 1


LINEAR_SOLVERS: dict[str, type[LinearSolver]] = {
    "direct": DirectSolver,
    "cg": CGSolver,
    "pardiso": PardisoSolver,
}


@cache
def pardiso_unavailable() -> str | None:
    """Why MKL PARDISO cannot be used in this process (pypardiso missing, or MKL's library
    not loadable on this platform), or None when it can."""
    try:
        import pypardiso

        _remember_mkl(pypardiso.PyPardisoSolver())
    except (ImportError, OSError) as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def pardiso_available() -> bool:
    return pardiso_unavailable() is None


def resolve_linear_solver(name: str) -> str:
    """The solver ``name`` stands for: ``auto`` is PARDISO where it loads, else SuperLU
    (``direct``); any other name is itself."""
    if name == "auto":
        return "pardiso" if pardiso_available() else "direct"
    return name


def make_linear_solver(name: str = "auto", tolerance: float = 1e-6,
                       max_iterations: int = 1000) -> LinearSolver:
    """A solver by name; ``auto`` is PARDISO where it loads, else SuperLU
    (:func:`resolve_linear_solver`)."""
    name = resolve_linear_solver(name)
    try:
        cls = LINEAR_SOLVERS[name]
    except KeyError:
        raise ValueError(f"unknown linear solver {name!r}; expected one of "
                         f"{['auto', *LINEAR_SOLVERS]}") from None
    return cls(tolerance, max_iterations)
