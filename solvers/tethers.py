"""Zero-length tethers: soft pins (a vertex held to a moving target) and sewing stitches (two
vertices pulled together).

Both follow ``solvers.forces``: exact forces, raw 3×3 Jacobian blocks on a block pattern fixed
at construction, negative semi-definite so ``M - h D - h² K`` stays SPD. A hard pin is not a
tether: it is removed from the solve (``solvers.model.Pins``); a soft pin is what Blender's
pin stiffness gives a vertex of pin weight below one.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .forces import BlockPattern, ForceTerm, _pair_pattern, _scatter_matrix

_EYE = np.eye(3)


class SoftPins(ForceTerm):
    """Vertices held to targets by zero-length springs with dampers.

    ``f_i = -k_i (x_i - p_i(t)) - c_i (v_i - ṗ(t))`` with targets ``p_i(t) = p_i + u(t)`` (rest
    target plus an optional translation ``u``). Energy ``½ k_i |x_i - p_i(t)|²``, dissipation
    ``½ c_i |v_i - ṗ(t)|²``.

    Parameters
    ----------
    indices : (k,) vertex indices.
    targets : (k, 3) rest targets in m.
    stiffness : (k,) N/m, >= 0.
    damping : (k,) N·s/m, >= 0.
    motion : t [s] -> (3,) translation in m, or None.
    velocity : t [s] -> (3,) its derivative in m/s (default a central difference of motion).
    """

    name = "soft_pins"

    def __init__(self, indices, targets, stiffness, damping=0.0,
                 motion: Callable[[float], np.ndarray] | None = None,
                 velocity: Callable[[float], np.ndarray] | None = None):
        self.idx = np.ascontiguousarray(indices, np.int64).reshape(-1)
        k = len(self.idx)
        self.targets = np.asarray(targets, np.float64).reshape(k, 3).copy()
        self.ks = np.broadcast_to(np.asarray(stiffness, np.float64), (k,)).copy()
        self.kd = np.broadcast_to(np.asarray(damping, np.float64), (k,)).copy()
        if np.any(self.ks < 0) or np.any(self.kd < 0):
            raise ValueError("soft_pins: stiffness and damping must be non-negative")
        self.motion, self._velocity = motion, velocity
        r = np.arange(k)
        self.pattern_x = BlockPattern(self.idx, self.idx, r, np.ones(k))
        self.pattern_v = self.pattern_x if np.any(self.kd > 0) else None
        self.potential_form = motion is None or self.pattern_v is None

    def _target(self, t):
        if self.motion is None:
            return self.targets
        return self.targets + np.asarray(self.motion(t), np.float64)

    def _target_velocity(self, t):
        if self.motion is None:
            return np.zeros(3)
        if self._velocity is not None:
            return np.asarray(self._velocity(t), np.float64)
        eps = 1e-6
        return (np.asarray(self.motion(t + eps)) - np.asarray(self.motion(t - eps))) / (2 * eps)

    def forces(self, x, v, t=0.0):
        f = np.zeros_like(x)
        f[self.idx] = -self.ks[:, None] * (x[self.idx] - self._target(t))
        if self.pattern_v is not None:
            f[self.idx] -= self.kd[:, None] * (v[self.idx] - self._target_velocity(t))
        return f

    def energy(self, x, t=0.0):
        d = x[self.idx] - self._target(t)
        return 0.5 * float(np.sum(self.ks * np.einsum("ij,ij->i", d, d)))

    def dissipation(self, x, v):
        """``½ c_i |v_i|²`` for fixed targets; with moving targets the damping depends on t,
        which R cannot take, so the term is not ``potential_form`` and returns 0."""
        if self.pattern_v is None or not self.potential_form:
            return 0.0
        return 0.5 * float(np.sum(self.kd * np.einsum("ij,ij->i", v[self.idx], v[self.idx])))

    def jacobian_x(self, x, v, t=0.0, exact=False):
        """``-k_i I`` per pinned vertex (k, 3, 3)."""
        return -self.ks[:, None, None] * _EYE

    def jacobian_v(self, x, v, t=0.0):
        """``-c_i I`` per pinned vertex (k, 3, 3)."""
        if self.pattern_v is None:
            return None
        return -self.kd[:, None, None] * _EYE

    def force_rate(self, x, v, t=0.0):
        """``∂f/∂t = k_i u̇(t) + c_i ü(t)`` (ü by a central difference of u̇), None without
        motion."""
        if self.motion is None:
            return None
        out = np.zeros_like(x)
        out[self.idx] = self.ks[:, None] * self._target_velocity(t)
        if self.pattern_v is not None:
            eps = 1e-4
            acc = (self._target_velocity(t + eps) - self._target_velocity(t - eps)) / (2 * eps)
            out[self.idx] += self.kd[:, None] * acc
        return out


class Stitches(ForceTerm):
    """Sewing: zero-length springs between vertex pairs, their pull capped.

    With ``d = x_i - x_j``, ``r = |d|`` and the cap F reached at ``r_c = F / k``:
    ``f_i = -k d`` for ``r <= r_c`` and ``-F d / r`` beyond (``f_j = -f_i``), the force of the
    energy ``½ k r²`` (``r <= r_c``), ``F r - F² / (2 k)`` (beyond): a Huber potential, so a
    wide-open seam pulls with at most F (Blender's maximum sewing force) and a nearly closed
    one as a stiff spring.

    A damper ``f_i = -c (v_i - v_j)`` (dissipation ``½ c |v_i - v_j|²``, not capped) limits the
    speed at which an open seam closes to about ``F / c``, so light edge vertices pulled by F
    do not slam together.

    Parameters
    ----------
    pairs : (k, 2) vertex pairs to sew.
    stiffness : (k,) or scalar N/m, > 0.
    max_force : (k,) or scalar N, > 0, or None (no cap).
    n : vertex count.
    damping : (k,) or scalar N·s/m, >= 0.
    """

    name = "sewing"

    def __init__(self, pairs, stiffness, max_force, n, damping=0.0):
        self.pairs = np.ascontiguousarray(pairs, np.int64).reshape(-1, 2)
        k = len(self.pairs)
        self.ks = np.broadcast_to(np.asarray(stiffness, np.float64), (k,)).copy()
        cap = np.inf if max_force is None else max_force
        self.fmax = np.broadcast_to(np.asarray(cap, np.float64), (k,)).copy()
        if np.any(self.ks <= 0) or np.any(self.fmax <= 0):
            raise ValueError("sewing: stiffness and max_force must be positive")
        if np.any(self.pairs[:, 0] == self.pairs[:, 1]):
            raise ValueError("sewing: a stitch joins a vertex to itself")
        self.n = int(n)
        self._i, self._j = self.pairs[:, 0], self.pairs[:, 1]
        self._C = _scatter_matrix(self.n, self._i, self._j)
        self.kd = np.broadcast_to(np.asarray(damping, np.float64), (k,)).copy()
        if np.any(self.kd < 0):
            raise ValueError("sewing: damping must be non-negative")
        self.pattern_x = _pair_pattern(self.pairs)
        self.pattern_v = self.pattern_x if np.any(self.kd > 0) else None

    def _geometry(self, x):
        d = x[self._i] - x[self._j]
        r = np.sqrt(np.einsum("ij,ij->i", d, d))
        return d, r, r * self.ks > self.fmax

    def gaps(self, x: np.ndarray) -> np.ndarray:
        """Distance in m between the two vertices of each stitch (k,)."""
        return self._geometry(x)[1]

    def forces(self, x, v, t=0.0):
        d, r, capped = self._geometry(x)
        s = self.ks.copy()
        s[capped] = self.fmax[capped] / r[capped]
        f = -s[:, None] * d
        if self.pattern_v is not None:
            f -= self.kd[:, None] * (v[self._i] - v[self._j])
        return self._C @ f

    def dissipation(self, x, v):
        if self.pattern_v is None:
            return 0.0
        w = v[self._i] - v[self._j]
        return 0.5 * float(np.sum(self.kd * np.einsum("ij,ij->i", w, w)))

    def jacobian_v(self, x, v, t=0.0):
        """``∂f_i/∂v_i = -c I`` per stitch (k, 3, 3)."""
        if self.pattern_v is None:
            return None
        return np.broadcast_to(-self.kd[:, None, None] * _EYE, (len(self.kd), 3, 3)).copy()

    def energy(self, x, t=0.0):
        _, r, capped = self._geometry(x)
        e = 0.5 * self.ks * r**2
        F = self.fmax[capped]
        e[capped] = F * r[capped] - F**2 / (2 * self.ks[capped])
        return float(np.sum(e))

    def jacobian_x(self, x, v, t=0.0, exact=False):
        """``∂f_i/∂x_i`` per stitch (k, 3, 3): ``-k I`` within the cap.

        Beyond it the exact derivative is ``-(F/r)(I - d̂ d̂ᵀ)``: no stiffness along the
        stitch, so a linearized implicit step would carry the pair past closure by up to
        ``F h² / m`` and a closing seam would rattle about closure at that amplitude. The
        assembled matrix (``exact=False``) takes the secant ``-(F/r) I`` instead, the force
        ``-(F/r) d`` read as a spring of stiffness F/r: a step then closes the gap at most
        fully, as backward Euler does for a zero-length spring. Both are negative
        semi-definite."""
        d, r, capped = self._geometry(x)
        J = np.broadcast_to(-self.ks[:, None, None] * _EYE, (len(r), 3, 3)).copy()
        if np.any(capped):
            secant = (self.fmax[capped] / r[capped])[:, None, None]
            if exact:
                dh = d[capped] / r[capped, None]
                J[capped] = -secant * (_EYE - dh[:, :, None] * dh[:, None, :])
            else:
                J[capped] = -secant * _EYE
        return J
