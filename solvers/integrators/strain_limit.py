"""Strain limiting by fast projection (Goldenthal et al. 2007, "Efficient simulation of
inextensible cloth"; the idea goes back to Provot 1995), for springs and for membrane
triangles (the continuum version limits a triangle's largest principal stretch, as in
Thomaszewski, Pabst & Straßer 2009, "Continuum-based strain limiting").

A linearized implicit step (Baraff–Witkin, Choi–Ko BDF2) only sees a spring's stiffness along
its current direction; when a step moves vertices by a good fraction of the spring length
(a flat sheet released at one step per frame), the rotation stretches springs by a second-
order amount the solve cannot see: 50 % strain on a 1e6 N/m sheet. The same holds for a
membrane triangle. The projection moves the positions, with mass weighting and pins fixed,
onto ``stretch <= 1 + ε`` for every limited element, by a few Newton steps on the active
constraints, each solving ``(J W Jᵀ) λ = C`` with ``W`` the inverse masses; then the elements
at the limit lose their stretching rate (a mass-weighted velocity projection, which never
adds kinetic energy). Internal corrections: linear momentum is unchanged where no pin is
involved.

An element's stretch is dimensionless: ``l / l0`` for a spring, the largest singular value
σ₁ of the deformation gradient ``F`` (3×2) for a triangle, whose gradient is
``∂σ₁/∂x_a = (v₁·B_a) u₁`` (``F = Σ_a x_a ⊗ B_a``, ``u₁, v₁`` the singular vectors).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from solvers.fem import Membrane
from solvers.forces import SpringSet
from solvers.model import ClothModel


class _SpringFamily:
    """Springs as limited elements: stretch ``l / l0``, gradient ``± d / l0``."""

    def __init__(self, springs):
        self.elements = np.concatenate([s.edges for s in springs]).reshape(-1, 2)
        self.l0 = np.concatenate([s.l0 for s in springs])

    def stretch(self, x, idx=None):
        e = self.elements if idx is None else self.elements[idx]
        l0 = self.l0 if idx is None else self.l0[idx]
        return np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1) / l0

    def gradients(self, x, idx):
        """Stretch (a,) and its gradient (a, 2, 3) for the elements ``idx``."""
        e, l0 = self.elements[idx], self.l0[idx]
        d = x[e[:, 0]] - x[e[:, 1]]
        length = np.linalg.norm(d, axis=1)
        u = d / (length * l0)[:, None]
        return length / l0, np.stack([u, -u], axis=1)


class _TriangleFamily:
    """Membrane triangles as limited elements, two per triangle: the stretches σ₁ >= σ₂ of
    F (its singular values), gradients ``(v_k·B_a) u_k``. Limiting both, not just σ₁, keeps
    the projection from zig-zagging where the two swap (an isotropic stretch)."""

    def __init__(self, membranes):
        tris = np.concatenate([m.tris for m in membranes]).reshape(-1, 3)
        self.m = len(tris)
        self.elements = np.concatenate([tris, tris])           # σ₁ rows, then σ₂ rows
        self.B = np.concatenate([m.B for m in membranes]).reshape(-1, 3, 2)

    def _svd(self, x, tri):
        """F, singular values (σ₁, σ₂) and right singular vectors (v₁, v₂) of triangles."""
        B = self.B[tri]
        F = np.einsum("mai,mak->mik", x[self.elements[:self.m][tri]], B)   # (m, 3, 2)
        a = np.einsum("mi,mi->m", F[:, :, 0], F[:, :, 0])
        b = np.einsum("mi,mi->m", F[:, :, 0], F[:, :, 1])
        c = np.einsum("mi,mi->m", F[:, :, 1], F[:, :, 1])
        r = np.hypot(0.5 * (a - c), b)
        mean = 0.5 * (a + c)
        sig = np.sqrt(np.maximum(np.stack([mean + r, mean - r], axis=1), 0.0))   # (m, 2)
        # eigenvector of FᵀF for λ₁: the better conditioned of (λ₁ - c, b) and (b, λ₁ - a);
        # at an isotropic stretch (r = 0) every direction is one and (1, 0) is taken
        v1 = np.where((a >= c)[:, None], np.stack([mean + r - c, b], axis=1),
                      np.stack([b, mean + r - a], axis=1))
        norm = np.linalg.norm(v1, axis=1)
        ok = norm > 0
        v1 = np.where(ok[:, None], v1 / np.where(ok, norm, 1.0)[:, None], [1.0, 0.0])
        v2 = np.stack([-v1[:, 1], v1[:, 0]], axis=1)
        return F, sig, np.stack([v1, v2], axis=1), B             # V (m, 2 (k), 2)

    def stretch(self, x, idx=None):
        if idx is None:
            return self._svd(x, slice(None))[1].T.ravel()
        idx = np.asarray(idx)
        return self._svd(x, idx % self.m)[1][np.arange(len(idx)), idx // self.m]

    def gradients(self, x, idx):
        """Stretches (a,) and their gradients (a, 3, 3) for the elements ``idx``."""
        idx = np.asarray(idx)
        k = idx // self.m
        F, sig, V, B = self._svd(x, idx % self.m)
        rows = np.arange(len(idx))
        sigma, v = sig[rows, k], V[rows, k]
        u = np.einsum("mik,mk->mi", F, v) / np.where(sigma > 0, sigma, 1.0)[:, None]
        coef = np.einsum("mak,mk->ma", B, v)                     # v_k·B_a, (a, 3)
        return sigma, coef[:, :, None] * u[:, None, :]


class StrainLimiter:
    """Projects states onto ``strain <= limit`` for the given spring sets and membranes.

    Parameters
    ----------
    springs : the spring sets to limit (usually the structural set); may be empty.
    inv_mass : (n,) 1/kg, 0 for pinned vertices.
    limit : largest allowed engineering strain (0.1 = 10 % stretch): ``l <= (1 + limit) l0``
        for a spring, ``σ₁(F) <= 1 + limit`` for a triangle.
    max_iterations : Newton steps per projection.
    membranes : ``solvers.fem.Membrane`` terms whose triangles are limited too.

    Work counters: ``n_projections`` (steps that needed one), ``n_iterations``.
    """

    def __init__(self, springs, inv_mass: np.ndarray, limit: float,
                 max_iterations: int = 32, membranes=()):
        self.families = []
        if len(springs):
            self.families.append(_SpringFamily(list(springs)))
        if len(membranes):
            self.families.append(_TriangleFamily(list(membranes)))
        if not self.families:
            raise ValueError("strain limiter: nothing to limit (no springs, no membranes)")
        self.w = np.asarray(inv_mass, np.float64)
        self.limit = float(limit)
        self.max_iterations = int(max_iterations)
        self.n_projections = 0
        self.n_iterations = 0
        # an element whose vertices are all pinned cannot be corrected: leave it out
        self._movable = [self.w[f.elements].sum(axis=1) > 0 for f in self.families]

    @property
    def n_elements(self) -> int:
        return sum(len(f.elements) for f in self.families)

    def _stretches(self, x):
        """Stretch of every element of every family, concatenated (non-movable ones as 0)."""
        return np.concatenate([np.where(mv, f.stretch(x), 0.0)
                               for f, mv in zip(self.families, self._movable)])

    def _system(self, x, active):
        """Constraint gradients J (a, 3n) and stretches of the ``active`` elements (indices
        into the concatenation of the families), and ``S = J W Jᵀ`` factored (regularized
        against dependent constraints)."""
        n = len(x)
        vals, rows, cols, data = [], [], [], []
        start = row0 = 0
        for f in self.families:
            m = len(f.elements)
            idx = active[(active >= start) & (active < start + m)] - start
            start += m
            if not len(idx):
                continue
            s, g = f.gradients(x, idx)
            k = f.elements.shape[1]
            vals.append(s)
            rows.append(np.repeat(row0 + np.arange(len(idx)), 3 * k))
            cols.append((3 * f.elements[idx][:, :, None] + np.arange(3)).ravel())
            data.append(g.ravel())
            row0 += len(idx)
        J = sp.csr_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(row0, 3 * n))
        S = (J @ self._W(n) @ J.T).tocsc()
        S = S + sp.diags(np.full(row0, 1e-12 * S.diagonal().max()))
        return J, np.concatenate(vals), spla.splu(S, permc_spec="MMD_AT_PLUS_A")

    @staticmethod
    def _merit(stretch, target):
        """Sum of squared overshoots: what a projection step must lower to be accepted."""
        return float(np.sum(np.maximum(stretch - target, 0.0) ** 2))

    def _W(self, n):
        return sp.diags(np.repeat(self.w, 3))

    def project(self, x: np.ndarray) -> np.ndarray:
        """Positions (n, 3) with every limited element within the strain limit (to 1e-3 of
        the limit), or as close as ``max_iterations`` gets.

        Each Newton step is accepted at the largest of the fractions 1, 1/2, 1/4, 1/8 that
        lowers the sum of squared overshoots, so the iterates only improve; where none does
        (the limit cannot be met, e.g. pins pulled apart beyond it), the projection stops at
        the best iterate so far."""
        target = 1.0 + self.limit
        x = x.copy()
        n = len(x)
        projected = False
        # a sticky active set: an element projected once keeps its stretch to first order in
        # later iterations, instead of being pushed over the limit again (zig-zag)
        sticky = np.zeros(self.n_elements, bool)
        stretch = self._stretches(x)
        merit = self._merit(stretch, target)
        for _ in range(self.max_iterations):
            over = stretch > target * (1.0 + 1e-3)
            if not over.any() or not np.isfinite(merit):
                break
            sticky |= over
            active = np.flatnonzero(sticky)
            projected = True
            self.n_iterations += 1
            J, s, lu = self._system(x, active)
            dx = (self._W(n) @ (J.T @ lu.solve(np.maximum(s - target, 0.0)))).reshape(n, 3)
            for alpha in (1.0, 0.5, 0.25, 0.125):
                trial = x - alpha * dx
                trial_stretch = self._stretches(trial)
                trial_merit = self._merit(trial_stretch, target)
                if trial_merit < merit:             # NaN compares False: rejected
                    break
            else:
                break
            x, stretch, merit = trial, trial_stretch, trial_merit
        self.n_projections += projected
        return x

    def exceeded(self, x: np.ndarray) -> bool:
        """Whether an element is beyond the limit (by more than ``project``'s 1e-3)."""
        return bool(np.any(self._stretches(x) > (1.0 + self.limit) * (1.0 + 1e-3)))

    def limit_velocity(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Velocities (n, 3) without the stretching rate of the elements at the limit.

        ``v - W Jᵀ (J W Jᵀ)⁻¹ J v`` over the elements at the limit that are still stretching:
        the mass-weighted orthogonal projection onto ``J v = 0``, so kinetic energy never
        grows (unlike a ``Δx / h`` velocity update, which feeds the projection's displacement
        back as energy where the limit cannot be met, e.g. pins pulled apart).
        """
        near = np.flatnonzero(self._stretches(x) >= (1.0 + self.limit) * (1.0 - 1e-3))
        if not len(near):
            return v
        J_near, _, _ = self._system(x, near)
        active = np.zeros(len(near), bool)
        v = v.reshape(-1)
        scale = 1e-12 * (1.0 + np.abs(v).max())
        for _ in range(self.max_iterations):
            # grow the set: projecting some elements can start others stretching
            stretching = (J_near @ v) > scale
            if not np.any(stretching & ~active):
                break
            active |= stretching
            J, _, lu = self._system(x, near[active])
            v = v - self._W(len(x)) @ (J.T @ lu.solve(J @ v))
        return v.reshape(-1, 3)


def model_limiter(model: ClothModel, limit: float) -> StrainLimiter | None:
    """The limiter of an integrator's ``strain_limit`` option: the spring sets and membrane
    triangles of ``model.strain_terms`` (the flagged ones, or every spring set if none is
    flagged) at ``strain <= limit`` (dimensionless), pinned vertices fixed. None for
    ``limit = 0`` or a model with neither springs nor membranes."""
    if limit <= 0:
        return None
    structural = [t for t in model.strain_terms if isinstance(t, SpringSet)]
    membranes = [t for t in model.strain_terms if isinstance(t, Membrane)]
    if not (structural or membranes):
        return None
    inv_mass = np.where(model.free, 1.0 / model.mass, 0.0)
    return StrainLimiter(list(structural), inv_mass, limit, membranes=membranes)
