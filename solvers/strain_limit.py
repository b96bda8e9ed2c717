"""Strain limiting by fast projection (Goldenthal et al. 2007, "Efficient simulation of
inextensible cloth"; the idea goes back to Provot 1995).

A linearized implicit step (Baraff–Witkin, Choi–Ko BDF2) only sees a spring's stiffness along
its current direction; when a step moves vertices by a good fraction of the spring length
(a flat sheet released at one step per frame), the rotation stretches springs by a second-
order amount the solve cannot see: 50 % strain on a 1e6 N/m sheet. The projection moves the
positions, with mass weighting and pins fixed, onto ``l <= (1 + ε) l0`` for every spring of
the limited sets, by a few Newton steps on the active constraints, each solving
``(J W Jᵀ) λ = C`` with ``W`` the inverse masses; then the springs at the limit lose their
stretching rate (a mass-weighted velocity projection, which never adds kinetic energy).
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

    def _system(self, x, active):
        """Constraint gradients J (a, 3n), unit directions and lengths of ``active`` springs,
        and ``S = J W Jᵀ`` factored (regularized against dependent constraints)."""
        n = len(x)
        ai, aj = self.edges[active, 0], self.edges[active, 1]
        d = x[ai] - x[aj]
        length = np.linalg.norm(d, axis=1)
        u = d / length[:, None]
        a = len(active)
        rows = np.repeat(np.arange(a), 6)
        cols = np.concatenate([3 * ai[:, None] + np.arange(3), 3 * aj[:, None] + np.arange(3)],
                              axis=1).ravel()
        J = sp.csr_matrix((np.concatenate([u, -u], axis=1).ravel(), (rows, cols)),
                          shape=(a, 3 * n))
        S = (J @ self._W(n) @ J.T).tocsc()
        S = S + sp.diags(np.full(a, 1e-12 * S.diagonal().max()))
        return J, length, spla.splu(S, permc_spec="MMD_AT_PLUS_A")

    def _W(self, n):
        return sp.diags(np.repeat(self.w, 3))

    def _lengths(self, x):
        return np.linalg.norm(x[self.edges[:, 0]] - x[self.edges[:, 1]], axis=1)

    def project(self, x: np.ndarray) -> np.ndarray:
        """Positions (n, 3) with every limited spring within the strain limit (to 1e-3 of the
        limit), or as close as ``max_iterations`` gets."""
        target = (1.0 + self.limit) * self.l0
        x = x.copy()
        n = len(x)
        projected = False
        # a sticky active set: a spring projected once keeps its length to first order in
        # later iterations, instead of being pushed over the limit again (zig-zag)
        sticky = np.zeros(len(self.l0), bool)
        # where the limit cannot be met (pins pulled apart beyond it) the iterates may grow:
        # keep the one with the smallest overshoot
        best, best_over = x.copy(), np.inf
        for _ in range(self.max_iterations):
            lengths = self._lengths(x)
            over = (lengths > target * (1.0 + 1e-3)) & self._movable
            worst = float(np.max(np.where(self._movable, lengths / target, 0.0)))
            if not np.isfinite(worst) or worst > best_over:
                x = best
                break
            best, best_over = x.copy(), worst
            if not over.any():
                break
            sticky |= over
            active = np.flatnonzero(sticky)
            projected = True
            self.n_iterations += 1
            J, length, lu = self._system(x, active)
            lam = lu.solve(np.maximum(length - target[active], 0.0))
            x -= (self._W(n) @ (J.T @ lam)).reshape(n, 3)
        else:
            final = float(np.max(np.where(self._movable, self._lengths(x) / target, 0.0)))
            if not np.isfinite(final) or final > best_over:
                x = best
        self.n_projections += projected
        return x

    def limit_velocity(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Velocities (n, 3) without the stretching rate of the springs at the limit.

        ``v - W Jᵀ (J W Jᵀ)⁻¹ J v`` over the springs at the limit that are still stretching:
        the mass-weighted orthogonal projection onto ``J v = 0``, so kinetic energy never
        grows (unlike a ``Δx / h`` velocity update, which feeds the projection's displacement
        back as energy where the limit cannot be met, e.g. pins pulled apart).
        """
        target = (1.0 + self.limit) * self.l0
        near = np.flatnonzero((self._lengths(x) >= target * (1.0 - 1e-3)) & self._movable)
        if not len(near):
            return v
        J_near, _, _ = self._system(x, near)
        active = np.zeros(len(near), bool)
        v = v.reshape(-1)
        scale = 1e-12 * (1.0 + np.abs(v).max())
        for _ in range(self.max_iterations):
            # grow the set: projecting some springs can start others stretching
            stretching = (J_near @ v) > scale
            if not np.any(stretching & ~active):
                break
            active |= stretching
            J, _, lu = self._system(x, near[active])
            v = v - self._W(len(x)) @ (J.T @ lu.solve(J @ v))
        return v.reshape(-1, 3)
