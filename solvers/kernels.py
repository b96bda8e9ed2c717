"""Compiled (numba) hot loops, used where a benchmark shows they pay.

numba is a dependency of the default install. Where it cannot be imported, or with the
environment variable ``MUSLIN_NO_NUMBA=1`` set before import, ``HAVE_NUMBA`` is False and the
callers use their vectorized numpy versions, which stay the test oracle: both give the same
results to round-off (only the order of the floating-point sums differs).

Kernels are compiled with ``cache=True``, so the compile cost (a few seconds, paid on the
first call of a fresh install) is cached on disk beside this file; later processes load the
machine code in milliseconds. ``muslin bench`` reports what each kernel saves (README,
Speed).
"""

from __future__ import annotations

import os

import numpy as np

_DISABLED = os.environ.get("MUSLIN_NO_NUMBA", "").strip() not in ("", "0")

try:
    if _DISABLED:
        raise ImportError("MUSLIN_NO_NUMBA is set")
    import numba
except ImportError:
    numba = None

HAVE_NUMBA = numba is not None
# the parallel loop of the compiled kernels (the plain range where numba is absent)
prange = numba.prange if HAVE_NUMBA else range


def use_compiled(compiled: bool | None) -> bool:
    """Resolve a ``compiled`` flag: None means "where available"; True without numba (or with
    ``MUSLIN_NO_NUMBA`` set) is an error rather than a silent fallback."""
    if compiled is None:
        return HAVE_NUMBA
    if compiled and not HAVE_NUMBA:
        raise RuntimeError("compiled kernels requested but numba is unavailable "
                           "(not installed, or MUSLIN_NO_NUMBA is set)")
    return bool(compiled)


def kernel_status() -> dict:
    """How this process got its compiled kernels: ``{"numba": version or None, "off": reason
    or None, "loaded": [...], "compiled": [...]}`` — each kernel called so far, loaded from
    numba's on-disk cache or compiled now (a fresh install, or a changed source)."""
    if not HAVE_NUMBA:
        reason = "MUSLIN_NO_NUMBA is set" if _DISABLED else "numba is not installed"
        return {"numba": None, "off": reason, "loaded": [], "compiled": []}
    loaded, compiled = [], []
    for name, fn in sorted(globals().items()):
        stats = getattr(fn, "stats", None)
        if name.startswith("_") or stats is None or not getattr(fn, "signatures", None):
            continue
        (compiled if sum(stats.cache_misses.values()) else loaded).append(name)
    return {"numba": numba.__version__, "off": None, "loaded": loaded, "compiled": compiled}


def _jit(fn):
    return numba.njit(cache=True, fastmath=False, nogil=True)(fn) if HAVE_NUMBA else None


def _edge_vector(x, i, j):
    """``e = x_i - x_j`` (three components) and ``|e|``: where every spring kernel starts."""
    e0 = x[i, 0] - x[j, 0]
    e1 = x[i, 1] - x[j, 1]
    e2 = x[i, 2] - x[j, 2]
    return e0, e1, e2, np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)


# compiled first: the kernels below call it (numba inlines it into each)
_edge = numba.njit(cache=True, fastmath=False, nogil=True, inline="always")(_edge_vector) \
    if HAVE_NUMBA else _edge_vector


def _spring_projection_rhs(x, x0, ei, ej, l0, ks, kdh, w, wd, rhs):
    """Projective local step of every spring, scattered onto the global right-hand side.

    For spring s between i and j with ``e = x_i - x_j``, ``l = |e|``: the elastic projection
    onto the rest length ``p = l0 e / l``, and the damping projection ``q = e0 + P (e - e0)``
    with ``e0`` the spring at the start of the step (positions ``x0``), ``n0 = e0/|e0|`` and
    ``P = I - n0 n0ᵀ``. Adds ``w_s p + wd_s q`` to ``rhs[i]`` and subtracts it from ``rhs[j]``
    (``w = h² k_s``, ``wd = h k_d``). Returns the springs' share of the incremental potential
    at ``x`` in J: ``Σ ½ k_s (l - l0)² + ½ (k_d/h) ((e - e0)·n0)²`` (``kdh = k_d / h``).
    """
    energy = 0.0
    for s in range(ei.shape[0]):
        i = ei[s]
        j = ej[s]
        e0, e1, e2, length = _edge(x, i, j)
        stretch = length - l0[s]
        energy += 0.5 * ks[s] * stretch * stretch
        c = w[s] * l0[s] / length if length > 0.0 else 0.0
        p0 = c * e0
        p1 = c * e1
        p2 = c * e2
        if wd[s] != 0.0:
            a0 = x0[i, 0] - x0[j, 0]
            a1 = x0[i, 1] - x0[j, 1]
            a2 = x0[i, 2] - x0[j, 2]
            la = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            if la > 0.0:
                n0 = a0 / la
                n1 = a1 / la
                n2 = a2 / la
                rate = (e0 - a0) * n0 + (e1 - a1) * n1 + (e2 - a2) * n2
                energy += 0.5 * kdh[s] * rate * rate
                # q = e - (r·n0) n0
                p0 += wd[s] * (e0 - rate * n0)
                p1 += wd[s] * (e1 - rate * n1)
                p2 += wd[s] * (e2 - rate * n2)
            else:
                p0 += wd[s] * e0
                p1 += wd[s] * e1
                p2 += wd[s] * e2
        rhs[i, 0] += p0
        rhs[i, 1] += p1
        rhs[i, 2] += p2
        rhs[j, 0] -= p0
        rhs[j, 1] -= p1
        rhs[j, 2] -= p2
    return energy


def _spring_jacobians(x, v, ei, ej, l0, ks, kd, pos, K, D, with_d):
    """Spring Jacobian blocks written straight into CSR data arrays.

    Per spring ``J_x = -k_s [d dᵀ + max(1 - l0/l, 0) (I - d dᵀ)]`` and ``J_v = -k_d d dᵀ``
    (``SpringSet.jacobian_x`` with ``exact=False`` and ``jacobian_v``), added with signs
    ``+, -, -, +`` to the blocks (i,i), (i,j), (j,i), (j,j). ``pos[s, b, a]`` is the CSR data
    index of row ``a`` of block ``b``'s first column; the block's three columns are adjacent.
    ``K`` and ``D`` are accumulated into (zero them first). ``v`` is unused: the definite
    spring Jacobians do not depend on it.
    """
    for s in range(ei.shape[0]):
        i = ei[s]
        j = ej[s]
        e0, e1, e2, length = _edge(x, i, j)
        if length == 0.0:   # coincident ends: no direction (as in _spring_forces)
            continue
        d = (e0 / length, e1 / length, e2 / length)
        geo = 1.0 - l0[s] / length
        if geo < 0.0:
            geo = 0.0
        k = ks[s]
        c = kd[s]
        for a in range(3):
            for b in range(3):
                ddt = d[a] * d[b]
                eye = 1.0 if a == b else 0.0
                jx = -k * (ddt + geo * (eye - ddt))
                K[pos[s, 0, a] + b] += jx
                K[pos[s, 1, a] + b] -= jx
                K[pos[s, 2, a] + b] -= jx
                K[pos[s, 3, a] + b] += jx
                if with_d:
                    jv = -c * ddt
                    D[pos[s, 0, a] + b] += jv
                    D[pos[s, 1, a] + b] -= jv
                    D[pos[s, 2, a] + b] -= jv
                    D[pos[s, 3, a] + b] += jv


def _membrane_projection_rhs(x, tris, B, wm, hw, bwh, hbw, Fn, Rn, rhs):
    """Projective local step of every membrane triangle, scattered onto the right-hand side
    (``solvers.integrators.projective``; ``_polar_stacked`` and ``Projective._continuum`` are
    the numpy versions).

    Per triangle t: ``F = Σ_a x_a ⊗ B_a`` (3×2), R its polar factor (eigenvectors of FᵀF at
    angle ``½ atan2(2 F₀·F₁, |F₀|² - |F₁|²)``, Gram–Schmidt on ``F v``; a unit vector
    orthogonal to the others where F is rank-deficient) and, where ``hbw[t] != 0``, the
    dashpot projection ``P = F - R* sym(R*ᵀ (F - Fₙ))`` with ``Fₙ`` (``Fn``) and the step's
    dashpot frame ``R*`` (``Rn``) stacked (2m, 3): row ``2t + α`` is column α. Adds
    ``Σ_α (hw R + hbw P)_{:, α} B_aα`` to ``rhs[tris[t, a]]`` (``hw = h² w``, ``hbw = h β w``)
    and returns the membrane share of Φ in J,
    ``Σ ½ wm |F - R|² + ½ bwh |sym(R*ᵀ (F - Fₙ))|²`` (``bwh = β w / h``).
    """
    energy = 0.0
    f = np.empty((2, 3))
    r = np.empty((2, 3))
    t3 = np.empty((2, 3))
    for t in range(tris.shape[0]):
        for k in range(2):
            for i in range(3):
                acc = 0.0
                for a in range(3):
                    acc += x[tris[t, a], i] * B[t, a, k]
                f[k, i] = acc
        a0 = f[0, 0] * f[0, 0] + f[0, 1] * f[0, 1] + f[0, 2] * f[0, 2]
        b0 = f[0, 0] * f[1, 0] + f[0, 1] * f[1, 1] + f[0, 2] * f[1, 2]
        c0 = f[1, 0] * f[1, 0] + f[1, 1] * f[1, 1] + f[1, 2] * f[1, 2]
        # (cos φ, sin φ) for φ = ½ atan2(2 b0, a0 - c0), by half-angle formulas without
        # cancellation (a third faster than the trigonometric functions)
        dd = a0 - c0
        rr = np.sqrt(dd * dd + 4.0 * b0 * b0)
        if rr == 0.0:
            cs = 1.0
            sn = 0.0
        elif dd >= 0.0:
            cs = np.sqrt(0.5 * (1.0 + dd / rr))
            sn = b0 / (rr * cs)
        else:
            sn = np.sqrt(0.5 * (1.0 - dd / rr))
            if b0 < 0.0:
                sn = -sn
            cs = b0 / (rr * sn)
        g10 = cs * f[0, 0] + sn * f[1, 0]
        g11 = cs * f[0, 1] + sn * f[1, 1]
        g12 = cs * f[0, 2] + sn * f[1, 2]
        g20 = cs * f[1, 0] - sn * f[0, 0]
        g21 = cs * f[1, 1] - sn * f[0, 1]
        g22 = cs * f[1, 2] - sn * f[0, 2]
        n1 = np.sqrt(g10 * g10 + g11 * g11 + g12 * g12)
        if n1 > 0.0:
            u10 = g10 / n1
            u11 = g11 / n1
            u12 = g12 / n1
        else:
            u10, u11, u12 = 1.0, 0.0, 0.0
        d = u10 * g20 + u11 * g21 + u12 * g22
        g20 -= d * u10
        g21 -= d * u11
        g22 -= d * u12
        n2 = np.sqrt(g20 * g20 + g21 * g21 + g22 * g22)
        if n2 > 1e-13 * n1:
            u20 = g20 / n2
            u21 = g21 / n2
            u22 = g22 / n2
        else:
            # the coordinate axis least aligned with u1, made orthogonal to it
            q0, q1, q2 = abs(u10), abs(u11), abs(u12)
            if q0 <= q1 and q0 <= q2:
                u20, u21, u22 = 1.0 - u10 * u10, -u10 * u11, -u10 * u12
            elif q1 <= q2:
                u20, u21, u22 = -u11 * u10, 1.0 - u11 * u11, -u11 * u12
            else:
                u20, u21, u22 = -u12 * u10, -u12 * u11, 1.0 - u12 * u12
            nn = np.sqrt(u20 * u20 + u21 * u21 + u22 * u22)
            u20 /= nn
            u21 /= nn
            u22 /= nn
        r[0, 0] = cs * u10 - sn * u20
        r[0, 1] = cs * u11 - sn * u21
        r[0, 2] = cs * u12 - sn * u22
        r[1, 0] = sn * u10 + cs * u20
        r[1, 1] = sn * u11 + cs * u21
        r[1, 2] = sn * u12 + cs * u22
        dev = 0.0
        for k in range(2):
            for i in range(3):
                e = f[k, i] - r[k, i]
                dev += e * e
                t3[k, i] = hw[t] * r[k, i]
        energy += 0.5 * wm[t] * dev
        if hbw[t] != 0.0:
            s00 = 0.0
            s11 = 0.0
            s01 = 0.0
            s10 = 0.0
            for i in range(3):
                d0 = f[0, i] - Fn[2 * t, i]
                d1 = f[1, i] - Fn[2 * t + 1, i]
                s00 += Rn[2 * t, i] * d0
                s11 += Rn[2 * t + 1, i] * d1
                s01 += Rn[2 * t, i] * d1
                s10 += Rn[2 * t + 1, i] * d0
            s01 = 0.5 * (s01 + s10)
            energy += 0.5 * bwh[t] * (s00 * s00 + s11 * s11 + 2.0 * s01 * s01)
            for i in range(3):
                t3[0, i] += hbw[t] * (f[0, i] - s00 * Rn[2 * t, i] - s01 * Rn[2 * t + 1, i])
                t3[1, i] += hbw[t] * (f[1, i] - s01 * Rn[2 * t, i] - s11 * Rn[2 * t + 1, i])
        for a in range(3):
            v = tris[t, a]
            for i in range(3):
                rhs[v, i] += t3[0, i] * B[t, a, 0] + t3[1, i] * B[t, a, 1]
    return energy


def _spring_forces(x, v, ei, ej, l0, ks, kd, with_d, out):
    """Spring-damper forces ``f_i = -[k_s (l - l0) + k_d ((v_i - v_j)·d)] d``, ``f_j = -f_i``,
    accumulated into ``out`` (n, 3) (``SpringSet.forces``; ``v`` is read only if ``with_d``)."""
    for s in range(ei.shape[0]):
        i = ei[s]
        j = ej[s]
        e0, e1, e2, length = _edge(x, i, j)
        if length == 0.0:   # coincident ends: no direction, no force (not a crash)
            continue
        d0 = e0 / length
        d1 = e1 / length
        d2 = e2 / length
        mag = ks[s] * (length - l0[s])
        if with_d:
            mag += kd[s] * ((v[i, 0] - v[j, 0]) * d0 + (v[i, 1] - v[j, 1]) * d1
                            + (v[i, 2] - v[j, 2]) * d2)
        out[i, 0] -= mag * d0
        out[i, 1] -= mag * d1
        out[i, 2] -= mag * d2
        out[j, 0] += mag * d0
        out[j, 1] += mag * d1
        out[j, 2] += mag * d2


def _hinge_vectors(x0, x1, x2, i0, i1, i2, i3):
    """One hinge's dihedral angle and its closed-form gradient (``fem.dihedral_angles`` at
    order 1) from the positions' components ``x0``, ``x1``, ``x2``: ``theta`` then the
    gradient's twelve entries over ``(x_i0, x_i1, x_i2, x_i3)``, vertex-major (a tuple: no
    allocation in the hot loop)."""
    e0 = x0[i1] - x0[i0]
    e1 = x1[i1] - x1[i0]
    e2 = x2[i1] - x2[i0]
    p0 = x0[i2] - x0[i0]
    p1 = x1[i2] - x1[i0]
    p2 = x2[i2] - x2[i0]
    q0 = x0[i3] - x0[i0]
    q1 = x1[i3] - x1[i0]
    q2 = x2[i3] - x2[i0]
    ee = e0 * e0 + e1 * e1 + e2 * e2
    le = np.sqrt(ee)
    ep = e0 * p0 + e1 * p1 + e2 * p2
    eq = e0 * q0 + e1 * q1 + e2 * q2
    pq = p0 * q0 + p1 * q1 + p2 * q2
    triple = e0 * (p1 * q2 - p2 * q1) + e1 * (p2 * q0 - p0 * q2) + e2 * (p0 * q1 - p1 * q0)
    theta = np.arctan2(-le * triple, ep * eq - ee * pq)
    # wing normals N0 = e x p, N1 = q x e; heights floored at 1e-3 |e| (as dihedral_angles)
    n00 = e1 * p2 - e2 * p1
    n01 = e2 * p0 - e0 * p2
    n02 = e0 * p1 - e1 * p0
    n10 = q1 * e2 - q2 * e1
    n11 = q2 * e0 - q0 * e2
    n12 = q0 * e1 - q1 * e0
    floor = 1e-6 * ee * ee
    s0 = max(n00 * n00 + n01 * n01 + n02 * n02, floor)
    s1 = max(n10 * n10 + n11 * n11 + n12 * n12, floor)
    s0 = -le / s0 if s0 > 0.0 else 0.0
    s1 = -le / s1 if s1 > 0.0 else 0.0
    g20 = s0 * n00
    g21 = s0 * n01
    g22 = s0 * n02
    g30 = s1 * n10
    g31 = s1 * n11
    g32 = s1 * n12
    inv_ee = 1.0 / ee if ee > 0.0 else 1.0
    a2 = ep * inv_ee
    a3 = eq * inv_ee
    g10 = -(a2 * g20 + a3 * g30)
    g11 = -(a2 * g21 + a3 * g31)
    g12 = -(a2 * g22 + a3 * g32)
    return (theta, -(g10 + g20 + g30), -(g11 + g21 + g31), -(g12 + g22 + g32),
            g10, g11, g12, g20, g21, g22, g30, g31, g32)


_hinge = numba.njit(cache=True, fastmath=False, nogil=True, inline="always")(_hinge_vectors) \
    if HAVE_NUMBA else None


def _hinge_force_of(x0, x1, x2, v0, v1, v2, i0, i1, i2, i3, k, rest, beta):
    """One hinge's elastic coefficient ``s = k (θ - θ̄)``, its fold-rate damper's ``sd = β k
    θ̇`` (``θ̇ = ∇θ·v``) and the gradient's twelve entries: its force on corner ``a`` is
    ``-(s + sd) ∇_a θ``."""
    (theta, g00, g01, g02, g10, g11, g12, g20, g21, g22,
     g30, g31, g32) = _hinge(x0, x1, x2, i0, i1, i2, i3)
    rate = 0.0
    rate += g00 * v0[i0] + g01 * v1[i0] + g02 * v2[i0]
    rate += g10 * v0[i1] + g11 * v1[i1] + g12 * v2[i1]
    rate += g20 * v0[i2] + g21 * v1[i2] + g22 * v2[i2]
    rate += g30 * v0[i3] + g31 * v1[i3] + g32 * v2[i3]
    return (k * (theta - rest), beta * k * rate, g00, g01, g02, g10, g11, g12,
            g20, g21, g22, g30, g31, g32)


_hinge_force = numba.njit(cache=True, fastmath=False, nogil=True, inline="always")(
    _hinge_force_of) if HAVE_NUMBA else None


def _hinge_forces(x, v, hinges, k, rest, beta, with_v, out):
    """Discrete-shell bending forces ``-(k (θ - θ̄) + β k θ̇) ∇θ`` of each hinge
    (``fem.HingeBending.forces``; ``θ̇ = ∇θ·v``, read only if ``with_v``), accumulated into
    ``out`` (n, 3)."""
    x0, x1, x2 = x[:, 0], x[:, 1], x[:, 2]
    vel = v if with_v else x            # (without v the damper's coefficient is 0)
    v0, v1, v2 = vel[:, 0], vel[:, 1], vel[:, 2]
    b = beta if with_v else 0.0
    for h in range(hinges.shape[0]):
        r = _hinge_force(x0, x1, x2, v0, v1, v2, hinges[h, 0], hinges[h, 1], hinges[h, 2],
                         hinges[h, 3], k[h], rest[h], b)
        s = r[0] + r[1]
        for a in range(4):
            j = hinges[h, a]
            out[j, 0] -= s * r[2 + 3 * a]
            out[j, 1] -= s * r[3 + 3 * a]
            out[j, 2] -= s * r[4 + 3 * a]


def _hinge_pass(x0, x1, x2, v0, v1, v2, pad, hinges, hk, hrest, hbeta, hpos, HF):
    """Every hinge's bending force on each of its four vertices, from positions and
    velocities given by component (vertex ``i`` at ``pad + i``), into row ``hpos[h, a]`` of
    ``HF`` (6, 4 h): the elastic force, then the fold-rate damper's. ``hpos`` orders the rows
    by vertex, so that a vertex reads its hinges' rows one after the other (the leapfrog
    kernel's hinge pass)."""
    for h in prange(hinges.shape[0]):
        (s, sd, g00, g01, g02, g10, g11, g12, g20, g21, g22, g30, g31, g32) = _hinge_force(
            x0, x1, x2, v0, v1, v2, pad + hinges[h, 0], pad + hinges[h, 1],
            pad + hinges[h, 2], pad + hinges[h, 3], hk[h], hrest[h], hbeta[h])
        _corner(HF, hpos[h, 0], s, sd, g00, g01, g02)
        _corner(HF, hpos[h, 1], s, sd, g10, g11, g12)
        _corner(HF, hpos[h, 2], s, sd, g20, g21, g22)
        _corner(HF, hpos[h, 3], s, sd, g30, g31, g32)


def _write_corner(HF, row, s, sd, g0, g1, g2):
    HF[0, row] = -s * g0
    HF[1, row] = -s * g1
    HF[2, row] = -s * g2
    HF[3, row] = -sd * g0
    HF[4, row] = -sd * g1
    HF[5, row] = -sd * g2


_corner = numba.njit(cache=True, fastmath=False, nogil=True, inline="always")(_write_corner) \
    if HAVE_NUMBA else None
hinge_pass = numba.njit(cache=True, fastmath=False, nogil=True, parallel=True)(_hinge_pass) \
    if HAVE_NUMBA else None


def _wind_pass(x0, x1, x2, v0, v1, v2, tris, c, w, tpos, HF):
    """Wind on every triangle through its normal (``forces.Wind``): ``c ((w - v̄)·a)/|a| a``
    (``a`` the area vector, ``v̄`` the mean vertex velocity, ``w`` the wind velocity), a
    third to each corner, into rows ``tpos[t, a]`` of ``HF`` (6, ·): the wind's push
    ``c (w·a)/|a| a / 3``, then the relative-velocity damper's ``-c (v̄·a)/|a| a / 3``."""
    for t in prange(tris.shape[0]):
        i = tris[t, 0]
        j = tris[t, 1]
        k = tris[t, 2]
        a0, a1, a2, area = _area_vector(x0, x1, x2, i, j, k)
        push = 0.0
        damp = 0.0
        if area > 0.0:
            scale = c / (3.0 * area)
            push = scale * (w[0] * a0 + w[1] * a1 + w[2] * a2)
            damp = -scale * ((v0[i] + v0[j] + v0[k]) * a0 + (v1[i] + v1[j] + v1[k]) * a1
                             + (v2[i] + v2[j] + v2[k]) * a2) / 3.0
        for corner in range(3):
            row = tpos[t, corner]
            HF[0, row] = push * a0
            HF[1, row] = push * a1
            HF[2, row] = push * a2
            HF[3, row] = damp * a0
            HF[4, row] = damp * a1
            HF[5, row] = damp * a2


wind_pass = numba.njit(cache=True, fastmath=False, nogil=True, parallel=True)(_wind_pass) \
    if HAVE_NUMBA else None


def _area_vector_of(x0, x1, x2, i, j, k):
    """Triangle ``(i, j, k)``'s area vector ``½ (x_j - x_i) × (x_k - x_i)`` and its length,
    from the positions' components."""
    b0 = x0[j] - x0[i]
    b1 = x1[j] - x1[i]
    b2 = x2[j] - x2[i]
    d0 = x0[k] - x0[i]
    d1 = x1[k] - x1[i]
    d2 = x2[k] - x2[i]
    a0 = 0.5 * (b1 * d2 - b2 * d1)
    a1 = 0.5 * (b2 * d0 - b0 * d2)
    a2 = 0.5 * (b0 * d1 - b1 * d0)
    return a0, a1, a2, np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)


_area_vector = numba.njit(cache=True, fastmath=False, nogil=True, inline="always")(
    _area_vector_of) if HAVE_NUMBA else None


def _wind_forces(x, v, tris, c, w, with_v, out):
    """Wind forces ``c ((w - v̄)·a)/|a| a``, a third to each corner of every triangle
    (``forces.Wind.forces``; ``v̄`` the mean vertex velocity, read only if ``with_v``),
    accumulated into ``out`` (n, 3)."""
    x0, x1, x2 = x[:, 0], x[:, 1], x[:, 2]
    for t in range(tris.shape[0]):
        i = tris[t, 0]
        j = tris[t, 1]
        k = tris[t, 2]
        a0, a1, a2, area = _area_vector(x0, x1, x2, i, j, k)
        if area == 0.0:
            continue
        u0 = w[0]
        u1 = w[1]
        u2 = w[2]
        if with_v:
            u0 -= (v[i, 0] + v[j, 0] + v[k, 0]) / 3.0
            u1 -= (v[i, 1] + v[j, 1] + v[k, 1]) / 3.0
            u2 -= (v[i, 2] + v[j, 2] + v[k, 2]) / 3.0
        coeff = c * (u0 * a0 + u1 * a1 + u2 * a2) / area / 3.0
        for q in (i, j, k):
            out[q, 0] += coeff * a0
            out[q, 1] += coeff * a1
            out[q, 2] += coeff * a2


def _system_values(mass, D, K, a, b, out):
    """``out = (mass - a D) - b K`` entrywise in one pass (the implicit matrix's CSR data),
    the same operations in the same order as the numpy version; ``D`` or ``K`` of length 0
    stand for an absent term."""
    with_d = D.shape[0] > 0
    with_k = K.shape[0] > 0
    for i in range(out.shape[0]):
        value = mass[i]
        if with_d:
            value = value - a * D[i]
        if with_k:
            value = value - b * K[i]
        out[i] = value


spring_projection_rhs = _jit(_spring_projection_rhs)
spring_jacobians = _jit(_spring_jacobians)
membrane_projection_rhs = _jit(_membrane_projection_rhs)
system_values = _jit(_system_values)
spring_forces = _jit(_spring_forces)
hinge_forces = _jit(_hinge_forces)
wind_forces = _jit(_wind_forces)


def _spring_coefficient(s, x, v, ei, ej, l0, ks, kd, with_d, coef, inv_l):
    """Spring s = (i, j), ``e = x_i - x_j``, ``l = |e|``: sets ``inv_l[s] = 1/l`` and
    ``coef[s] = [k_s (l - l0) + k_d (v_i - v_j)·e / l] / l``, so that the spring's force on i
    is ``-coef_s e`` (one square root a spring)."""
    i = ei[s]
    j = ej[s]
    e0, e1, e2, length = _edge(x, i, j)
    inv = 1.0 / length if length > 0.0 else 0.0   # coincident ends: no force
    c = ks[s] * (length - l0[s])
    if with_d:
        c += kd[s] * ((v[i, 0] - v[j, 0]) * e0 + (v[i, 1] - v[j, 1]) * e1
                      + (v[i, 2] - v[j, 2]) * e2) * inv
    coef[s] = c * inv
    inv_l[s] = inv


def _damping_coefficient(s, x, w, ei, ej, kd, inv_l, coef):
    """``coef[s] = k_d (w_i - w_j)·e / l²``: spring s's damper on a velocity field ``w``
    (linear in it), at the length ``1/inv_l[s]`` of the last ``_spring_coefficient``."""
    i = ei[s]
    j = ej[s]
    coef[s] = kd[s] * ((w[i, 0] - w[j, 0]) * (x[i, 0] - x[j, 0])
                       + (w[i, 1] - w[j, 1]) * (x[i, 1] - x[j, 1])
                       + (w[i, 2] - w[j, 2]) * (x[i, 2] - x[j, 2])) * inv_l[s] * inv_l[s]


def _gather_vertex(i, x, v, coef, ptr, nbr, spr, inv_m, base, drag, free, out):
    """``out_i = base_i - drag_i v_i - inv_m_i Σ_s coef_s (x_i - x_j)`` over the springs at
    vertex i (``ptr``/``nbr``/``spr``: vertex → neighbour and spring adjacency); 0 at a fixed
    pin. Each vertex sums its own springs: no atomics, and the sums do not depend on the
    thread count."""
    if not free[i]:
        out[i, 0] = 0.0
        out[i, 1] = 0.0
        out[i, 2] = 0.0
        return
    f0 = 0.0
    f1 = 0.0
    f2 = 0.0
    for p in range(ptr[i], ptr[i + 1]):
        j = nbr[p]
        c = coef[spr[p]]
        f0 -= c * (x[i, 0] - x[j, 0])
        f1 -= c * (x[i, 1] - x[j, 1])
        f2 -= c * (x[i, 2] - x[j, 2])
    out[i, 0] = base[i, 0] + inv_m[i] * f0 - drag[i] * v[i, 0]
    out[i, 1] = base[i, 1] + inv_m[i] * f1 - drag[i] * v[i, 1]
    out[i, 2] = base[i, 2] + inv_m[i] * f2 - drag[i] * v[i, 2]


def _inline(fn):
    return numba.njit(cache=True, fastmath=False, nogil=True, inline="always")(fn) \
        if HAVE_NUMBA else fn


_spring_coefficient_c = _inline(_spring_coefficient)
_damping_coefficient_c = _inline(_damping_coefficient)
_gather_vertex_c = _inline(_gather_vertex)


def _spring_accelerations(x, v, ei, ej, l0, ks, kd, with_d, coef, inv_l, ptr, nbr, spr, inv_m,
                          base, drag, free, out):
    """Accelerations (n, 3) from spring sets, gravity (``base``, m/s²) and air drag (``drag``,
    1/s) at ``(x, v)``: every spring's coefficient, then every vertex's gather."""
    for s in prange(ei.shape[0]):
        _spring_coefficient_c(s, x, v, ei, ej, l0, ks, kd, with_d, coef, inv_l)
    for i in prange(x.shape[0]):
        _gather_vertex_c(i, x, v, coef, ptr, nbr, spr, inv_m, base, drag, free, out)


def _verlet_steps(x, v, a, steps, h, ei, ej, l0, ks, kd, with_d, coef, inv_l, ptr, nbr, spr,
                  inv_m, base, drag, free, a_new, w, zero, est):
    """``steps`` velocity-Verlet steps of ``h`` s in place on ``x``, ``v`` and ``a`` (the
    acceleration at the current state, carried from step to step).

    ``v½ = v + ½h a``, ``x' = x + h v½``, ``a' = a(x', ṽ)`` with the predicted ``ṽ = v + h a``,
    ``v' = v½ + ½h a'``. The next step's opening acceleration ``a(x', v')`` is ``a'`` plus the
    dampers' (springs' and air's) force on ``v' - ṽ``, which is linear in it: one damping pass
    instead of a second evaluation (none without damping). ``est[k]`` gets step k's local
    error estimate of the positions, ``h²/6 · rms_i |a'_i - a_i|`` (the leading term
    ``h³ x⁽³⁾/6``), in m.
    """
    n = x.shape[0]
    m = ei.shape[0]
    half = 0.5 * h
    damped = with_d or drag.max() > 0.0
    for k in range(steps):
        for i in prange(n):
            for c in range(3):
                w[i, c] = v[i, c] + h * a[i, c]        # predicted velocity
                v[i, c] += half * a[i, c]
                x[i, c] += h * v[i, c]
        for s in prange(m):
            _spring_coefficient_c(s, x, w, ei, ej, l0, ks, kd, with_d, coef, inv_l)
        # the gather reads the springs' coefficients and the positions only, so each vertex
        # can close its own step in the same pass
        err2 = 0.0
        for i in prange(n):
            _gather_vertex_c(i, x, w, coef, ptr, nbr, spr, inv_m, base, drag, free, a_new)
            for c in range(3):
                d = a_new[i, c] - a[i, c]
                err2 += d * d
                v[i, c] += half * a_new[i, c]
                w[i, c] = v[i, c] - w[i, c]            # v' - ṽ
                a[i, c] = a_new[i, c]
        est[k] = h * h / 6.0 * np.sqrt(err2 / n)
        if damped:
            for s in prange(m):
                if with_d:
                    _damping_coefficient_c(s, x, w, ei, ej, kd, inv_l, coef)
                else:
                    coef[s] = 0.0
            for i in prange(n):
                _gather_vertex_c(i, x, w, coef, ptr, nbr, spr, inv_m, zero, drag, free, a_new)
                for c in range(3):
                    a[i, c] += a_new[i, c]


def _pjit(fn):
    return numba.njit(cache=True, fastmath=False, nogil=True, parallel=True)(fn) \
        if HAVE_NUMBA else fn


spring_accelerations = _pjit(_spring_accelerations)
verlet_steps = _pjit(_verlet_steps)


# The leapfrog kernel is compiled with reassociation and fused multiply-adds (the vertex's
# sum over its springs vectorizes): deterministic on a machine, but not the same rounding
# as the numpy path (which stays the oracle to ~1e-12 m).
_LEAPFROG_MATH = {"contract", "reassoc", "nsz"}
_TINY = 1e-300     # added to |e|² so that a padding slot (e = 0, k = 0) gives 0, not NaN


def _leapfrog_steps(x, v, a, ad, steps, h, nb, kl, ks, kd, with_d, inv_m, base, drag, free,
                    x1, v1, est, hinges, hk, hrest, hbeta, hpos, tris, wind_c, tpos, W,
                    hptr, HF):
    """``steps`` leapfrog steps of ``h`` s on ``(x, v, a, ad)``, one pass over the vertices
    a step; the new state is left in ``x``, ``v``, ``a`` (``x1``, ``v1``: scratch).

    Kick–drift–kick with the kicks between steps merged: the frame opens with ``v½ = v +
    ½h a``, ``x ← x + h v½``; each pass computes every vertex's acceleration ``a(x, v½)``
    from its own springs (``nb``/``kl``/``ks``/``kd``: per-vertex slots, padding slots point
    at the vertex itself with zero stiffness) and kicks and drifts it (``v½ ← v½ + h a``,
    ``x ← x + h v½``) into the other buffer; the last pass only half-kicks, so the frame ends
    with the synchronized velocity. The springs' dampers see the velocity half a step old;
    air drag (``drag``: b A/m per vertex, diagonal) is taken at the end velocity, solved
    exactly (``a' = a(x', v½) / (1 + ½h drag)``), so that it adds no first-order error.
    ``ad`` carries the springs' dampers' share of ``a``; ``est[k]`` is step k's local error
    estimate of the positions (m, RMS over the vertices): ``h²/6 |Δa|`` (the leading
    ``h³ x⁽³⁾/6``) plus ``h²/2 |Δa_d|`` (the dampers' half-step lag).

    Discrete-shell hinges (``hinges`` (h, 4), rigidity × weight ``hk``, rest angle
    ``hrest``, fold-rate damping ``hbeta``; none: h = 0): a pass over the hinges a step writes
    each hinge's force on each of its vertices into the columns of ``HF`` (6, 4 h; elastic,
    then damper) that ``hpos`` gives, ordered by vertex: vertex ``i`` sums rows ``hptr[i]`` to
    ``hptr[i + 1]``. Wind (``tris`` (m, 3), coefficient ``wind_c``, ``W[k]`` the wind
    velocity at the end of step k; none: m = 0) adds a pass over its triangles into the rows
    ``tpos`` gives; its relative-velocity term is a damper (half a step behind).
    """
    n, slots = nb.shape
    half = 0.5 * h
    for i in prange(n):
        for c in range(3):
            v[i, c] += half * a[i, c]
            x[i, c] += h * v[i, c]
    nh = hinges.shape[0]
    nt = tris.shape[0]
    for k in range(steps):
        last = k == steps - 1
        kick = half if last else h
        drift = 0.0 if last else h
        err_a = 0.0
        err_d = 0.0
        if nh:
            hinge_pass(x[:, 0], x[:, 1], x[:, 2], v[:, 0], v[:, 1], v[:, 2], 0, hinges, hk,
                       hrest, hbeta, hpos, HF)
        if nt:
            wind_pass(x[:, 0], x[:, 1], x[:, 2], v[:, 0], v[:, 1], v[:, 2], tris, wind_c, W[k],
                      tpos, HF)
        for i in prange(n):
            if not free[i]:
                for c in range(3):
                    x1[i, c] = x[i, c]
                    v1[i, c] = 0.0
                    a[i, c] = 0.0
                    ad[i, c] = 0.0
                continue
            xi0 = x[i, 0]
            xi1 = x[i, 1]
            xi2 = x[i, 2]
            vi0 = v[i, 0]
            vi1 = v[i, 1]
            vi2 = v[i, 2]
            f0 = 0.0
            f1 = 0.0
            f2 = 0.0
            g0 = 0.0
            g1 = 0.0
            g2 = 0.0
            if with_d:
                for q in range(slots):
                    j = nb[i, q]
                    e0 = xi0 - x[j, 0]
                    e1 = xi1 - x[j, 1]
                    e2 = xi2 - x[j, 2]
                    inv = 1.0 / np.sqrt(e0 * e0 + e1 * e1 + e2 * e2 + _TINY)
                    c = ks[i, q] - kl[i, q] * inv
                    cd = kd[i, q] * ((vi0 - v[j, 0]) * e0 + (vi1 - v[j, 1]) * e1
                                     + (vi2 - v[j, 2]) * e2) * (inv * inv)
                    f0 -= c * e0
                    f1 -= c * e1
                    f2 -= c * e2
                    g0 -= cd * e0
                    g1 -= cd * e1
                    g2 -= cd * e2
            else:
                for q in range(slots):
                    j = nb[i, q]
                    e0 = xi0 - x[j, 0]
                    e1 = xi1 - x[j, 1]
                    e2 = xi2 - x[j, 2]
                    c = ks[i, q] - kl[i, q] / np.sqrt(e0 * e0 + e1 * e1 + e2 * e2 + _TINY)
                    f0 -= c * e0
                    f1 -= c * e1
                    f2 -= c * e2
            for t in range(hptr[i], hptr[i + 1]):
                f0 += HF[0, t]
                f1 += HF[1, t]
                f2 += HF[2, t]
                g0 += HF[3, t]
                g1 += HF[4, t]
                g2 += HF[5, t]
            w = inv_m[i]
            d0 = w * g0
            d1 = w * g1
            d2 = w * g2
            # air drag at the end velocity v' = v½ + ½h a' (solved: one division)
            s = 1.0 / (1.0 + half * drag[i])
            a0 = (base[i, 0] + w * f0 + d0 - drag[i] * vi0) * s
            a1 = (base[i, 1] + w * f1 + d1 - drag[i] * vi1) * s
            a2 = (base[i, 2] + w * f2 + d2 - drag[i] * vi2) * s
            err_a += ((a0 - a[i, 0]) ** 2 + (a1 - a[i, 1]) ** 2 + (a2 - a[i, 2]) ** 2)
            err_d += ((d0 - ad[i, 0]) ** 2 + (d1 - ad[i, 1]) ** 2 + (d2 - ad[i, 2]) ** 2)
            a[i, 0] = a0
            a[i, 1] = a1
            a[i, 2] = a2
            ad[i, 0] = d0
            ad[i, 1] = d1
            ad[i, 2] = d2
            u0 = vi0 + kick * a0
            u1 = vi1 + kick * a1
            u2 = vi2 + kick * a2
            v1[i, 0] = u0
            v1[i, 1] = u1
            v1[i, 2] = u2
            x1[i, 0] = xi0 + drift * u0
            x1[i, 1] = xi1 + drift * u1
            x1[i, 2] = xi2 + drift * u2
        est[k] = h * h * (np.sqrt(err_a / n) / 6.0 + 0.5 * np.sqrt(err_d / n))
        x, x1 = x1, x
        v, v1 = v1, v
    if steps % 2:
        # the state ended in the scratch buffers: copy it back
        for i in prange(n):
            for c in range(3):
                x1[i, c] = x[i, c]
                v1[i, c] = v[i, c]


leapfrog_steps = numba.njit(cache=True, fastmath=_LEAPFROG_MATH, nogil=True, parallel=True)(
    _leapfrog_steps) if HAVE_NUMBA else None


def _leapfrog_family_steps(X, V, A, AD, steps, h, off, kl, ks, kd, with_d, w_free, free_f,
                           base, drag, E, C, est, pad, block):
    """``_leapfrog_steps`` for springs that fall into a few *offset families*: family ``q``
    holds the springs from vertex ``i`` to ``i + off[q]`` (``off``: a tuple, so that the
    loop over the families unrolls; ``kl``/``ks``/``kd``: (F, n), zero where vertex ``i``
    has no such spring), as a structured grid's springs do (six families: the two
    structural, two shear and two bend directions). The same step and estimate, laid out so
    that every loop runs over consecutive vertices and vectorizes (no gathers); each spring
    is computed once, not once from each end.

    Structure of arrays: ``X``, ``V`` (3, n + 2 pad), vertex ``i`` at column ``pad + i``
    (``pad`` ≥ the largest offset; the padding columns are never moved); ``A``, ``AD``,
    ``base`` (3, n); ``w_free`` = 1/m at free vertices, 0 at pins; ``free_f`` 1.0 / 0.0.
    A step is two passes over blocks of ``block`` vertices (one a thread): (1) every
    family's spring from its lower vertex: the vector ``e`` into ``E`` (3, F (n + pad)), the
    spring's coefficient ``k_s - k_s l0 / |e|`` and the damper's ``k_d (Δv·e) / |e|²`` into
    ``C`` (2, F (n + pad), zeros: the dampers' row stays zero without dampers); (2) each
    vertex sums ``c e`` at ``i`` minus ``c e`` at ``i - off[q]`` over the families, kicks
    and drifts. Indices are unsigned so that numba adds no
    negative-index wraparound (which would turn the loads into gathers).
    """
    n = w_free.shape[0]
    width = n + pad
    half = 0.5 * h
    nblk = (n + block - 1) // block
    x0, x1, x2 = X[0], X[1], X[2]
    v0, v1, v2 = V[0], V[1], V[2]
    a0_, a1_, a2_ = A[0], A[1], A[2]
    d0_, d1_, d2_ = AD[0], AD[1], AD[2]
    e0_, e1_, e2_ = E[0], E[1], E[2]
    cs_, cd_ = C[0], C[1]
    b0_, b1_, b2_ = base[0], base[1], base[2]
    klf, ksf, kdf = kl.ravel(), ks.ravel(), kd.ravel()
    part_a = np.zeros(nblk)
    part_d = np.zeros(nblk)
    for i in prange(n):
        p = pad + i
        v0[p] += half * a0_[i]
        v1[p] += half * a1_[i]
        v2[p] += half * a2_[i]
        x0[p] += h * v0[p]
        x1[p] += h * v1[p]
        x2[p] += h * v2[p]
    for k in range(steps):
        last = k == steps - 1
        kick = half if last else h
        drift = 0.0 if last else h
        for bk in prange(nblk):
            lo = bk * block
            m = np.uint64(min(n, lo + block) - lo)
            for q in range(len(off)):
                ia = np.uint64(pad + lo)
                ib = np.uint64(pad + lo + off[q])
                kq = np.uint64(q * n + lo)
                sq = np.uint64(q * width + pad + lo)
                if with_d:
                    for t in range(m):
                        e0 = x0[ib + t] - x0[ia + t]
                        e1 = x1[ib + t] - x1[ia + t]
                        e2 = x2[ib + t] - x2[ia + t]
                        inv = 1.0 / np.sqrt(e0 * e0 + e1 * e1 + e2 * e2 + _TINY)
                        e0_[sq + t] = e0
                        e1_[sq + t] = e1
                        e2_[sq + t] = e2
                        cs_[sq + t] = ksf[kq + t] - klf[kq + t] * inv
                        cd_[sq + t] = kdf[kq + t] * ((v0[ib + t] - v0[ia + t]) * e0
                                                     + (v1[ib + t] - v1[ia + t]) * e1
                                                     + (v2[ib + t] - v2[ia + t]) * e2) * (inv * inv)
                else:
                    for t in range(m):
                        e0 = x0[ib + t] - x0[ia + t]
                        e1 = x1[ib + t] - x1[ia + t]
                        e2 = x2[ib + t] - x2[ia + t]
                        e0_[sq + t] = e0
                        e1_[sq + t] = e1
                        e2_[sq + t] = e2
                        cs_[sq + t] = ksf[kq + t] - klf[kq + t] / np.sqrt(e0 * e0 + e1 * e1
                                                                          + e2 * e2 + _TINY)
        for bk in prange(nblk):
            lo = bk * block
            m = np.uint64(min(n, lo + block) - lo)
            u = np.uint64(lo)
            p0 = np.uint64(pad + lo)
            ea = 0.0
            ed = 0.0
            for t in range(m):
                i = u + t
                p = p0 + t
                f0 = 0.0
                f1 = 0.0
                f2 = 0.0
                g0 = 0.0
                g1 = 0.0
                g2 = 0.0
                for q in range(len(off)):
                    sa = np.uint64(q * width) + p
                    sb = sa - np.uint64(off[q])
                    ca = cs_[sa]
                    cb = cs_[sb]
                    ea0 = e0_[sa]
                    ea1 = e1_[sa]
                    ea2 = e2_[sa]
                    eb0 = e0_[sb]
                    eb1 = e1_[sb]
                    eb2 = e2_[sb]
                    f0 += ca * ea0 - cb * eb0
                    f1 += ca * ea1 - cb * eb1
                    f2 += ca * ea2 - cb * eb2
                    da = cd_[sa]       # zero without dampers (never written)
                    db = cd_[sb]
                    g0 += da * ea0 - db * eb0
                    g1 += da * ea1 - db * eb1
                    g2 += da * ea2 - db * eb2
                w = w_free[i]
                d0 = w * g0
                d1 = w * g1
                d2 = w * g2
                # air drag at the end velocity v' = v½ + ½h a' (solved: one division)
                sc = 1.0 / (1.0 + half * drag[i])
                va0 = v0[p]
                va1 = v1[p]
                va2 = v2[p]
                a0 = (b0_[i] + w * f0 + d0 - drag[i] * va0) * sc
                a1 = (b1_[i] + w * f1 + d1 - drag[i] * va1) * sc
                a2 = (b2_[i] + w * f2 + d2 - drag[i] * va2) * sc
                ea += (a0 - a0_[i]) ** 2 + (a1 - a1_[i]) ** 2 + (a2 - a2_[i]) ** 2
                ed += (d0 - d0_[i]) ** 2 + (d1 - d1_[i]) ** 2 + (d2 - d2_[i]) ** 2
                a0_[i] = a0
                a1_[i] = a1
                a2_[i] = a2
                d0_[i] = d0
                d1_[i] = d1
                d2_[i] = d2
                fr = free_f[i]
                u0 = (va0 + kick * a0) * fr
                u1 = (va1 + kick * a1) * fr
                u2 = (va2 + kick * a2) * fr
                v0[p] = u0
                v1[p] = u1
                v2[p] = u2
                x0[p] += drift * u0
                x1[p] += drift * u1
                x2[p] += drift * u2
            part_a[bk] = ea
            part_d[bk] = ed
        err_a = 0.0
        err_d = 0.0
        for bk in range(nblk):     # in block order: the estimate does not depend on threads'
            err_a += part_a[bk]    # scheduling
            err_d += part_d[bk]
        est[k] = h * h * (np.sqrt(err_a / n) / 6.0 + 0.5 * np.sqrt(err_d / n))


leapfrog_family_steps = numba.njit(cache=True, fastmath=_LEAPFROG_MATH, error_model="numpy",
                                   nogil=True, parallel=True)(_leapfrog_family_steps) \
    if HAVE_NUMBA else None


def _move_ends(x, a, b, wa, wb, d0, d1, d2):
    """``x_a += wa d``, ``x_b -= wb d``: a constraint's correction of its two ends."""
    x[a, 0] += wa * d0
    x[a, 1] += wa * d1
    x[a, 2] += wa * d2
    x[b, 0] -= wb * d0
    x[b, 1] -= wb * d1
    x[b, 2] -= wb * d2


_move = numba.njit(cache=True, fastmath=False, nogil=True, inline="always")(_move_ends) \
    if HAVE_NUMBA else _move_ends


def _xpbd_springs(x, xp, ei, ej, l0, ka, kb, kc, w, lam, lo, hi):
    """One Gauss–Seidel sweep over the springs ``lo`` to ``hi`` (see ``_xpbd_project``)."""
    for s in range(lo, hi):
        cc = kc[s]
        if cc == 0.0:
            continue
        a = ei[s]
        b = ej[s]
        e0, e1, e2, length = _edge(x, a, b)
        if length <= 0.0:
            continue
        inv = 1.0 / length
        n0 = e0 * inv
        n1 = e1 * inv
        n2 = e2 * inv
        rate = (((x[a, 0] - xp[a, 0]) - (x[b, 0] - xp[b, 0])) * n0
                + ((x[a, 1] - xp[a, 1]) - (x[b, 1] - xp[b, 1])) * n1
                + ((x[a, 2] - xp[a, 2]) - (x[b, 2] - xp[b, 2])) * n2)
        dl = -(ka[s] * (length - l0[s]) + kb[s] * rate + cc * lam[s])
        lam[s] += dl
        _move(x, a, b, w[a] * dl, w[b] * dl, n0, n1, n2)


def _xpbd_limits(x, ei, ej, w, limited, lmax, lo, hi):
    """The strain limit's hard constraints ``lo`` to ``hi`` (see ``_xpbd_project``)."""
    for q in range(lo, hi):
        s = limited[q]
        a = ei[s]
        b = ej[s]
        ws = w[a] + w[b]
        if ws == 0.0:
            continue
        e0, e1, e2, length = _edge(x, a, b)
        if length <= lmax[q]:
            continue
        dl = (lmax[q] - length) / (ws * length)
        _move(x, a, b, w[a] * dl, w[b] * dl, e0, e1, e2)


_springs_sweep = numba.njit(cache=True, fastmath=False, nogil=True, inline="always")(
    _xpbd_springs) if HAVE_NUMBA else _xpbd_springs
_limits_sweep = numba.njit(cache=True, fastmath=False, nogil=True, inline="always")(
    _xpbd_limits) if HAVE_NUMBA else _xpbd_limits


def _xpbd_project(x, xp, ei, ej, l0, ka, kb, kc, w, lam, passes, limited, lmax, tv, tp, tmax,
                  cuts, lcuts):
    """``passes`` Gauss–Seidel passes over the springs as compliant distance constraints
    (XPBD): each spring's multiplier ``lam`` (zeroed here, accumulated over the passes) grows
    by ``Δλ = -(ka C + kb ∇C·(x - xp) + kc λ)`` with ``C = |x_a - x_b| - l0``, and each end
    moves by its inverse mass ``w`` times ``Δλ`` along the spring (``ka``, ``kb``, ``kc``:
    ``solvers.integrators.xpbd``; all 0 for a spring between two pinned vertices, which is
    skipped). After the springs, each pass moves the springs ``limited`` (indices) longer
    than ``lmax`` back to it, as hard constraints (the strain limit), and then each tethered
    vertex ``tv`` farther than ``tmax`` from its pin ``tp`` back onto that sphere (long-range
    attachments; the pin does not move).

    The springs come in three runs, ``cuts = (0, c1, c2, m)``: those of two vertex-disjoint
    parts of the mesh, swept side by side (two threads), then those between the parts; the
    limited springs likewise at ``lcuts``. The parts are fixed by the model, not the thread
    count, so a result is the same bits on one thread or two."""
    for s in range(ei.shape[0]):
        lam[s] = 0.0
    for _ in range(passes):
        for part in prange(2):
            _springs_sweep(x, xp, ei, ej, l0, ka, kb, kc, w, lam, cuts[part], cuts[part + 1])
        _springs_sweep(x, xp, ei, ej, l0, ka, kb, kc, w, lam, cuts[2], cuts[3])
        for part in prange(2):
            _limits_sweep(x, ei, ej, w, limited, lmax, lcuts[part], lcuts[part + 1])
        _limits_sweep(x, ei, ej, w, limited, lmax, lcuts[2], lcuts[3])
        for q in prange(tv.shape[0]):
            a = tv[q]
            e0, e1, e2, length = _edge(x, a, tp[q])
            if length <= tmax[q]:
                continue
            f = tmax[q] / length
            x[a, 0] = x[tp[q], 0] + f * e0
            x[a, 1] = x[tp[q], 1] + f * e1
            x[a, 2] = x[tp[q], 2] + f * e2


xpbd_project = _pjit(_xpbd_project)


def _xpbd_steps(x, v, xp, steps, h, ei, ej, l0, ka, kb, kc, w, lam, base, drag, passes,
                limited, lmax, tv, tp, tmax, cuts, lcuts):
    """``steps`` XPBD steps of ``h`` s on ``(x, v)`` in place (``xp``, ``lam``: scratch): each
    kicks the free vertices (``w > 0``) by the explicit acceleration ``base - drag v``,
    predicts ``x + h v``, projects the springs (``xpbd_project``) and sets ``v = (x - xp) /
    h``. Pinned vertices (``w = 0``, zero velocity) stay where they are."""
    n = x.shape[0]
    for _ in range(steps):
        for i in prange(n):
            if w[i] > 0.0:
                for c in range(3):
                    v[i, c] += h * (base[i, c] - drag[i] * v[i, c])
            for c in range(3):
                xp[i, c] = x[i, c]
                x[i, c] += h * v[i, c]
        xpbd_project(x, xp, ei, ej, l0, ka, kb, kc, w, lam, passes, limited, lmax, tv, tp,
                     tmax, cuts, lcuts)
        for i in prange(n):
            for c in range(3):
                v[i, c] = (x[i, c] - xp[i, c]) / h


xpbd_steps = _pjit(_xpbd_steps)
