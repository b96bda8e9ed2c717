"""Cloth-on-cloth geometry: a spatial hash, point–triangle and edge–edge proximity, continuous
collision times, and the count of edges that cross triangles.

The loops are compiled with numba (``solvers.kernels``: ``cache=True``, and ``MUSLIN_NO_NUMBA``
switches them off); without numba the same functions run as plain Python, correct but slow
(the brute-force numpy ``crossing_pairs_bruteforce`` is the oracle the tests compare with).

Primitive pairs are found with a hashed uniform grid (Teschner et al. 2003, "Optimized spatial
hashing for collision detection of deformable objects"): every primitive's axis-aligned box is
entered in the buckets of the cells it covers, and a pair is reported once, from the cell that
holds the lower corner of the two boxes' intersection, so no duplicate removal is needed and the
order of the pairs is fixed (deterministic).

Continuous checks follow Bridson, Fedkiw, Anderson (2002), "Robust treatment of collisions,
contact and friction for cloth animation": along the straight path ``x(s) = x0 + s Δx``,
``s ∈ [0, 1]``, the four points of a pair are coplanar at the roots of a cubic in s; the pair
collides at the first root (or the end of the step) where its distance is within a small
tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .kernels import HAVE_NUMBA, numba


def _jit(fn):
    return numba.njit(cache=True, fastmath=False, nogil=True)(fn) if HAVE_NUMBA else fn


def _inline(fn):
    """A small helper of the kernels, inlined into each. Helpers take scalars and tuples only:
    an array passed to a compiled function, even an inlined one, is reference-counted at each
    call, which costs more than the arithmetic in these loops; the kernels gather a pair's
    points into tuples once."""
    return numba.njit(cache=True, fastmath=False, nogil=True, inline="always")(fn) \
        if HAVE_NUMBA else fn


# --------------------------------------------------------------------------- small vectors
def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _lerp(p, d, s):
    """The point p + s d."""
    return (p[0] + s * d[0], p[1] + s * d[1], p[2] + s * d[2])


def _clamp01(a):
    return 0.0 if a < 0.0 else (1.0 if a > 1.0 else a)


def _imax(a, b):
    return a if a > b else b


_sub, _dot, _cross, _lerp, _clamp01, _imax = (
    _inline(f) for f in (_sub, _dot, _cross, _lerp, _clamp01, _imax))


def _triangle_weights(p, a, b, c):
    """Barycentric weights (3 floats) of the point of triangle abc closest to p (Ericson,
    Real-Time Collision Detection, 5.1.5)."""
    ab = _sub(b, a)
    ac = _sub(c, a)
    ap = _sub(p, a)
    d1 = _dot(ab, ap)
    d2 = _dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return 1.0, 0.0, 0.0
    bp = _sub(p, b)
    d3 = _dot(ab, bp)
    d4 = _dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return 0.0, 1.0, 0.0
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return 1.0 - v, v, 0.0
    cp = _sub(p, c)
    d5 = _dot(ab, cp)
    d6 = _dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return 0.0, 0.0, 1.0
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return 1.0 - w, 0.0, w
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return 0.0, 1.0 - w, w
    total = va + vb + vc
    if total <= 0.0:      # a degenerate triangle: its first corner
        return 1.0, 0.0, 0.0
    v = vb / total
    w = vc / total
    return 1.0 - v - w, v, w


def _segment_params(p1, q1, p2, q2):
    """Parameters (s, t) of the closest points ``p1 + s (q1 − p1)``, ``p2 + t (q2 − p2)`` of two
    segments (Ericson 5.1.9; parallel segments take s = 0 and the matching t)."""
    d1 = _sub(q1, p1)
    d2 = _sub(q2, p2)
    r = _sub(p1, p2)
    a = _dot(d1, d1)
    e = _dot(d2, d2)
    f = _dot(d2, r)
    if a <= 1e-300 and e <= 1e-300:
        return 0.0, 0.0
    if a <= 1e-300:
        return 0.0, _clamp01(f / e)
    c = _dot(d1, r)
    if e <= 1e-300:
        return _clamp01(-c / a), 0.0
    b = _dot(d1, d2)
    denom = a * e - b * b
    s = _clamp01((b * f - c * e) / denom) if denom > 1e-12 * a * e else 0.0
    t = (b * s + f) / e
    if t < 0.0:
        return _clamp01(-c / a), 0.0
    if t > 1.0:
        return _clamp01((b - c) / a), 1.0
    return s, t


_triangle_weights, _segment_params = _inline(_triangle_weights), _inline(_segment_params)


def _feature(kind, p0, p1, p2, p3):
    """Closest points of a pair: the weights α (4) with ``r = Σ α_k p_k`` the offset from the
    second primitive's closest point to the first's. ``kind`` 0: point p0, triangle p1 p2 p3;
    1: edges p0 p1 and p2 p3."""
    if kind == 0:
        u, v, w = _triangle_weights(p0, p1, p2, p3)
        return 1.0, -u, -v, -w
    s, t = _segment_params(p0, p1, p2, p3)
    return 1.0 - s, s, t - 1.0, -t


def _combine(a0, a1, a2, a3, p0, p1, p2, p3):
    return (a0 * p0[0] + a1 * p1[0] + a2 * p2[0] + a3 * p3[0],
            a0 * p0[1] + a1 * p1[1] + a2 * p2[1] + a3 * p3[1],
            a0 * p0[2] + a1 * p1[2] + a2 * p2[2] + a3 * p3[2])


_feature, _combine = _inline(_feature), _inline(_combine)


# --------------------------------------------------------------------------- spatial hash
def _bucket(ix, iy, iz, mask):
    return ((ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791)) & mask


_bucket = _inline(_bucket)


def _hash_build(c0, c1, mask):
    """Buckets (CSR: ``starts`` (mask + 2,), ``entries``) of boxes covering the integer cells
    c0..c1 (m, 3) each, inclusive; a box is entered once in a bucket two of its cells share."""
    m = c0.shape[0]
    nb = mask + 1
    counts = np.zeros(nb + 1, np.int64)
    last = np.full(nb, -1, np.int64)
    for k in range(m):
        for ix in range(c0[k, 0], c1[k, 0] + 1):
            for iy in range(c0[k, 1], c1[k, 1] + 1):
                for iz in range(c0[k, 2], c1[k, 2] + 1):
                    b = _bucket(ix, iy, iz, mask)
                    if last[b] != k:
                        last[b] = k
                        counts[b + 1] += 1
    for b in range(nb):
        counts[b + 1] += counts[b]
    entries = np.empty(counts[nb], np.int64)
    fill = counts[:nb].copy()
    last[:] = -1
    for k in range(m):
        for ix in range(c0[k, 0], c1[k, 0] + 1):
            for iy in range(c0[k, 1], c1[k, 1] + 1):
                for iz in range(c0[k, 2], c1[k, 2] + 1):
                    b = _bucket(ix, iy, iz, mask)
                    if last[b] != k:
                        last[b] = k
                        entries[fill[b]] = k
                        fill[b] += 1
    return counts, entries


_hash_build = _jit(_hash_build)


def _cell_of(p: np.ndarray, cell: float) -> np.ndarray:
    """Integer cell coordinates (m, 3) of points (m, 3) m."""
    return np.floor(p / cell).astype(np.int64)


def _table(boxes_lo, boxes_hi, cell: float, per_box: int = 8):
    """A hash table of boxes: (cell coordinates of the lower corners (m, 3), starts, entries,
    mask)."""
    size = 1 << int(np.ceil(np.log2(max(per_box * len(boxes_lo), 16))))
    c0 = _cell_of(boxes_lo, cell)
    starts, entries = _hash_build(c0, _cell_of(boxes_hi, cell), size - 1)
    return c0, starts, entries, size - 1


def _edge_triangle_pairs(elo, ehi, ec0, ec1, tlo, thi, tc0, starts, entries, mask, tris, edges,
                         out):
    """(edge, triangle) pairs whose boxes overlap and that share no vertex, into ``out``
    (cap, 2); returns their count (which may exceed cap)."""
    count = 0
    cap = out.shape[0]
    for q in range(elo.shape[0]):
        e0 = edges[q, 0]
        e1 = edges[q, 1]
        for ix in range(ec0[q, 0], ec1[q, 0] + 1):
            for iy in range(ec0[q, 1], ec1[q, 1] + 1):
                for iz in range(ec0[q, 2], ec1[q, 2] + 1):
                    b = _bucket(ix, iy, iz, mask)
                    for e in range(starts[b], starts[b + 1]):
                        t = entries[e]
                        if elo[q, 0] > thi[t, 0] or ehi[q, 0] < tlo[t, 0]:
                            continue
                        if elo[q, 1] > thi[t, 1] or ehi[q, 1] < tlo[t, 1]:
                            continue
                        if elo[q, 2] > thi[t, 2] or ehi[q, 2] < tlo[t, 2]:
                            continue
                        # report from one cell only: the lower corner of the intersection
                        if (_imax(ec0[q, 0], tc0[t, 0]) != ix or _imax(ec0[q, 1], tc0[t, 1]) != iy
                                or _imax(ec0[q, 2], tc0[t, 2]) != iz):
                            continue
                        a, bb, c = tris[t, 0], tris[t, 1], tris[t, 2]
                        if e0 == a or e0 == bb or e0 == c or e1 == a or e1 == bb or e1 == c:
                            continue
                        if count < cap:
                            out[count, 0] = q
                            out[count, 1] = t
                        count += 1
    return count


_edge_triangle_pairs = _jit(_edge_triangle_pairs)


def _contact_candidates(tlo, thi, tc0, vlo, vhi, elo, ehi, starts, entries, mask, tris, edges,
                        vown_ptr, vown, eown_ptr, eown, vf, ee):
    """Vertex–triangle and edge–edge pairs whose boxes overlap and that share no vertex, from
    the overlapping pairs of triangle boxes: every vertex and edge is owned by one triangle it
    belongs to (whose box holds its box), so each pair comes from exactly one triangle pair,
    and each triangle pair from one bucket (that of the lower corner of the boxes'
    intersection). Written into ``vf`` and ``ee`` (cap, 2); returns both counts (which may
    exceed the caps)."""
    nvf = 0
    nee = 0
    for b in range(mask + 1):
        for p in range(starts[b], starts[b + 1]):
            t1 = entries[p]
            for q in range(p + 1, starts[b + 1]):
                t2 = entries[q]
                if tlo[t1, 0] > thi[t2, 0] or thi[t1, 0] < tlo[t2, 0]:
                    continue
                if tlo[t1, 1] > thi[t2, 1] or thi[t1, 1] < tlo[t2, 1]:
                    continue
                if tlo[t1, 2] > thi[t2, 2] or thi[t1, 2] < tlo[t2, 2]:
                    continue
                if _bucket(_imax(tc0[t1, 0], tc0[t2, 0]), _imax(tc0[t1, 1], tc0[t2, 1]),
                           _imax(tc0[t1, 2], tc0[t2, 2]), mask) != b:
                    continue
                for side in range(2):
                    ta = t1 if side == 0 else t2
                    tb = t2 if side == 0 else t1
                    a0, a1, a2 = tris[tb, 0], tris[tb, 1], tris[tb, 2]
                    for k in range(vown_ptr[ta], vown_ptr[ta + 1]):
                        v = vown[k]
                        if v == a0 or v == a1 or v == a2:
                            continue
                        if vlo[v, 0] > thi[tb, 0] or vhi[v, 0] < tlo[tb, 0]:
                            continue
                        if vlo[v, 1] > thi[tb, 1] or vhi[v, 1] < tlo[tb, 1]:
                            continue
                        if vlo[v, 2] > thi[tb, 2] or vhi[v, 2] < tlo[tb, 2]:
                            continue
                        if nvf < vf.shape[0]:
                            vf[nvf, 0] = v
                            vf[nvf, 1] = tb
                        nvf += 1
                for k in range(eown_ptr[t1], eown_ptr[t1 + 1]):
                    e = eown[k]
                    i0, i1 = edges[e, 0], edges[e, 1]
                    for c in range(eown_ptr[t2], eown_ptr[t2 + 1]):
                        f = eown[c]
                        j0, j1 = edges[f, 0], edges[f, 1]
                        if i0 == j0 or i0 == j1 or i1 == j0 or i1 == j1:
                            continue
                        if elo[e, 0] > ehi[f, 0] or ehi[e, 0] < elo[f, 0]:
                            continue
                        if elo[e, 1] > ehi[f, 1] or ehi[e, 1] < elo[f, 1]:
                            continue
                        if elo[e, 2] > ehi[f, 2] or ehi[e, 2] < elo[f, 2]:
                            continue
                        if nee < ee.shape[0]:
                            ee[nee, 0] = e if e < f else f
                            ee[nee, 1] = f if e < f else e
                        nee += 1
    return nvf, nee


_contact_candidates = _jit(_contact_candidates)


# --------------------------------------------------------------------------- topology
def mesh_edges(triangles: np.ndarray) -> np.ndarray:
    """The unique edges (k, 2) of a triangle mesh, each as (low, high), sorted."""
    t = np.asarray(triangles, np.int64)
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def ring_neighbourhood(triangles: np.ndarray, n: int, rings: int) -> sp.csr_matrix:
    """Vertices within ``rings`` edges of each vertex on the rest mesh (itself included), as a
    CSR matrix with sorted column indices: row i holds i's neighbourhood."""
    e = mesh_edges(triangles)
    adj = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                        shape=(n, n)).tocsr()
    step = (adj + sp.identity(n, format="csr")).astype(bool).astype(np.int8)
    reach = sp.identity(n, format="csr", dtype=np.int8)
    for _ in range(int(rings)):
        reach = (reach @ step).astype(bool).astype(np.int8)
    reach = reach.tocsr()
    reach.sort_indices()
    return reach


def _owners(items: np.ndarray, n_items: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR (ptr, idx) of the items each triangle owns, the owner being the first triangle
    (lowest index) an item occurs in; ``items`` (m, k) lists each triangle's items."""
    m, k = items.shape
    owner = np.full(n_items, m, np.int64)
    np.minimum.at(owner, items.ravel(), np.repeat(np.arange(m), k))
    order = np.argsort(owner, kind="stable")
    ptr = np.searchsorted(owner[order], np.arange(m + 1))
    return ptr.astype(np.int64), order.astype(np.int64)


@dataclass(frozen=True)
class Candidates:
    """Vertex–triangle pairs ``vf`` (k, 2) (vertex, triangle) and edge–edge pairs ``ee``
    (l, 2) whose boxes overlap."""

    vf: np.ndarray
    ee: np.ndarray


class ContactPairs:
    """Candidate vertex–triangle and edge–edge pairs of one mesh, on a spatial hash of its
    triangle boxes.

    Parameters
    ----------
    triangles : (m, 3) vertex indices.
    n : vertex count.
    ring : the rest-mesh neighbourhood (``ring_neighbourhood``) that ``near`` tests.
    cell : m, the hash's cell size (about a triangle's size).
    """

    def __init__(self, triangles: np.ndarray, n: int, ring: sp.csr_matrix, cell: float):
        self.tris = np.ascontiguousarray(triangles, np.int64)
        self.edges = mesh_edges(self.tris)
        self.n = int(n)
        coo = ring.tocoo()
        self.ring_keys = np.sort(coo.row.astype(np.int64) * self.n + coo.col)
        self.cell = float(cell)
        # each triangle's edges, as indices into self.edges
        e = np.sort(np.stack([self.tris[:, [0, 1]], self.tris[:, [1, 2]], self.tris[:, [2, 0]]],
                             axis=1), axis=2)
        tri_edges = np.searchsorted(self.edges[:, 0] * self.n + self.edges[:, 1],
                                    e[..., 0] * self.n + e[..., 1])
        self.vown = _owners(self.tris, self.n)
        self.eown = _owners(tri_edges, len(self.edges))
        self._vf = np.empty((16, 2), np.int64)
        self._ee = np.empty((16, 2), np.int64)

    def near(self, ids: np.ndarray, n_vf: int) -> np.ndarray:
        """Which pairs (vertex ids (k, 4), the first ``n_vf`` vertex–triangle, the rest
        edge–edge) lie within the rest-mesh rings: (k,) bool. A vertex–triangle pair is near
        where the vertex is near a corner, an edge–edge pair where an end of one edge is near
        an end of the other."""
        def within(i, j):
            key = i * self.n + j
            pos = np.minimum(np.searchsorted(self.ring_keys, key), len(self.ring_keys) - 1)
            return self.ring_keys[pos] == key

        vf, ee = ids[:n_vf], ids[n_vf:]
        near_vf = within(vf[:, 0], vf[:, 1]) | within(vf[:, 0], vf[:, 2]) \
            | within(vf[:, 0], vf[:, 3])
        near_ee = within(ee[:, 0], ee[:, 2]) | within(ee[:, 0], ee[:, 3]) \
            | within(ee[:, 1], ee[:, 2]) | within(ee[:, 1], ee[:, 3])
        return np.concatenate([near_vf, near_ee])

    def find(self, x0: np.ndarray, pad: float, x1: np.ndarray | None = None) -> Candidates:
        """The pairs whose boxes (at x0, or swept from x0 to x1, each widened by pad / 2)
        overlap."""
        half = 0.5 * pad
        vlo, vhi = _boxes(x0, np.arange(self.n)[:, None], half, x1)
        tlo, thi = _boxes(x0, self.tris, half, x1)
        elo, ehi = _boxes(x0, self.edges, half, x1)
        tc0, starts, entries, mask = _table(tlo, thi, self.cell)
        while True:
            nvf, nee = _contact_candidates(tlo, thi, tc0, vlo, vhi, elo, ehi, starts, entries,
                                           mask, self.tris, self.edges, *self.vown, *self.eown,
                                           self._vf, self._ee)
            if nvf <= len(self._vf) and nee <= len(self._ee):
                break
            self._vf = np.empty((max(nvf, len(self._vf)) * 2, 2), np.int64)
            self._ee = np.empty((max(nee, len(self._ee)) * 2, 2), np.int64)
        return Candidates(self._vf[:nvf].copy(), self._ee[:nee].copy())


# --------------------------------------------------------------------------- proximity
def _proximity(x, vf, ee, tris, edges, d, ids, alpha, normal, dist):
    """Pairs closer than d at positions x whose closest points are interior (a vertex over the
    inside of a triangle, two edges between their ends): their 4 vertices ``ids``, weights
    ``alpha`` (the offset ``r = Σ α_k x_k`` between the closest points), unit ``normal``
    r/|r| and distance; returns the count (arrays sized for every candidate).

    Keeping interior closest points only counts each contact once: a vertex over a sheet
    repels from the one triangle under it (and the sheet's edges it crosses), not also from
    the neighbouring triangles' rims, whose slanted offsets would push it sideways. As the
    vertex moves over a shared edge, one triangle hands over to the next at equal distance."""
    count = 0
    for kind in range(2):
        cand = vf if kind == 0 else ee
        for c in range(cand.shape[0]):
            if kind == 0:
                i0, t = cand[c, 0], cand[c, 1]
                i1, i2, i3 = tris[t, 0], tris[t, 1], tris[t, 2]
            else:
                i0, i1 = edges[cand[c, 0], 0], edges[cand[c, 0], 1]
                i2, i3 = edges[cand[c, 1], 0], edges[cand[c, 1], 1]
            p0 = (x[i0, 0], x[i0, 1], x[i0, 2])
            p1 = (x[i1, 0], x[i1, 1], x[i1, 2])
            p2 = (x[i2, 0], x[i2, 1], x[i2, 2])
            p3 = (x[i3, 0], x[i3, 1], x[i3, 2])
            a0, a1, a2, a3 = _feature(kind, p0, p1, p2, p3)
            if kind == 0 and not (a1 < 0.0 and a2 < 0.0 and a3 < 0.0):
                continue
            if kind == 1 and not (a0 > 0.0 and a1 > 0.0 and a2 < 0.0 and a3 < 0.0):
                continue
            r = _combine(a0, a1, a2, a3, p0, p1, p2, p3)
            length = np.sqrt(_dot(r, r))
            if length >= d or length <= 0.0:
                continue
            ids[count, 0], ids[count, 1], ids[count, 2], ids[count, 3] = i0, i1, i2, i3
            alpha[count, 0], alpha[count, 1], alpha[count, 2], alpha[count, 3] = a0, a1, a2, a3
            normal[count, 0] = r[0] / length
            normal[count, 1] = r[1] / length
            normal[count, 2] = r[2] / length
            dist[count] = length
            count += 1
    return count


_proximity = _jit(_proximity)


def _push(dx, w, i0, i1, i2, i3, a0, a1, a2, a3, n0, n1, n2, amount):
    """Change the pair's relative displacement ``Σ α_k Δx_k`` by ``amount`` along n, shared by
    inverse mass w (momentum-conserving); False where every vertex is pinned."""
    denom = a0 * a0 * w[i0] + a1 * a1 * w[i1] + a2 * a2 * w[i2] + a3 * a3 * w[i3]
    if denom <= 0.0:
        return False
    lam = amount / denom
    for i, a in ((i0, a0), (i1, a1), (i2, a2), (i3, a3)):
        s = a * w[i] * lam
        dx[i, 0] += s * n0
        dx[i, 1] += s * n1
        dx[i, 2] += s * n2
    return True


_push = _jit(_push)


def _proximity_filter(dx, w, ids, alpha, normal, dist, count, d, beta, mu, hk):
    """Velocity filter of the pairs within d at the start of the step (Bridson et al. 2002,
    section 7.2), in displacements ``Δx = h v̄``: a pair's relative normal displacement is
    raised to at least ``beta (d − dist)`` (inelastic, and a gentle push back to the
    thickness), then its tangential one is cut by ``mu`` times the normal change (Coulomb),
    with ``hk = h² k`` the penalty force's share of that change. Gauss–Seidel, in pair order."""
    for c in range(count):
        i0, i1, i2, i3 = ids[c, 0], ids[c, 1], ids[c, 2], ids[c, 3]
        a0, a1, a2, a3 = alpha[c, 0], alpha[c, 1], alpha[c, 2], alpha[c, 3]
        n = (normal[c, 0], normal[c, 1], normal[c, 2])
        denom = a0 * a0 * w[i0] + a1 * a1 * w[i1] + a2 * a2 * w[i2] + a3 * a3 * w[i3]
        if denom <= 0.0:
            continue
        rel = _combine(a0, a1, a2, a3, (dx[i0, 0], dx[i0, 1], dx[i0, 2]),
                       (dx[i1, 0], dx[i1, 1], dx[i1, 2]), (dx[i2, 0], dx[i2, 1], dx[i2, 2]),
                       (dx[i3, 0], dx[i3, 1], dx[i3, 2]))
        dn = _dot(rel, n)
        gap = d - dist[c]
        corr = beta * gap - dn
        if corr > 0.0:
            _push(dx, w, i0, i1, i2, i3, a0, a1, a2, a3, n[0], n[1], n[2], corr)
        else:
            corr = 0.0
        if mu <= 0.0:
            continue
        jn = corr + hk * gap * denom
        # the normal push leaves the tangential part of the relative displacement as it was
        ut = (rel[0] - dn * n[0], rel[1] - dn * n[1], rel[2] - dn * n[2])
        speed = np.sqrt(_dot(ut, ut))
        if speed <= 0.0:
            continue
        cut = mu * jn if mu * jn < speed else speed
        _push(dx, w, i0, i1, i2, i3, a0, a1, a2, a3, ut[0] / speed, ut[1] / speed,
              ut[2] / speed, -cut)


_proximity_filter = _jit(_proximity_filter)


# --------------------------------------------------------------------------- continuous checks
def _cubic(c0, c1, c2, c3, s):
    return ((c3 * s + c2) * s + c1) * s + c0


def _bisect(c0, c1, c2, c3, lo, hi):
    """The root of the cubic in [lo, hi], where it changes sign."""
    flo = _cubic(c0, c1, c2, c3, lo)
    for _ in range(60):
        m = 0.5 * (lo + hi)
        fm = _cubic(c0, c1, c2, c3, m)
        if (fm < 0.0) == (flo < 0.0):
            lo, flo = m, fm
        else:
            hi = m
        if hi - lo < 1e-13:
            break
    return hi


def _close_at(kind, p0, p1, p2, p3, d0, d1, d2, d3, s, delta):
    q0, q1, q2, q3 = _lerp(p0, d0, s), _lerp(p1, d1, s), _lerp(p2, d2, s), _lerp(p3, d3, s)
    a0, a1, a2, a3 = _feature(kind, q0, q1, q2, q3)
    r = _combine(a0, a1, a2, a3, q0, q1, q2, q3)
    return _dot(r, r) <= delta * delta


_cubic, _bisect, _close_at = _inline(_cubic), _inline(_bisect), _inline(_close_at)


def _collision_time(kind, p0, p1, p2, p3, d0, d1, d2, d3, delta):
    """First time s in (0, 1] at which a pair moving from points p by displacements d comes
    within ``delta`` of touching, or -1: checked at the roots of the coplanarity cubic
    ``V(s) = (p1 − p0) × (p2 − p0) · (p3 − p0)``, at its turning points and at s = 1."""
    A, B = _sub(p1, p0), _sub(d1, d0)
    C, D = _sub(p2, p0), _sub(d2, d0)
    E, F = _sub(p3, p0), _sub(d3, d0)
    AC = _cross(A, C)
    AD = _cross(A, D)
    BC = _cross(B, C)
    mid = (AD[0] + BC[0], AD[1] + BC[1], AD[2] + BC[2])
    BD = _cross(B, D)
    c0 = _dot(AC, E)
    c1 = _dot(AC, F) + _dot(mid, E)
    c2 = _dot(mid, F) + _dot(BD, E)
    c3 = _dot(BD, F)
    # turning points 3 c3 s² + 2 c2 s + c1 = 0 inside (0, 1), as knots k1 <= k2 (0 if none)
    k1 = 0.0
    k2 = 0.0
    qa, qb = 3.0 * c3, 2.0 * c2
    if qa != 0.0:
        disc = qb * qb - 4.0 * qa * c1
        if disc >= 0.0:
            sq = np.sqrt(disc)
            r1 = (-qb - sq) / (2.0 * qa)
            r2 = (-qb + sq) / (2.0 * qa)
            if r1 > r2:
                r1, r2 = r2, r1
            if 0.0 < r1 < 1.0:
                k1 = r1
            if 0.0 < r2 < 1.0:
                k2 = r2
            if k1 == 0.0:
                k1 = k2
    elif qb != 0.0:
        r = -c1 / qb
        if 0.0 < r < 1.0:
            k1 = r
            k2 = r
    knots = (0.0, k1, k2, 1.0)
    for k in range(3):
        lo = knots[k]
        hi = knots[k + 1]
        if hi <= lo:
            continue
        if _cubic(c0, c1, c2, c3, lo) * _cubic(c0, c1, c2, c3, hi) < 0.0:
            s = _bisect(c0, c1, c2, c3, lo, hi)
            if _close_at(kind, p0, p1, p2, p3, d0, d1, d2, d3, s, delta):
                return s
        if _close_at(kind, p0, p1, p2, p3, d0, d1, d2, d3, hi, delta):
            return hi
    return -1.0


_collision_time = _inline(_collision_time)


def _ccd_pass(x0, dx, w, vf, ee, tris, edges, delta, sep, apply, hits):
    """One Gauss–Seidel pass over the candidate pairs (``vf`` vertex–triangle, then ``ee``
    edge–edge, (k, 2) each): a pair that comes within ``delta`` of touching along the step gets
    the inelastic impulse that ends its relative normal displacement ``sep`` apart (along the
    normal at the collision, oriented by the side the pair started on). With ``apply`` False
    nothing changes. ``hits`` (k_vf + k_ee,) flags the colliding pairs; returns their count."""
    count = 0
    nvf = vf.shape[0]
    for c in range(nvf + ee.shape[0]):
        kind = 0 if c < nvf else 1
        if kind == 0:
            i0, t = vf[c, 0], vf[c, 1]
            i1, i2, i3 = tris[t, 0], tris[t, 1], tris[t, 2]
        else:
            e, f = ee[c - nvf, 0], ee[c - nvf, 1]
            i0, i1, i2, i3 = edges[e, 0], edges[e, 1], edges[f, 0], edges[f, 1]
        hits[c] = False
        if w[i0] == 0.0 and w[i1] == 0.0 and w[i2] == 0.0 and w[i3] == 0.0:
            continue
        p0 = (x0[i0, 0], x0[i0, 1], x0[i0, 2])
        p1 = (x0[i1, 0], x0[i1, 1], x0[i1, 2])
        p2 = (x0[i2, 0], x0[i2, 1], x0[i2, 2])
        p3 = (x0[i3, 0], x0[i3, 1], x0[i3, 2])
        d0 = (dx[i0, 0], dx[i0, 1], dx[i0, 2])
        d1 = (dx[i1, 0], dx[i1, 1], dx[i1, 2])
        d2 = (dx[i2, 0], dx[i2, 1], dx[i2, 2])
        d3 = (dx[i3, 0], dx[i3, 1], dx[i3, 2])
        s = _collision_time(kind, p0, p1, p2, p3, d0, d1, d2, d3, delta)
        if s < 0.0:
            continue
        hits[c] = True
        count += 1
        if not apply:
            continue
        q0, q1, q2, q3 = _lerp(p0, d0, s), _lerp(p1, d1, s), _lerp(p2, d2, s), _lerp(p3, d3, s)
        a0, a1, a2, a3 = _feature(kind, q0, q1, q2, q3)
        if kind == 0:
            n = _cross(_sub(q2, q1), _sub(q3, q1))
        else:
            n = _cross(_sub(q1, q0), _sub(q3, q2))
        r0 = _combine(a0, a1, a2, a3, p0, p1, p2, p3)
        ln = np.sqrt(_dot(n, n))
        if ln <= 1e-14 * (1.0 + _dot(r0, r0)):
            n = _combine(a0, a1, a2, a3, q0, q1, q2, q3)
            ln = np.sqrt(_dot(n, n))
            if ln <= 0.0:
                n = r0
                ln = np.sqrt(_dot(n, n))
            if ln <= 0.0:
                continue
        n = (n[0] / ln, n[1] / ln, n[2] / ln)
        g0 = _dot(r0, n)
        if g0 < 0.0:
            n = (-n[0], -n[1], -n[2])
            g0 = -g0
        dn = _dot(_combine(a0, a1, a2, a3, d0, d1, d2, d3), n)
        target = sep - g0
        if dn < target:
            _push(dx, w, i0, i1, i2, i3, a0, a1, a2, a3, n[0], n[1], n[2], target - dn)
    return count


_ccd_pass = _jit(_ccd_pass)


# --------------------------------------------------------------------------- crossings
def _orient(a, b, c, d):
    return _dot(_cross(_sub(b, a), _sub(c, a)), _sub(d, a))


_orient = _inline(_orient)


def _crossing_flags(x, tris, edges, cand, flags):
    """Whether edge ``cand[k, 0]`` passes through the interior of triangle ``cand[k, 1]``: its
    ends strictly on opposite sides of the triangle's plane and the line through it strictly
    inside the three edges (orientation signs; touching and coplanar cases do not count)."""
    count = 0
    for k in range(cand.shape[0]):
        e, t = cand[k, 0], cand[k, 1]
        i, j = edges[e, 0], edges[e, 1]
        p = (x[i, 0], x[i, 1], x[i, 2])
        q = (x[j, 0], x[j, 1], x[j, 2])
        i, j, m = tris[t, 0], tris[t, 1], tris[t, 2]
        a = (x[i, 0], x[i, 1], x[i, 2])
        b = (x[j, 0], x[j, 1], x[j, 2])
        c = (x[m, 0], x[m, 1], x[m, 2])
        sp_ = _orient(a, b, c, p)
        sq = _orient(a, b, c, q)
        hit = False
        if (sp_ > 0.0 and sq < 0.0) or (sp_ < 0.0 and sq > 0.0):
            o1 = _orient(p, q, a, b)
            o2 = _orient(p, q, b, c)
            o3 = _orient(p, q, c, a)
            hit = (o1 > 0.0 and o2 > 0.0 and o3 > 0.0) or (o1 < 0.0 and o2 < 0.0 and o3 < 0.0)
        flags[k] = hit
        count += hit
    return count


_crossing_flags = _jit(_crossing_flags)


def _bounds(x0, x1, prims, pad, lo, hi):
    """Boxes of primitives (m, k) swept from x0 to x1, widened by pad, into lo, hi (m, 3)."""
    for p in range(prims.shape[0]):
        for a in range(3):
            v = x0[prims[p, 0], a]
            low = v
            high = v
            for j in range(prims.shape[1]):
                i = prims[p, j]
                for v in (x0[i, a], x1[i, a]):
                    if v < low:
                        low = v
                    if v > high:
                        high = v
            lo[p, a] = low - pad
            hi[p, a] = high + pad


_bounds = _jit(_bounds)


def _boxes(x: np.ndarray, prims: np.ndarray, pad: float = 0.0, x1: np.ndarray | None = None):
    """Axis-aligned boxes (lo, hi), each (m, 3), of primitives (m, k) of vertex indices at x,
    or swept from x to x1, widened by pad."""
    x = np.ascontiguousarray(x, np.float64)
    x1 = x if x1 is None else np.ascontiguousarray(x1, np.float64)
    prims = np.ascontiguousarray(prims, np.int64)
    lo, hi = np.empty((len(prims), 3)), np.empty((len(prims), 3))
    _bounds(x, x1, prims, float(pad), lo, hi)
    return lo, hi


def crossing_pairs(x: np.ndarray, triangles: np.ndarray, edges: np.ndarray | None = None) \
        -> np.ndarray:
    """The (edge, triangle) pairs (k, 2) of a mesh at positions x (n, 3) m where an edge passes
    through a triangle it shares no vertex with: the places where the cloth goes through
    itself. ``edges`` (default ``mesh_edges(triangles)``) index the pairs' first column."""
    tris = np.asarray(triangles, np.int64)
    edges = mesh_edges(tris) if edges is None else np.asarray(edges, np.int64)
    x = np.ascontiguousarray(x, np.float64)
    if not len(tris) or not len(edges):
        return np.zeros((0, 2), np.int64)
    cell = float(np.mean(np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1))) or 1.0
    elo, ehi = _boxes(x, edges)
    tlo, thi = _boxes(x, tris)
    tc0, starts, entries, mask = _table(tlo, thi, cell)
    ec0, ec1 = _cell_of(elo, cell), _cell_of(ehi, cell)
    cand = np.empty((max(4 * len(edges), 16), 2), np.int64)
    while True:
        k = _edge_triangle_pairs(elo, ehi, ec0, ec1, tlo, thi, tc0, starts, entries, mask,
                                 tris, edges, cand)
        if k <= len(cand):
            break
        cand = np.empty((k, 2), np.int64)
    cand = cand[:k]
    flags = np.zeros(len(cand), np.bool_)
    _crossing_flags(x, tris, edges, cand, flags)
    return cand[flags]


def count_crossings(x: np.ndarray, triangles: np.ndarray) -> int:
    """How many (edge, triangle) pairs cross at positions x (n, 3): 0 for cloth that does not
    pass through itself (see ``crossing_pairs``)."""
    return int(len(crossing_pairs(x, triangles)))


def crossing_pairs_bruteforce(x: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """``crossing_pairs`` by testing every (edge, triangle) pair in numpy: the oracle for small
    meshes."""
    tris = np.asarray(triangles, np.int64)
    edges = mesh_edges(tris)
    e, t = np.meshgrid(np.arange(len(edges)), np.arange(len(tris)), indexing="ij")
    e, t = e.ravel(), t.ravel()
    shared = (edges[e][:, :, None] == tris[t][:, None, :]).any(axis=(1, 2))
    e, t = e[~shared], t[~shared]
    p, q = x[edges[e, 0]], x[edges[e, 1]]
    a, b, c = (x[tris[t, k]] for k in range(3))

    def orient(a, b, c, d):
        return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)

    sp_, sq = orient(a, b, c, p), orient(a, b, c, q)
    o = np.stack([orient(p, q, a, b), orient(p, q, b, c), orient(p, q, c, a)])
    hit = (sp_ * sq < 0) & ((o > 0).all(axis=0) | (o < 0).all(axis=0))
    return np.stack([e[hit], t[hit]], axis=1)


# --------------------------------------------------------------------------- moving surfaces
def _point_triangle_times(x0, dx, cand, tris, edges, delta, out):
    """Collision time (or -1) of each (point, triangle) candidate along the step."""
    for k in range(cand.shape[0]):
        i0 = edges[cand[k, 0], 0]
        t = cand[k, 1]
        i1, i2, i3 = tris[t, 0], tris[t, 1], tris[t, 2]
        p0 = (x0[i0, 0], x0[i0, 1], x0[i0, 2])
        p1 = (x0[i1, 0], x0[i1, 1], x0[i1, 2])
        p2 = (x0[i2, 0], x0[i2, 1], x0[i2, 2])
        p3 = (x0[i3, 0], x0[i3, 1], x0[i3, 2])
        d0 = (dx[i0, 0], dx[i0, 1], dx[i0, 2])
        d1 = (dx[i1, 0], dx[i1, 1], dx[i1, 2])
        d2 = (dx[i2, 0], dx[i2, 1], dx[i2, 2])
        d3 = (dx[i3, 0], dx[i3, 1], dx[i3, 2])
        out[k] = _collision_time(0, p0, p1, p2, p3, d0, d1, d2, d3, delta)


_point_triangle_times = _jit(_point_triangle_times)


def point_triangle_hits(x0: np.ndarray, x1: np.ndarray, p0: np.ndarray, p1: np.ndarray,
                        triangles: np.ndarray, delta: float):
    """Where points moving from x0 to x1 (n, 3) first touch (within ``delta`` m) triangles
    whose vertices move from p0 to p1 (k, 3) over the same step, both along straight paths:
    (points (h,), triangles (h,), fraction of the step s (h,)), each point at most once (its
    earliest hit)."""
    n = len(x0)
    xa = np.ascontiguousarray(np.concatenate([x0, p0]), np.float64)
    xb = np.ascontiguousarray(np.concatenate([x1, p1]), np.float64)
    tris = np.ascontiguousarray(triangles, np.int64) + n
    points = np.repeat(np.arange(n, dtype=np.int64)[:, None], 2, axis=1)
    elo, ehi = _boxes(xa, points, delta, xb)
    tlo, thi = _boxes(xa, tris, delta, xb)
    size = np.linalg.norm(p0[triangles[:, 1]] - p0[triangles[:, 0]], axis=1)
    cell = max(float(np.mean(size)), float(np.mean(np.abs(xb[:n] - xa[:n]))), 1e-4)
    tc0, starts, entries, mask = _table(tlo, thi, cell)
    ec0, ec1 = _cell_of(elo, cell), _cell_of(ehi, cell)
    cand = np.empty((max(4 * n, 16), 2), np.int64)
    while True:
        k = _edge_triangle_pairs(elo, ehi, ec0, ec1, tlo, thi, tc0, starts, entries, mask,
                                 tris, points, cand)
        if k <= len(cand):
            break
        cand = np.empty((k, 2), np.int64)
    cand = cand[:k]
    s = np.empty(len(cand))
    _point_triangle_times(xa, xb - xa, cand, tris, points, float(delta), s)
    hit = s >= 0
    cand, s = cand[hit], s[hit]
    order = np.lexsort((cand[:, 1], s, cand[:, 0]))
    cand, s = cand[order], s[order]
    first = np.r_[True, cand[1:, 0] != cand[:-1, 0]] if len(cand) else np.zeros(0, bool)
    return cand[first, 0], cand[first, 1], s[first]
