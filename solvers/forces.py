"""Force terms: one small object per force type, vectorized over its elements.

Every term gives forces ``(n, 3)`` in N, its potential energy in J where one exists, and its
Jacobian blocks as 3×3 block triplets. A block pattern is static for the whole shot: entry ``e``
of a pattern adds ``sign[e] * raw[src[e]]`` to block ``(rows[e], cols[e])`` of the 3n × 3n
matrix, so a term returns only its distinct raw blocks each step (a spring returns one block
for its four entries) and the assembler scatters them into a CSR pattern computed once.

Sign convention: the Jacobians are of the *force*, ``df/dx`` and ``df/dv``. The implicit
integrators solve with ``M - h df/dv - h² df/dx``; for that matrix to stay symmetric positive
definite the terms return, by default (``exact=False``), the definite part of ``df/dx``
(compressed springs' geometric stiffness clamped, as Baraff–Witkin and Choi–Ko do) while the
forces stay exact. ``exact=True`` gives the true derivative, which the tests compare with
finite differences.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from . import kernels

_EYE = np.eye(3)
_NO_V = np.zeros((0, 3))


@dataclass(frozen=True)
class BlockPattern:
    """Static pattern of 3×3 Jacobian blocks.

    rows, cols : (e,) int64 vertex indices of each block entry.
    src : (e,) int64 index into the raw blocks the term returns.
    sign : (e,) float64, +1 or -1.
    """

    rows: np.ndarray
    cols: np.ndarray
    src: np.ndarray
    sign: np.ndarray


def dense_jacobian(pattern: BlockPattern, raw: np.ndarray, n: int) -> np.ndarray:
    """The (3n, 3n) dense matrix of a block pattern and its raw blocks (tests and debugging)."""
    J = np.zeros((n, 3, n, 3))
    np.add.at(J, (pattern.rows, slice(None), pattern.cols, slice(None)),
              pattern.sign[:, None, None] * raw[pattern.src])
    return J.reshape(3 * n, 3 * n)


def _scatter_matrix(n: int, i: np.ndarray, j: np.ndarray | None = None) -> sp.csr_matrix:
    """Sparse (n, k) incidence with +1 at row i[e] and -1 at row j[e], so ``C @ f`` accumulates
    per-element forces onto vertices in one sparse product."""
    k = len(i)
    cols = np.arange(k)
    if j is None:
        return sp.csr_matrix((np.ones(k), (i, cols)), shape=(n, k))
    data = np.concatenate([np.ones(k), -np.ones(k)])
    return sp.csr_matrix((data, (np.concatenate([i, j]), np.concatenate([cols, cols]))),
                         shape=(n, k))


class ForceTerm:
    """Base class of the force terms.

    A subclass sets ``name`` and its block patterns ``pattern_x`` / ``pattern_v`` (None where
    the term contributes no such Jacobian to the implicit matrix) and implements ``forces``;
    where it has them, ``energy``, ``dissipation`` and the Jacobian blocks. The optional hooks
    below have defaults that do nothing, so callers call them (or read the flags) on every
    term without asking what it is.

    Attributes
    ----------
    name : the term's name (reports, error messages); never used to select terms.
    potential_form : True where the force is exactly ``-dU/dx - dR/dv`` of ``energy`` and
        ``dissipation``; Newton's merit function lags the other terms (wind).
    limit_strain : True where ``strain`` measures the stretch that ``ClothModel.max_strain``
        reports and the implicit integrators' strain limiter projects (the structural
        springs, membranes).
    plastic : True where ``update_plasticity`` changes the term's rest state.
    pattern_x, pattern_v : the static patterns of ``jacobian_x`` and ``jacobian_v``.
    """

    name: str = "force"
    potential_form: bool = True
    limit_strain: bool = False
    plastic: bool = False
    pattern_x: BlockPattern | None = None
    pattern_v: BlockPattern | None = None

    @property
    def pattern_x_exact(self) -> BlockPattern | None:
        """Pattern of the exact ``df/dx`` (defaults to the one assembled)."""
        return self.pattern_x

    def forces(self, x: np.ndarray, v: np.ndarray, t: float) -> np.ndarray:
        """Forces (n, 3) in N at positions x (n, 3) m, velocities v (n, 3) m/s, time t s."""
        raise NotImplementedError

    def energy(self, x: np.ndarray, t: float) -> float:
        """Potential energy in J (0 for terms that have none)."""
        return 0.0

    def dissipation(self, x: np.ndarray, v: np.ndarray) -> float:
        """Rayleigh dissipation function R in W (half the dissipated power for linear damping),
        with ``-dR/dv`` the damping force."""
        return 0.0

    def jacobian_x(self, x, v, t, exact: bool = False) -> np.ndarray | None:
        """Raw ``df/dx`` blocks (k, 3, 3) in N/m on ``pattern_x`` (``pattern_x_exact`` with
        ``exact``), or None where that pattern is None."""
        return None

    def jacobian_v(self, x, v, t) -> np.ndarray | None:
        """Raw ``df/dv`` blocks (k, 3, 3) in N·s/m on ``pattern_v``, or None where it is None."""
        return None

    def strain(self, x: np.ndarray) -> np.ndarray:
        """Engineering strain (m,), dimensionless, of each of the term's m elements at
        positions x (n, 3); an empty array for terms without a stretch measure."""
        return np.zeros(0)

    def force_rate(self, x: np.ndarray, v: np.ndarray, t: float) -> np.ndarray | None:
        """Explicit time derivative ``∂f/∂t`` (n, 3) in N/s at fixed x and v that implicit
        integrators add to their linearization, or None for none (the default)."""
        return None

    def update_plasticity(self, x: np.ndarray, dt: float) -> None:
        """Update the rest state after a step of dt s ending at positions x (n, 3); does
        nothing unless ``plastic``."""

    def get_state(self) -> dict[str, np.ndarray]:
        """The state the term changes during a run (a plastic term's rest state, the work
        counters of a term that keeps any), as copies of numpy arrays by name, for a
        checkpoint; empty (the default) for a term whose state is fixed when it is built."""
        return {}

    def set_state(self, saved: Mapping[str, np.ndarray]) -> None:
        """Restore what ``get_state`` returned, on a term built like this one. The default
        accepts only an empty mapping (a ValueError otherwise)."""
        if saved:
            raise ValueError(f"{self.name}: keeps no state, got {sorted(saved)}")


def check_state_keys(part, saved: Mapping) -> None:
    """A ValueError naming both key sets when ``saved`` does not hold exactly the keys of
    ``part.get_state()`` (the state of another part, or of another version): for parts that
    restore their state by key (contact's counters; a checkpoint's check of each saved part)."""
    expected = set(part.get_state())
    if set(saved) != expected:
        raise ValueError(f"{type(part).__name__}: state keys {sorted(saved)}, expected "
                         f"{sorted(expected)}")


def _pair_pattern(edges: np.ndarray) -> BlockPattern:
    """The four blocks of a two-vertex element sharing one raw block J: (i,i) +J, (i,j) -J,
    (j,i) -J, (j,j) +J."""
    i, j = edges[:, 0], edges[:, 1]
    k = np.arange(len(edges))
    return BlockPattern(
        rows=np.concatenate([i, i, j, j]), cols=np.concatenate([i, j, i, j]),
        src=np.tile(k, 4), sign=np.concatenate([np.ones(len(k)), -np.ones(2 * len(k)),
                                                np.ones(len(k))]))


class SpringSet(ForceTerm):
    """Spring-dampers between vertex pairs (structural, shear or bend).

    ``f1 = -[k_s (l - l0) + k_d ((v1 - v2)·d)] d``, ``f2 = -f1``, ``d = (x1 - x2)/l``.
    Energy ``½ k_s (l - l0)²`` per spring; dissipation ``½ k_d ((v1 - v2)·d)²``.

    Parameters
    ----------
    name : the set's name.
    edges : (k, 2) vertex pairs.
    rest_length : (k,) m, > 0.
    stiffness : (k,) or scalar, N/m.
    damping : (k,) or scalar, N·s/m.
    n : vertex count.
    compiled : None, True or False: forces by the numba kernel (None: where available;
        the vectorized numpy version is the oracle, equal to round-off).
    limit_strain : whether this set's stretch is measured and limited (see ``ForceTerm``);
        the scene builder flags the structural set.
    """

    def __init__(self, name, edges, rest_length, stiffness, damping, n, compiled=None,
                 limit_strain=False):
        self.name = name
        self.limit_strain = bool(limit_strain)
        self.edges = np.ascontiguousarray(edges, dtype=np.int64).reshape(-1, 2)
        k = len(self.edges)
        self.l0 = np.broadcast_to(np.asarray(rest_length, np.float64), (k,)).copy()
        self.ks = np.broadcast_to(np.asarray(stiffness, np.float64), (k,)).copy()
        self.kd = np.broadcast_to(np.asarray(damping, np.float64), (k,)).copy()
        if np.any(self.l0 <= 0):
            raise ValueError(f"{name}: springs of zero rest length (coincident vertices)")
        if np.any(self.ks < 0) or np.any(self.kd < 0):
            raise ValueError(f"{name}: stiffness and damping must be non-negative")
        self.n = n
        self.compiled = kernels.use_compiled(compiled)
        self._i = np.ascontiguousarray(self.edges[:, 0])
        self._j = np.ascontiguousarray(self.edges[:, 1])
        self._C = _scatter_matrix(n, self._i, self._j)
        self.pattern_x = _pair_pattern(self.edges)
        self.pattern_v = self.pattern_x if np.any(self.kd > 0) else None

    @classmethod
    def at_rest(cls, name, edges, rest_positions, stiffness, damping, compiled=None,
                limit_strain=False):
        """Springs whose rest lengths are the distances in ``rest_positions`` (n, 3)."""
        edges = np.asarray(edges, np.int64).reshape(-1, 2)
        l0 = np.linalg.norm(rest_positions[edges[:, 0]] - rest_positions[edges[:, 1]], axis=1)
        return cls(name, edges, l0, stiffness, damping, len(rest_positions), compiled,
                   limit_strain)

    def _geometry(self, x):
        """Unit directions (0 for a spring whose ends coincide: it has none, and gets no
        force) and lengths."""
        x12 = x[self._i] - x[self._j]
        length = np.sqrt(np.einsum("ij,ij->i", x12, x12))
        return x12 / np.where(length > 0, length, 1.0)[:, None], length

    def strain(self, x: np.ndarray) -> np.ndarray:
        """Engineering strain ``(l - l0) / l0`` of each spring (k,)."""
        return self._geometry(x)[1] / self.l0 - 1.0

    def forces(self, x, v, t=0.0):
        if self.compiled:
            out = np.zeros((self.n, 3))
            with_d = self.pattern_v is not None
            kernels.spring_forces(np.ascontiguousarray(x, np.float64),
                                  np.ascontiguousarray(v, np.float64) if with_d else _NO_V,
                                  self._i, self._j, self.l0, self.ks, self.kd, with_d, out)
            return out
        d, length = self._geometry(x)
        s = self.ks * (length - self.l0)
        if self.pattern_v is not None:
            v12 = v[self._i] - v[self._j]
            s = s + self.kd * np.einsum("ij,ij->i", v12, d)
        return self._C @ (-s[:, None] * d)

    def energy(self, x, t=0.0):
        _, length = self._geometry(x)
        return 0.5 * float(np.sum(self.ks * (length - self.l0) ** 2))

    def dissipation(self, x, v):
        d, _ = self._geometry(x)
        rate = np.einsum("ij,ij->i", v[self._i] - v[self._j], d)
        return 0.5 * float(np.sum(self.kd * rate**2))

    def jacobian_x(self, x, v, t=0.0, exact=False):
        """``∂f1/∂x1`` per spring (k, 3, 3).

        Elastic part ``-k_s [d dᵀ + (1 - l0/l)(I - d dᵀ)]``; with ``exact=False`` the factor
        ``1 - l0/l`` is clamped at 0 (compressed springs keep only their axial stiffness), so
        ``-df/dx`` is positive semi-definite. ``exact=True`` adds the damping force's
        position derivative ``-k_d/l [d (v12ᵀ P) + (v12·d) P]`` with ``P = I - d dᵀ``.
        """
        d, length = self._geometry(x)
        ddT = d[:, :, None] * d[:, None, :]
        P = _EYE - ddT
        geo = np.where(length > 0, 1.0 - self.l0 / np.where(length > 0, length, 1.0), 0.0)
        if not exact:
            geo = np.maximum(geo, 0.0)
        J = -self.ks[:, None, None] * (ddT + geo[:, None, None] * P)
        if exact and self.pattern_v is not None:
            v12 = v[self._i] - v[self._j]
            rate = np.einsum("ij,ij->i", v12, d)
            v12P = np.einsum("ij,ijk->ik", v12, P)
            J -= (self.kd / np.where(length > 0, length, np.inf))[:, None, None] * (
                d[:, :, None] * v12P[:, None, :] + rate[:, None, None] * P)
        return J

    def jacobian_v(self, x, v, t=0.0):
        """``∂f1/∂v1 = -k_d d dᵀ`` per spring (k, 3, 3)."""
        if self.pattern_v is None:
            return None
        d, _ = self._geometry(x)
        return -self.kd[:, None, None] * (d[:, :, None] * d[:, None, :])


class Gravity(ForceTerm):
    """Uniform gravity ``f_i = m_i g``; energy ``-Σ m_i g·x_i``.

    Attributes
    ----------
    g : (3,) gravitational acceleration in m/s².
    """

    name = "gravity"

    def __init__(self, mass: np.ndarray, g):
        self.g = np.asarray(g, np.float64).reshape(3)
        self._f = np.asarray(mass, np.float64)[:, None] * self.g

    def forces(self, x, v, t=0.0):
        return self._f.copy()

    def energy(self, x, t=0.0):
        return -float(np.sum(self._f * x))


class AirDrag(ForceTerm):
    """Linear air drag ``f_i = -b A_i v_i`` (b in kg/(m²·s), A_i the vertex's lumped area), so
    it converges under refinement. Dissipation ``½ b Σ A_i |v_i|²``."""

    name = "air_drag"

    def __init__(self, vertex_area: np.ndarray, coefficient: float):
        self.c = float(coefficient) * np.asarray(vertex_area, np.float64)
        n = len(self.c)
        k = np.arange(n)
        self.pattern_v = BlockPattern(k, k, k, np.ones(n))

    def forces(self, x, v, t=0.0):
        return -self.c[:, None] * v

    def dissipation(self, x, v):
        return 0.5 * float(np.sum(self.c * np.einsum("ij,ij->i", v, v)))

    def jacobian_v(self, x, v, t=0.0):
        return -self.c[:, None, None] * _EYE


def _skew(a: np.ndarray) -> np.ndarray:
    """Cross-product matrices [a]× (k, 3, 3)."""
    S = np.zeros(a.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -a[..., 2], a[..., 1]
    S[..., 1, 0], S[..., 1, 2] = a[..., 2], -a[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -a[..., 1], a[..., 0]
    return S


class Wind(ForceTerm):
    """Wind on each triangle through its normal.

    ``f_tri = c A ((w - v_tri)·n) n``, split equally over the three vertices; ``w`` the wind
    velocity at time t (m/s), ``v_tri`` the mean vertex velocity, ``A`` the area, ``n`` the unit
    normal and ``c`` a drag coefficient in kg/(m²·s). With the area vector ``a = A n`` this is
    ``c ((u·a)/|a|) a`` with ``u = w - v_tri``.

    The velocity Jacobian ``-(c A / 9) n nᵀ`` (per vertex pair of a triangle) is symmetric
    negative semi-definite and goes into the implicit matrix. The position Jacobian is exact
    (``exact=True``) but not symmetric, so like Blender's solver the implicit matrix leaves it
    out (``pattern_x`` is None) and wind's position dependence is explicit.

    ``compiled``: None, True or False: forces by the numba kernel (None: where available;
    the vectorized numpy version is the oracle, equal to round-off). ``velocities``
    (optional): the wind velocity at many times at once, ``(k,) s -> (k, 3) m/s``, for the
    compiled leapfrog, which takes the wind at every step of a frame in one call.
    """

    name = "wind"
    potential_form = False

    def __init__(self, triangles: np.ndarray, velocity: Callable[[float], np.ndarray],
                 coefficient: float, n: int, compiled=None,
                 velocities: Callable[[np.ndarray], np.ndarray] | None = None):
        self.compiled = kernels.use_compiled(compiled)
        self.velocities = velocities
        self.n = n
        self.tris = np.ascontiguousarray(triangles, np.int64)
        self.velocity = velocity
        self.c = float(coefficient)
        m = len(self.tris)
        t = np.arange(m)
        rows = np.concatenate([self.tris[:, a] for a in range(3) for _ in range(3)])
        cols = np.concatenate([self.tris[:, b] for _ in range(3) for b in range(3)])
        self.pattern_v = BlockPattern(rows, cols, np.tile(t, 9), np.ones(9 * m))
        # exact dfdx: d f_i / d x_k is the same for every i of the triangle: raw (m, 3) by k
        src = np.concatenate([3 * t + b for _ in range(3) for b in range(3)])
        self._pattern_x_exact = BlockPattern(rows, cols, src, np.ones(9 * m))
        self._C = sp.csr_matrix((np.ones(3 * m), (self.tris.T.ravel(), np.tile(t, 3))),
                                shape=(n, m))

    @property
    def pattern_x_exact(self):
        return self._pattern_x_exact

    def _area_vectors(self, x):
        a, b, c = (x[self.tris[:, k]] for k in range(3))
        return 0.5 * np.cross(b - a, c - a), b - a, c - a

    def forces(self, x, v, t=0.0):
        if self.compiled:
            out = np.zeros((self.n, 3))
            kernels.wind_forces(np.ascontiguousarray(x, np.float64),
                                np.ascontiguousarray(v, np.float64), self.tris, self.c,
                                np.asarray(self.velocity(t), np.float64), True, out)
            return out
        a, _, _ = self._area_vectors(x)
        area = np.linalg.norm(a, axis=1)
        u = np.asarray(self.velocity(t), np.float64) - v[self.tris].mean(axis=1)
        coeff = np.divide(self.c * np.einsum("ij,ij->i", u, a), area,
                          out=np.zeros_like(area), where=area > 0)
        return self._C @ (coeff[:, None] * a / 3.0)

    def jacobian_v(self, x, v, t=0.0):
        a, _, _ = self._area_vectors(x)
        area = np.linalg.norm(a, axis=1)
        inv = np.divide(1.0, area, out=np.zeros_like(area), where=area > 0)
        return -(self.c / 9.0) * inv[:, None, None] * (a[:, :, None] * a[:, None, :])

    def jacobian_x(self, x, v, t=0.0, exact=False):
        if not exact:
            return None
        a, e1, e2 = self._area_vectors(x)
        area = np.linalg.norm(a, axis=1)
        inv = np.divide(1.0, area, out=np.zeros_like(area), where=area > 0)
        u = np.asarray(self.velocity(t), np.float64) - v[self.tris].mean(axis=1)
        ua = np.einsum("ij,ij->i", u, a)
        # d f_tri / d a = c [a uᵀ/|a| + (u·a)/|a| I - (u·a) a aᵀ/|a|³]
        dfda = self.c * (inv[:, None, None] * a[:, :, None] * u[:, None, :]
                         + (ua * inv)[:, None, None] * _EYE
                         - (ua * inv**3)[:, None, None] * a[:, :, None] * a[:, None, :])
        # d a / d x_k: ½[x_c - x_b]×, -½[e2]×, ½[e1]×
        da = np.stack([0.5 * _skew(e2 - e1), -0.5 * _skew(e2), 0.5 * _skew(e1)], axis=1)
        return (np.einsum("mij,mkjl->mkil", dfda, da) / 3.0).reshape(-1, 3, 3)
