"""Colliders: rigid shapes the cloth cannot enter.

A collider is a rigid shape given in its own (local) frame, placed in the world at time t by
``transform(t) -> (R, p)``: ``x = R y + p`` (static colliders have the identity). Queries are
vectorized over vertices and answered in the local frame, so a moving collider never has to
rebuild anything (the triangle-mesh collider's k-d tree is built once, over its local
geometry). Each query gives the signed distance ``φ`` (m, negative inside), its gradient (the
outward unit normal ``n``), the velocity of the surface point under the vertex (m/s, from a
central difference of the transform) and, where asked, the Hessian of ``φ`` (1/m).

The contact forces and projections that use them are in ``solvers.contact``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

Transform = Callable[[float], tuple[np.ndarray, np.ndarray]]
"""A rigid motion: time t in s -> (R (3, 3) rotation, p (3,) translation in m)."""

_EYE = np.eye(3)
_FD_STEP = 1e-5   # s, central difference of the transform for surface velocities


def _identity(t: float) -> tuple[np.ndarray, np.ndarray]:
    return _EYE, np.zeros(3)


def _normalize(a: np.ndarray, fallback: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors of the rows of ``a`` and their lengths; ``fallback`` rows where zero."""
    length = np.linalg.norm(a, axis=1)
    ok = length > 1e-15
    out = np.where(ok[:, None], a / np.where(ok, length, 1.0)[:, None], fallback)
    return out, length


def _feature_hessian(n: np.ndarray, dist: np.ndarray, edge_dir: np.ndarray | None,
                     is_point: np.ndarray) -> np.ndarray:
    """Hessian of the distance to a closest feature: ``(I − n nᵀ)/ρ`` for a point,
    ``(I − n nᵀ − e eᵀ)/ρ`` for a line of direction e, 0 for a plane (rows not flagged)."""
    H = np.zeros((len(n), 3, 3))
    inv = np.divide(1.0, dist, out=np.zeros_like(dist), where=dist > 1e-12)
    P = _EYE - n[:, :, None] * n[:, None, :]
    H[is_point] = P[is_point] * inv[is_point, None, None]
    if edge_dir is not None:
        on_edge = ~is_point & np.any(edge_dir != 0, axis=1)
        e = edge_dir[on_edge]
        H[on_edge] = (P[on_edge] - e[:, :, None] * e[:, None, :]) * inv[on_edge, None, None]
    return H


@dataclass(frozen=True)
class Query:
    """Result of a collider query for k points: ``phi`` (k,) m, ``normal`` (k, 3) unit,
    ``velocity`` (k, 3) m/s of the surface point, ``hessian`` (k, 3, 3) 1/m or None."""

    phi: np.ndarray
    normal: np.ndarray
    velocity: np.ndarray
    hessian: np.ndarray | None


class Collider:
    """Base class: a rigid shape in its local frame plus an optional rigid motion.

    Subclasses implement ``_local(y, hessian) -> (phi, normal, H or None)`` for local points
    ``y`` (k, 3).
    """

    kind = "collider"

    def __init__(self, name: str = "", transform: Transform | None = None):
        self.name = name or self.kind
        self.transform = transform
        self.moving = transform is not None

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(R (3, 3), p (3,)) at time t: world = R local + p."""
        if self.transform is None:
            return _EYE, np.zeros(3)
        R, p = self.transform(t)
        return np.asarray(R, np.float64), np.asarray(p, np.float64)

    def to_local(self, x: np.ndarray, t: float) -> np.ndarray:
        R, p = self.pose(t)
        return (x - p) @ R

    def to_world(self, y: np.ndarray, t: float) -> np.ndarray:
        R, p = self.pose(t)
        return y @ R.T + p

    def surface_velocity(self, x: np.ndarray, t: float) -> np.ndarray:
        """Velocity (k, 3) m/s of the collider's material point now at ``x`` (k, 3)."""
        if not self.moving:
            return np.zeros_like(x)
        y = self.to_local(x, t)
        return (self.to_world(y, t + _FD_STEP) - self.to_world(y, t - _FD_STEP)) / (2 * _FD_STEP)

    def signed_distance(self, x: np.ndarray, t: float) -> np.ndarray:
        """φ (k,) m at world points x (k, 3)."""
        return self._local(self.to_local(x, t), False)[0]

    def query(self, x: np.ndarray, t: float, hessian: bool = False) -> Query:
        """φ, normal, surface velocity (and Hessian) at world points x (k, 3)."""
        R, _ = self.pose(t)
        phi, nl, Hl = self._local(self.to_local(x, t), hessian)
        H = None if Hl is None else np.einsum("ij,kjl,ml->kim", R, Hl, R)
        return Query(phi, nl @ R.T, self.surface_velocity(x, t), H)

    def _local(self, y, hessian):
        raise NotImplementedError


class Plane(Collider):
    """The half space below the plane through ``point`` with outward ``normal``:
    ``φ = (y − point) · n``."""

    kind = "plane"

    def __init__(self, point, normal, name="", transform=None):
        super().__init__(name, transform)
        self.point = np.asarray(point, np.float64).reshape(3)
        nrm = np.asarray(normal, np.float64).reshape(3)
        if np.linalg.norm(nrm) == 0:
            raise ValueError("plane normal must be nonzero")
        self.normal = nrm / np.linalg.norm(nrm)

    def _local(self, y, hessian):
        phi = (y - self.point) @ self.normal
        n = np.broadcast_to(self.normal, y.shape).copy()
        return phi, n, np.zeros((len(y), 3, 3)) if hessian else None


class Sphere(Collider):
    """A solid sphere: ``φ = |y − c| − r``."""

    kind = "sphere"

    def __init__(self, center, radius, name="", transform=None):
        super().__init__(name, transform)
        self.center = np.asarray(center, np.float64).reshape(3)
        self.radius = float(radius)
        if self.radius <= 0:
            raise ValueError("sphere radius must be positive")

    def _local(self, y, hessian):
        n, dist = _normalize(y - self.center, np.array([0.0, 0.0, 1.0]))
        H = _feature_hessian(n, dist, None, np.ones(len(y), bool)) if hessian else None
        return dist - self.radius, n, H


class Capsule(Collider):
    """All points within ``radius`` of the segment a–b: ``φ = dist(y, [a, b]) − r``."""

    kind = "capsule"

    def __init__(self, a, b, radius, name="", transform=None):
        super().__init__(name, transform)
        self.a = np.asarray(a, np.float64).reshape(3)
        self.b = np.asarray(b, np.float64).reshape(3)
        self.radius = float(radius)
        axis = self.b - self.a
        self.length = float(np.linalg.norm(axis))
        if self.radius <= 0 or self.length == 0:
            raise ValueError("capsule needs radius > 0 and a != b")
        self.axis = axis / self.length

    def _local(self, y, hessian):
        s = np.clip((y - self.a) @ self.axis, 0.0, self.length)
        closest = self.a + s[:, None] * self.axis
        perp = np.cross(self.axis, [1.0, 0.0, 0.0] if abs(self.axis[0]) < 0.9 else [0, 1.0, 0])
        n, dist = _normalize(y - closest, perp / np.linalg.norm(perp))
        H = None
        if hessian:
            on_end = (s <= 0.0) | (s >= self.length)
            H = _feature_hessian(n, dist, np.broadcast_to(self.axis, y.shape), on_end)
        return dist - self.radius, n, H


class Box(Collider):
    """A solid box with ``half_extents`` (3,) m about ``center``, axes rotated by ``rotation``
    (3, 3) (columns: the box axes in the collider frame)."""

    kind = "box"

    def __init__(self, center, half_extents, rotation=None, name="", transform=None):
        super().__init__(name, transform)
        self.center = np.asarray(center, np.float64).reshape(3)
        self.half = np.asarray(half_extents, np.float64).reshape(3)
        self.rotation = _EYE.copy() if rotation is None else np.asarray(rotation, np.float64)
        if np.any(self.half <= 0):
            raise ValueError("box half extents must be positive")

    def _local(self, y, hessian):
        b = (y - self.center) @ self.rotation          # box coordinates
        sgn = np.where(b >= 0, 1.0, -1.0)
        q = np.abs(b) - self.half
        outside = np.any(q > 0, axis=1)
        qp = np.maximum(q, 0.0)
        out_n, out_d = _normalize(qp * sgn, np.zeros(3))
        axis = np.argmax(q, axis=1)
        in_n = np.zeros_like(b)
        in_n[np.arange(len(b)), axis] = sgn[np.arange(len(b)), axis]
        phi = np.where(outside, out_d, q.max(axis=1))
        nb = np.where(outside[:, None], out_n, in_n)
        H = None
        if hessian:
            # outside: the closest feature is a face (0), an edge (along the one axis not
            # exceeded... i.e. exactly two axes exceeded) or a corner (all three exceeded)
            n_out = np.sum(q > 0, axis=1)
            edge = np.zeros_like(b)
            on_edge = outside & (n_out == 2)
            k = np.argmin(q[on_edge] > 0, axis=1)
            edge[np.flatnonzero(on_edge), k] = 1.0
            H = _feature_hessian(nb, out_d, edge, outside & (n_out == 3))
            H[~outside] = 0.0
            H = np.einsum("ij,kjl,ml->kim", self.rotation, H, self.rotation)
        return phi, nb @ self.rotation.T, H


def closest_points_on_triangles(p, a, b, c):
    """Closest points of triangles (a, b, c) to points p, all (k, 3) (Ericson, Real-Time
    Collision Detection, 5.1.5). Returns the points (k, 3) and barycentric weights (k, 3)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    k = len(p)
    w = np.zeros((k, 3))
    todo = np.ones(k, bool)

    def assign(mask, weights):
        m = mask & todo
        w[m] = weights[m] if weights.ndim == 2 else weights
        todo[m] = False

    with np.errstate(divide="ignore", invalid="ignore"):
        assign((d1 <= 0) & (d2 <= 0), np.array([1.0, 0, 0]))
        assign((d3 >= 0) & (d4 <= d3), np.array([0, 1.0, 0]))
        v = d1 / (d1 - d3)
        assign((vc <= 0) & (d1 >= 0) & (d3 <= 0), np.stack([1 - v, v, 0 * v], 1))
        assign((d6 >= 0) & (d5 <= d6), np.array([0, 0, 1.0]))
        t = d2 / (d2 - d6)
        assign((vb <= 0) & (d2 >= 0) & (d6 <= 0), np.stack([1 - t, 0 * t, t], 1))
        u = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        assign((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), np.stack([0 * u, 1 - u, u], 1))
        denom = 1.0 / (va + vb + vc)
        fv, fw = vb * denom, vc * denom
        assign(np.ones(k, bool), np.stack([1 - fv - fw, fv, fw], 1))
    return w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c, w


class TriangleMeshCollider(Collider):
    """A rigid triangle mesh. ``φ`` is the distance to the closest triangle, signed by that
    triangle's normal (counter-clockwise winding = outside), so a closed mesh is a solid and
    an open one (a ground, a wall) is one-sided.

    Candidates come from a ``cKDTree`` over the triangle centroids (built once, in the local
    frame): the ``k`` nearest centroids, then the exact point–triangle distance on those. With
    triangles of similar size this finds the true closest triangle for points within about a
    triangle size of the surface, which is all contact needs; far points get an upper bound.
    The sign at an edge or vertex uses the face normal of one of the closest triangles
    (angle-weighted pseudo-normals would be exact at saddle vertices).
    """

    kind = "mesh"

    def __init__(self, vertices, triangles, name="", transform=None, k: int = 12):
        super().__init__(name, transform)
        self.vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
        self.triangles = np.asarray(triangles, np.int64).reshape(-1, 3)
        if not len(self.triangles):
            raise ValueError("mesh collider needs at least one triangle")
        a, b, c = (self.vertices[self.triangles[:, i]] for i in range(3))
        fn = np.cross(b - a, c - a)
        self.face_normals, area2 = _normalize(fn, np.array([0.0, 0.0, 1.0]))
        if np.any(area2 == 0):
            raise ValueError("mesh collider has degenerate triangles")
        self._abc = (a, b, c)
        self._tree = cKDTree((a + b + c) / 3.0)
        self.k = min(int(k), len(self.triangles))

    def _local(self, y, hessian):
        return self._closest(y, hessian)[:3]

    def _closest(self, y, hessian):
        """φ, normal, Hessian (or None), and the closest triangle (k,) with the barycentric
        weights (k, 3) of the closest point."""
        _, cand = self._tree.query(y, k=self.k)
        cand = np.asarray(cand).reshape(len(y), self.k)
        flat = cand.ravel()
        yy = np.repeat(y, self.k, axis=0)
        a, b, c = (v[flat] for v in self._abc)
        cp, w = closest_points_on_triangles(yy, a, b, c)
        d = np.linalg.norm(yy - cp, axis=1).reshape(len(y), self.k)
        # ties (an edge or vertex shared by several candidates): prefer the triangle whose
        # normal is most aligned with the offset, so the sign is that of the nearest face
        fnn = self.face_normals[flat]
        off = (yy - cp)
        align = np.abs(np.einsum("ij,ij->i", off, fnn)).reshape(len(y), self.k)
        score = d - 1e-9 * align
        best = np.argmin(score, axis=1)
        rows = np.arange(len(y))
        pick = rows * self.k + best
        dist = d[rows, best]
        fn = fnn[pick]
        offset = off[pick]
        s = np.where(np.einsum("ij,ij->i", offset, fn) >= 0, 1.0, -1.0)
        n_u, _ = _normalize(offset, fn * s[:, None])
        n = s[:, None] * n_u
        n = np.where((dist > 1e-12)[:, None], n, fn)   # on the surface: the face normal
        H = None
        if hessian:
            wp = w[pick]
            nz = wp > 1e-12
            n_nz = nz.sum(axis=1)
            edge = np.zeros_like(y)
            on_edge = n_nz == 2
            if on_edge.any():
                tri = self.triangles[cand[rows, best][on_edge]]
                ij = np.argsort(~nz[on_edge], axis=1, kind="stable")[:, :2]
                p0 = self.vertices[tri[np.arange(len(tri)), ij[:, 0]]]
                p1 = self.vertices[tri[np.arange(len(tri)), ij[:, 1]]]
                edge[on_edge] = _normalize(p1 - p0, np.zeros(3))[0]
            H = s[:, None, None] * _feature_hessian(n_u, dist, edge, n_nz == 1)
        return s * dist, n, H, cand[rows, best], w[pick]


class DeformingMeshCollider(Collider):
    """A triangle mesh whose vertices move on their own (an animated character): fixed
    triangles, vertex positions ``points(t)`` (k, 3) m and velocities ``velocities(t)``
    (k, 3) m/s, in the world frame.

    A query at time t is a query of the rigid ``TriangleMeshCollider`` of the mesh as it is
    at t (built once per time asked, the last few kept: a step asks at its start and end),
    with the surface velocity interpolated from the vertex velocities at the closest point's
    barycentric coordinates. ``deforming`` tells ``solvers.contact.ContactProjection`` to
    check vertex paths against the moving triangles instead of in a rigid frame.
    """

    kind = "mesh"
    deforming = True

    def __init__(self, triangles, points, velocities, name="", k: int = 12, keep: int = 4):
        super().__init__(name, None)
        self.moving = True
        self.triangles = np.asarray(triangles, np.int64).reshape(-1, 3)
        self.points = points
        self.velocities = velocities
        self.k = int(k)
        self._keep = int(keep)
        self._shapes: dict[float, TriangleMeshCollider] = {}

    @property
    def vertices(self) -> np.ndarray:
        """The vertices (k, 3) at t = 0."""
        return np.asarray(self.points(0.0), np.float64)

    def at(self, t: float) -> TriangleMeshCollider:
        """The mesh as it is at time t, as a rigid collider."""
        t = float(t)
        shape = self._shapes.get(t)
        if shape is None:
            shape = TriangleMeshCollider(np.asarray(self.points(t), np.float64), self.triangles,
                                         self.name, None, self.k)
            if len(self._shapes) >= self._keep:
                self._shapes.pop(next(iter(self._shapes)))
            self._shapes[t] = shape
        return shape

    def to_local(self, x, t):
        return x

    def to_world(self, y, t):
        return y

    def signed_distance(self, x, t):
        return self.at(t)._local(x, False)[0]

    def closest(self, x, t):
        """(φ (k,), normal (k, 3), closest triangle (k,), barycentric weights (k, 3)) at t."""
        phi, n, _, tri, w = self.at(t)._closest(x, False)
        return phi, n, tri, w

    def surface_velocity(self, x, t):
        _, _, tri, w = self.closest(x, t)
        return self._velocity(tri, w, t)

    def _velocity(self, tri, w, t):
        vel = np.asarray(self.velocities(t), np.float64)
        return np.einsum("kj,kjd->kd", w, vel[self.triangles[tri]])

    def query(self, x, t, hessian=False):
        phi, n, H, tri, w = self.at(t)._closest(x, hessian)
        return Query(phi, n, self._velocity(tri, w, t), H)

    def _local(self, y, hessian):
        raise TypeError("a deforming mesh has no rigid local frame: query it at a time")
