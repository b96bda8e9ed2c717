"""Contact: cloth against colliders (``solvers.colliders``) and against itself.

Contact is split in two, as in Bridson et al. 2002 ("Robust treatment of collisions, contact
and friction for cloth animation") and Baraff–Witkin 1998:

* ``Contact``, a force term: a penalty ``f = k_c (d − φ) n`` inside a layer of thickness ``d``
  (energy ``½ k_c (d − φ)²``: conservative) with its Jacobian ``−k_c n nᵀ`` on a static
  diagonal pattern, plus regularized Coulomb friction against the relative tangential
  velocity ``u = (I − n nᵀ)(v − v_c)``: a stiff viscous force ``−η u`` (the static regime)
  capped at ``μ |f_n|`` (the kinetic regime ``−μ |f_n| u/|u|``), with its velocity Jacobian, so
  the implicit solve handles both. Friction only ever removes energy: it is ``−∂R/∂v`` of the
  convex dissipation function ``R`` (a Huber function of ``|u|``), and ``u · f_t <= 0``.
* ``ContactProjection``, a post-step correction (continuous along the step): a vertex whose
  segment ``x → x'`` (in the collider's moving frame) enters the shape is put back on the
  surface where it entered, its tangential motion kept, and its inward relative velocity
  removed. This is what stops tunnelling when a vertex (or the collider) moves more than the
  layer thickness in one step.

Self-contact (``SelfContact``) is a vertex–vertex repulsion between vertices that are not
neighbours at rest, found with ``cKDTree.query_pairs`` each step: an explicit penalty force
(no Jacobian: the pairs change every step and could not live in a static pattern) and a
post-step inelastic impulse on approaching pairs. It holds layers apart when the thickness is
at least about the edge length (vertex–triangle and edge–edge tests are not done).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .forces import BlockPattern, ForceTerm
from .model import State

_EYE = np.eye(3)


# --------------------------------------------------------------------------- contact force
def _per_collider(value, m: int, what: str) -> np.ndarray:
    out = np.broadcast_to(np.asarray(value, np.float64), (m,)).copy()
    if np.any(out < 0):
        raise ValueError(f"contact {what} must be non-negative")
    return out


class Contact(ForceTerm):
    """Penalty contact with regularized Coulomb friction against rigid colliders.

    Per vertex i and collider c with signed distance ``φ`` and layer thickness ``d_c``:

    * normal force ``f_n = k_i (d_c − φ) n`` where ``φ < d_c``; energy ``½ k_i (d_c − φ)²``;
    * friction ``f_t = −η_i u`` if ``η_i |u| <= μ_c |f_n|`` (static: a stiff tangential
      damper), else ``−μ_c |f_n| u/|u|`` (kinetic), ``u = (I − n nᵀ)(v − v_c)``. It is
      ``−∂R/∂v`` of ``R = ½ η |u|²`` (static) / ``μ|f_n| |u| − (μ|f_n|)²/(2η)`` (kinetic),
      a convex function, so friction only dissipates. Its dependence on x (through n and
      ``|f_n|``) is lagged: ``jacobian_x`` has the penalty's derivative only.

    ``jacobian_x`` (definite part) ``−k n nᵀ`` per active pair, on a static diagonal pattern
    (inactive vertices get zero blocks); ``exact=True`` adds the curvature term
    ``k (d − φ) ∇²φ``. ``jacobian_v``: ``−η (I − n nᵀ)`` (static) or
    ``−μ|f_n|/|u| (I − n nᵀ − t tᵀ)`` (kinetic, ``t = u/|u|``), symmetric negative semi-definite.

    Parameters
    ----------
    colliders : the rigid colliders.
    thickness : m, scalar or one per collider: the layer in which the penalty acts.
    friction : μ (dimensionless), scalar or one per collider.
    stiffness : k_c in N/m, scalar or (n,) per vertex; ``m_i / h²`` is a good scale for
        implicit integrators (a resting vertex then sinks ``g h²`` into the layer).
    n : vertex count.
    friction_damping : η in N·s/m, scalar or (n,); default ``100 k_c h``-like values are
        chosen by the caller (pipeline.scene.colliders uses ``100 m_i / h``). The static regime
        creeps at ``|f_t| / η``.
    active : (n,) bool, the vertices that collide (pinned ones need not); default all.
    """

    name = "contact"

    def __init__(self, colliders, thickness, friction, stiffness, n, friction_damping=None,
                 active=None):
        self.colliders = tuple(colliders)
        m = len(self.colliders)
        self.thickness = _per_collider(thickness, m, "thickness")
        self.friction = _per_collider(friction, m, "friction")
        self.k = np.broadcast_to(np.asarray(stiffness, np.float64), (n,)).copy()
        if np.any(self.k <= 0):
            raise ValueError("contact stiffness must be positive")
        eta = 0.0 if friction_damping is None else friction_damping
        self.eta = np.broadcast_to(np.asarray(eta, np.float64), (n,)).copy()
        self.n = n
        self.active = np.ones(n, bool) if active is None else np.asarray(active, bool).copy()
        idx = np.arange(n)
        self.pattern_x = BlockPattern(idx, idx, idx, np.ones(n))
        has_friction = np.any(self.friction > 0) and np.any(self.eta > 0)
        self.pattern_v = self.pattern_x if has_friction else None
        self._cache_key = None
        self._cache = None

    # contacts of one configuration: per collider (vertex indices, query), shared by forces,
    # energy and both Jacobians of one step
    def _contacts(self, x, t, hessian=False):
        key = (float(t), hessian)
        if self._cache_key == key and np.array_equal(self._cache[0], x):
            return self._cache[1]
        out = []
        xa = x[self.active]
        ids = np.flatnonzero(self.active)
        for c, col in enumerate(self.colliders):
            phi = col.signed_distance(xa, t)
            hit = phi < self.thickness[c]
            if not hit.any():
                continue
            i = ids[hit]
            out.append((c, i, col.query(x[i], t, hessian)))
        self._cache_key, self._cache = key, (x.copy(), out)
        return out

    def _friction(self, c, i, q, v):
        """Relative tangential velocity u, cap μ|f_n|, and the static mask for one collider."""
        n = q.normal
        rel = v[i] - q.velocity
        u = rel - np.einsum("ij,ij->i", rel, n)[:, None] * n
        cap = self.friction[c] * self.k[i] * (self.thickness[c] - q.phi)
        speed = np.linalg.norm(u, axis=1)
        static = self.eta[i] * speed <= cap
        return u, speed, cap, static

    def forces(self, x, v, t=0.0):
        f = np.zeros_like(x)
        for c, i, q in self._contacts(x, t):
            fn = (self.k[i] * (self.thickness[c] - q.phi))[:, None] * q.normal
            np.add.at(f, i, fn)
            if self.pattern_v is not None and self.friction[c] > 0:
                u, speed, cap, static = self._friction(c, i, q, v)
                scale = np.where(static, self.eta[i],
                                 cap / np.where(speed > 0, speed, 1.0))
                np.add.at(f, i, -scale[:, None] * u)
        return f

    def energy(self, x, t=0.0):
        return float(sum(0.5 * np.sum(self.k[i] * (self.thickness[c] - q.phi) ** 2)
                         for c, i, q in self._contacts(x, t)))

    def dissipation(self, x, v):
        # the Rayleigh-like potential of the friction (its -∂/∂v is f_t at fixed x); the time
        # of the last force evaluation is used for the collider velocity
        if self.pattern_v is None or self._cache_key is None:
            return 0.0
        total = 0.0
        for c, i, q in self._contacts(x, self._cache_key[0]):
            if self.friction[c] == 0:
                continue
            u, speed, cap, static = self._friction(c, i, q, v)
            eta = self.eta[i]
            r = np.where(static, 0.5 * eta * speed**2,
                         cap * speed - 0.5 * cap**2 / np.where(eta > 0, eta, 1.0))
            total += float(np.sum(r))
        return total

    def force_rate(self, x, v, t=0.0):
        """``∂f/∂t`` at fixed x (n, 3), from the colliders' motion: ``∂φ/∂t = −n·v_c`` so the
        penalty's rate is ``k (n·v_c) n``. Implicit integrators add it to their linearization
        (without it a cloth carried by a moving collider is held back by ``K h v``)."""
        if not any(col.moving for col in self.colliders):
            return None
        r = np.zeros_like(x)
        for c, i, q in self._contacts(x, t):
            if self.colliders[c].moving:
                vn = np.einsum("ij,ij->i", q.velocity, q.normal)
                np.add.at(r, i, (self.k[i] * vn)[:, None] * q.normal)
        return r

    def jacobian_x(self, x, v, t=0.0, exact=False):
        J = np.zeros((self.n, 3, 3))
        for c, i, q in self._contacts(x, t, hessian=exact):
            n = q.normal
            blocks = -self.k[i, None, None] * (n[:, :, None] * n[:, None, :])
            if exact:
                blocks += (self.k[i] * (self.thickness[c] - q.phi))[:, None, None] * q.hessian
            np.add.at(J, i, blocks)
        return J

    def jacobian_v(self, x, v, t=0.0):
        if self.pattern_v is None:
            return None
        J = np.zeros((self.n, 3, 3))
        for c, i, q in self._contacts(x, t):
            if self.friction[c] == 0:
                continue
            n = q.normal
            P = _EYE - n[:, :, None] * n[:, None, :]
            u, speed, cap, static = self._friction(c, i, q, v)
            tdir = u / np.where(speed > 0, speed, 1.0)[:, None]
            kin = cap / np.where(speed > 0, speed, 1.0)
            blocks = np.where(static[:, None, None], -self.eta[i, None, None] * P,
                              -kin[:, None, None] * (P - tdir[:, :, None] * tdir[:, None, :]))
            np.add.at(J, i, blocks)
        return J


# --------------------------------------------------------------------------- post-step CCD
class ContactProjection:
    """Continuous collision check along each step against rigid colliders.

    For each collider, in its frame (so the collider's own motion is included), a vertex
    going from ``y0`` (start of the step, time t) to ``y1`` (end, t + h) is checked against a
    barrier surface ``φ = b``: the contact layer's outer boundary ``b = d`` for a vertex that
    started outside the layer (it arrived faster than the penalty could act: caught at the
    layer, so no penalty energy is stored), the collider surface ``b = 0`` for a vertex that
    started inside the layer (the penalty is in charge of it; this only stops it crossing the
    surface). A vertex that ends beyond the barrier, or whose segment passes through it, is
    put back: the entry point is found by sphere tracing the segment on ``φ − b`` (a signed
    distance never skips a surface), the rest of the motion is kept in the tangent plane
    there, a last push along the normal removes what is still beyond, and the relative
    velocity's inward normal component is removed (an inelastic contact: the velocity change
    removes kinetic energy, it never adds any). Vertices already inside the collider at the
    start are pushed out to its surface. Pinned vertices are left alone.

    Work counter: ``n_projected`` (vertex corrections in all).
    """

    def __init__(self, colliders, free: np.ndarray, thickness=0.0, max_trace: int = 48):
        self.colliders = tuple(colliders)
        self.thickness = _per_collider(thickness, len(self.colliders), "thickness")
        self.free = np.asarray(free, bool)
        self.max_trace = int(max_trace)
        self.n_projected = 0

    def _trace(self, col, y0, d, length, barrier, psi0):
        """Sphere tracing of ``ψ = φ − barrier`` along ``y0 + s d``, s in [0, length]:
        (hit (k,), s at the hit (k,))."""
        tol = 1e-7 + 1e-5 * length
        s = np.zeros(len(y0))
        psi = psi0.copy()
        hit = np.zeros(len(y0), bool)
        live = np.ones(len(y0), bool)
        for _ in range(self.max_trace):
            hit |= live & (psi <= tol)
            live &= ~hit & (s < length)
            if not live.any():
                break
            idx = np.flatnonzero(live)
            s[idx] = np.minimum(s[idx] + np.maximum(psi[idx], tol[idx]), length[idx])
            psi[idx] = col._local(y0[idx] + s[idx, None] * d[idx], False)[0] - barrier[idx]
        hit |= live & (psi <= tol)
        return hit, s

    def project(self, old: State, new: State, h: float) -> State:
        x, v = new.x.copy(), new.v.copy()
        ids = np.flatnonzero(self.free)
        for c, col in enumerate(self.colliders):
            y0 = col.to_local(old.x[ids], old.t)
            y1 = col.to_local(x[ids], new.t)
            phi0 = col._local(y0, False)[0]
            phi1 = col._local(y1, False)[0]
            # (a vertex left on the layer boundary by the last projection counts as outside)
            barrier = np.where(phi0 >= (1 - 1e-6) * self.thickness[c], self.thickness[c], 0.0)
            # a slow arrival (ending in the outer half of the layer) is left to the penalty,
            # which then also gives it friction; deeper ones are caught at the layer
            trigger = np.where(barrier > 0, 0.5 * barrier, 0.0)
            psi0, psi1 = phi0 - barrier, phi1 - barrier
            length = np.linalg.norm(y1 - y0, axis=1)
            # a segment that reaches ψ = 0 is at least ψ0 + ψ1 long (ψ is 1-Lipschitz)
            cand = (phi1 < trigger) | ((psi0 >= 0) & (length > psi0 + np.abs(psi1)))
            if not cand.any():
                continue
            k = np.flatnonzero(cand)
            a, b, bar = y0[k], y1[k], barrier[k]
            p0, dlen = psi0[k], length[k]
            deep_end = phi1[k] < trigger[k]
            dirn = (b - a) / np.where(dlen > 0, dlen, 1.0)[:, None]
            out = b.copy()
            inside0 = phi0[k] < -1e-9   # truly inside the collider (not round-off)
            hit, s = self._trace(col, a, dirn, dlen, bar, np.maximum(p0, 0.0))
            # entered: ended deep, or went through (the path dips below the barrier just past
            # the hit and ends on the far side, where the normal is reversed)
            probe = a + np.minimum(s + 1e-6 + 1e-3 * dlen, dlen)[:, None] * dirn
            dips = col._local(probe, False)[0] - bar < 0
            n_hit = col._local(a + s[:, None] * dirn, False)[1]
            far = np.einsum("ij,ij->i", col._local(b, False)[1], n_hit) < 0
            entered = ~inside0 & hit & (deep_end | (dips & far))
            if entered.any():
                e = np.flatnonzero(entered)
                ye = a[e] + s[e, None] * dirn[e]
                ne = col._local(ye, False)[1]
                rest = b[e] - ye
                slide = ye + rest - np.einsum("ij,ij->i", rest, ne)[:, None] * ne
                ps, ns, _ = col._local(slide, False)
                out[e] = slide - np.minimum(ps - bar[e], 0.0)[:, None] * ns
            deep = inside0 | (~entered & deep_end)
            if deep.any():
                dd = np.flatnonzero(deep)
                pd, nd, _ = col._local(b[dd], False)
                target = np.where(inside0[dd], 0.0, bar[dd])
                out[dd] = b[dd] - np.minimum(pd - target, 0.0)[:, None] * nd
            moved = entered | deep
            if not moved.any():
                continue
            vid = ids[k[moved]]
            x[vid] = col.to_world(out[moved], new.t)
            q = col.query(x[vid], new.t)
            rel = v[vid] - q.velocity
            vn = np.einsum("ij,ij->i", rel, q.normal)
            v[vid] -= np.minimum(vn, 0.0)[:, None] * q.normal
            self.n_projected += len(vid)
        return State(x, v, new.t)


# --------------------------------------------------------------------------- self-contact
class SelfContact(ForceTerm):
    """Vertex–vertex repulsion within the cloth.

    Pairs closer than ``thickness`` (found with ``cKDTree.query_pairs`` on the current
    positions each evaluation) and farther apart than ``exclude`` at rest (neighbours at rest
    are the cloth's own business, not contact) repel with ``f_i = k (d − r) r̂``, energy
    ``½ k (d − r)²``. The force is explicit (no Jacobian: the pair set changes every step and
    cannot be in a static pattern), so ``k h² / m`` should stay below about 1. ``project``
    adds a post-step inelastic impulse: pairs within the thickness that still approach lose
    their approach velocity (mass-weighted, momentum-conserving), so fast layers cannot cross
    in one step.

    Parameters
    ----------
    rest : (n, 3) rest positions, m.
    mass : (n,) kg.
    thickness : m.
    stiffness : N/m.
    exclude : m, rest distance under which pairs are ignored (default 2 · thickness, and
        at least 1.01 × the longest edge of ``edges`` when given).
    edges : (k, 2) optional mesh edges (for the default exclusion radius).
    free : (n,) bool, False for pinned vertices (they take no impulse).
    """

    name = "self_contact"

    def __init__(self, rest, mass, thickness, stiffness, exclude=None, edges=None, free=None):
        self.rest = np.asarray(rest, np.float64)
        self.r = float(thickness)
        self.k = float(stiffness)
        if self.r <= 0 or self.k <= 0:
            raise ValueError("self-contact thickness and stiffness must be positive")
        if exclude is None:
            exclude = 2.0 * self.r
            if edges is not None and len(edges):
                e = np.asarray(edges)
                longest = np.max(np.linalg.norm(self.rest[e[:, 0]] - self.rest[e[:, 1]], axis=1))
                exclude = max(exclude, 1.01 * longest)
        self.exclude = float(exclude)
        n = len(self.rest)
        self.inv_mass = np.where(np.ones(n, bool) if free is None else free,
                                 1.0 / np.asarray(mass, np.float64), 0.0)
        self._cache_x = None
        self._cache = None

    def pairs(self, x):
        """(p, 2) vertex pairs in contact at positions x, their offsets and distances."""
        if self._cache_x is not None and np.array_equal(self._cache_x, x):
            return self._cache
        pr = cKDTree(x).query_pairs(self.r, output_type="ndarray")
        if len(pr):
            far = np.linalg.norm(self.rest[pr[:, 0]] - self.rest[pr[:, 1]], axis=1) > self.exclude
            pr = pr[far]
        d = x[pr[:, 0]] - x[pr[:, 1]]
        dist = np.linalg.norm(d, axis=1)
        self._cache_x, self._cache = x.copy(), (pr, d, dist)
        return self._cache

    def forces(self, x, v, t=0.0):
        pr, d, dist = self.pairs(x)
        f = np.zeros_like(x)
        if not len(pr):
            return f
        u = d / np.maximum(dist, 1e-12)[:, None]
        fp = (self.k * (self.r - dist))[:, None] * u
        np.add.at(f, pr[:, 0], fp)
        np.add.at(f, pr[:, 1], -fp)
        return f

    def energy(self, x, t=0.0):
        _, _, dist = self.pairs(x)
        return 0.5 * self.k * float(np.sum((self.r - dist) ** 2))

    def project(self, old: State, new: State, h: float) -> State:
        pr, d, dist = self.pairs(new.x)
        if not len(pr):
            return new
        v = new.v.copy()
        i, j = pr[:, 0], pr[:, 1]
        u = d / np.maximum(dist, 1e-12)[:, None]
        wi, wj = self.inv_mass[i], self.inv_mass[j]
        w = wi + wj
        ok = w > 0
        approach = np.einsum("ij,ij->i", v[i] - v[j], u)
        jn = np.where(ok & (approach < 0), approach / np.where(ok, w, 1.0), 0.0)
        np.add.at(v, i, -(wi * jn)[:, None] * u)
        np.add.at(v, j, (wj * jn)[:, None] * u)
        return State(new.x, v, new.t)
