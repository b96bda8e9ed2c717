"""Strain limiting by fast projection (Goldenthal et al. 2007, "Efficient simulation of
inextensible cloth"; the idea goes back to Provot 1995).

A linearized implicit step (Baraff–Witkin, Choi–Ko BDF2) only sees a spring's stiffness along
its current direction; when a step moves vertices by a good fraction of the spring length
(a flat sheet released at one step per frame), the rotation stretches springs by a second-
order amount the solve cannot see: 50 % strain on a 1e6 N/m sheet. The projection moves the
positions, with mass weighting and pins fixed, onto ``l <= (1 + ε) l0`` for every spring of
the limited sets, by a few Newton steps on the active constraints, each solving
``(J W Jᵀ) λ = C`` with ``W`` the inverse masses; velocities take the same correction / h.
Internal corrections: linear momentum is unchanged where no pin is involved.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .forces import SpringSet


class StrainLimiter:
    """Projects states onto ``strain <= limit`` for the given spring sets.

    Parameters
    ----------
    springs : the spring sets to limit (usually the structural set).
    inv_mass : (n,) 1/kg, 0 for pinned vertices.
    limit : largest allowed engineering strain (0.1 = 10 % stretch).
    max_iterations : Newton steps per projection.

    Work counters: ``n_projections`` (steps that needed one), ``n_iterations``.
    """

    def __init__(self, springs: list[SpringSet], inv_mass: np.ndarray, limit: float,
                 max_iterations: int = 8):
        self.edges = np.concatenate([s.edges for s in springs])
        self.l0 = np.concatenate([s.l0 for s in springs])
        self.w = np.asarray(inv_mass, np.float64)
        self.limit = float(limit)
        self.max_iterations = int(max_iterations)
        self.n_projections = 0
        self.n_iterations = 0
        # a spring between two pinned vertices cannot be corrected: leave it out
        self._movable = (self.w[self.edges[:, 0]] + self.w[self.edges[:, 1]]) > 0

    def project(self, x: np.ndarray) -> np.ndarray:
        """Positions (n, 3) with every limited spring within the strain limit (to 1e-3 of the
        limit), or as close as ``max_iterations`` gets."""
        target = (1.0 + self.limit) * self.l0
        x = x.copy()
        n = len(x)
        projected = False
        for _ in range(self.max_iterations):
            i, j = self.edges[:, 0], self.edges[:, 1]
            d = x[i] - x[j]
            length = np.linalg.norm(d, axis=1)
            active = np.flatnonzero((length > target * (1.0 + 1e-3)) & self._movable)
            if not len(active):
                break
            projected = True
            self.n_iterations += 1
            ai, aj = i[active], j[active]
            u = d[active] / length[active, None]
            c = length[active] - target[active]
            a = len(active)
            rows = np.repeat(np.arange(a), 6)
            cols = np.concatenate([3 * ai[:, None] + np.arange(3), 3 * aj[:, None] + np.arange(3)],
                                  axis=1).ravel()
            vals = np.concatenate([u, -u], axis=1).ravel()
            J = sp.csr_matrix((vals, (rows, cols)), shape=(a, 3 * n))
            W = sp.diags(np.repeat(self.w, 3))
            S = (J @ W @ J.T).tocsc()
            S = S + sp.diags(np.full(a, 1e-12 * S.diagonal().max()))
            lam = spla.splu(S, permc_spec="MMD_AT_PLUS_A").solve(c)
            x -= (W @ (J.T @ lam)).reshape(n, 3)
        self.n_projections += projected
        return x
