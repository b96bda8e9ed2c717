"""Garment vertices attached to a collider's surface, and the spring of a weighted attachment.

``SurfaceBinding`` binds points to a collider at a time ``t0``: on a deforming mesh each point
to its nearest surface point (triangle, barycentric weights) plus its offset from it in that
triangle's frame (edge, in-plane normal, face normal), so the offset turns and follows as the
triangle moves; on a rigid collider to its coordinates in the collider's frame. ``positions(t)``
carries the points with the collider. A hard attachment is a pin group whose motion is the
binding (``solvers.model.PinGroup``: eliminated from the implicit solve, never a stiff spring);
a weighted one is ``AttachmentSpring``.
"""

from __future__ import annotations

import numpy as np

from .forces import BlockPattern, ForceTerm

_FD_STEP = 1e-6   # s, forward difference of a binding's positions for its velocities


def triangle_frames(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Orthonormal frames (k, 3, 3) of triangles (a, b, c each (k, 3)): columns the unit edge
    a→b, the in-plane normal to it, and the face normal."""
    e1 = b - a
    e1 = e1 / np.linalg.norm(e1, axis=1)[:, None]
    n = np.cross(b - a, c - a)
    n = n / np.linalg.norm(n, axis=1)[:, None]
    return np.stack([e1, np.cross(n, e1), n], axis=2)


class SurfaceBinding:
    """Points (k, 3) m bound to ``collider`` at time ``t0`` s (see the module docstring)."""

    def __init__(self, collider, x: np.ndarray, t0: float = 0.0):
        self.collider = collider
        x = np.asarray(x, np.float64).reshape(-1, 3)
        self.deforming = bool(getattr(collider, "deforming", False))
        if self.deforming:
            _, _, tri, w = collider.closest(x, t0)
            self.corners = collider.triangles[tri]
            self.weights = w
            a, b, c = self._corner_points(t0)
            base = np.einsum("kj,jkd->kd", w, np.stack([a, b, c]))
            self.offset = np.einsum("kdi,kd->ki", triangle_frames(a, b, c), x - base)
        else:
            self.local = collider.to_local(x, t0)

    def _corner_points(self, t):
        p = np.asarray(self.collider.points(t), np.float64)
        return p[self.corners[:, 0]], p[self.corners[:, 1]], p[self.corners[:, 2]]

    def positions(self, t: float) -> np.ndarray:
        """The bound points (k, 3) m at time t."""
        if not self.deforming:
            return self.collider.to_world(self.local, t)
        a, b, c = self._corner_points(t)
        base = self.weights[:, :1] * a + self.weights[:, 1:2] * b + self.weights[:, 2:] * c
        return base + np.einsum("kij,kj->ki", triangle_frames(a, b, c), self.offset)

    def velocities(self, t: float) -> np.ndarray:
        """Their velocities (k, 3) m/s, by a second-order forward difference of
        ``positions``: at an animation sample, the segment that starts there, as the
        collider's own surface velocity (``PointSamples.rate``); a central difference
        averaged the two segments there, and at the first sample (held before it) gave half
        the body's speed."""
        h = _FD_STEP
        return (4.0 * self.positions(t + h) - self.positions(t + 2.0 * h)
                - 3.0 * self.positions(t)) / (2.0 * h)


class AttachmentSpring(ForceTerm):
    """Zero-length springs from vertices to moving anchors: energy ``½ k_i |x_i − a_i(t)|²``,
    force ``−k_i (x_i − a_i(t))``, ``df/dx = −k_i I`` on a diagonal pattern, and the explicit
    time rate ``k_i ȧ_i(t)`` (``force_rate``) that carries the cloth with a moving body in the
    implicit solve.

    Parameters
    ----------
    indices : (k,) the attached vertices.
    stiffness : N/m, scalar or (k,).
    anchors : t -> (k, 3) m, the anchor positions (``SurfaceBinding.positions``).
    anchor_velocities : t -> (k, 3) m/s.
    n : vertex count.
    """

    name = "attachment"

    def __init__(self, indices, stiffness, anchors, anchor_velocities, n: int):
        self.indices = np.asarray(indices, np.int64).reshape(-1)
        self.k = np.broadcast_to(np.asarray(stiffness, np.float64), self.indices.shape).copy()
        if np.any(self.k <= 0):
            raise ValueError("attachment stiffness must be positive")
        self.anchors = anchors
        self.anchor_velocities = anchor_velocities
        self.n = int(n)
        m = len(self.indices)
        self.pattern_x = BlockPattern(self.indices, self.indices, np.arange(m), np.ones(m))

    def forces(self, x, v, t=0.0):
        f = np.zeros_like(x)
        np.add.at(f, self.indices, -self.k[:, None] * (x[self.indices] - self.anchors(t)))
        return f

    def energy(self, x, t=0.0):
        d = x[self.indices] - self.anchors(t)
        return 0.5 * float(np.sum(self.k * np.einsum("ij,ij->i", d, d)))

    def jacobian_x(self, x, v, t=0.0, exact=False):
        return -self.k[:, None, None] * np.eye(3)

    def force_rate(self, x, v, t=0.0):
        r = np.zeros_like(x)
        np.add.at(r, self.indices, self.k[:, None] * self.anchor_velocities(t))
        return r
