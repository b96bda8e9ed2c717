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

Self-contact (``SelfContact``) is point–triangle and edge–edge contact within the cloth
(Bridson et al. 2002 again), on the spatial hash of ``solvers.proximity``: an explicit penalty
inside the thickness (no Jacobian: the pairs change every step and could not live in a static
pattern), then after the step a velocity filter with friction on the pairs that were within
the thickness, continuous checks of every vertex–triangle and edge–edge path, and rigid impact
zones where those do not settle, so that no edge passes through a triangle during the step.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from . import proximity as prox
from .colliders import closest_points_on_triangles
from .forces import BlockPattern, ForceTerm, check_state_keys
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
    ``−μ|f_n|/|u| (I − n nᵀ − t tᵀ)`` (kinetic, ``t = u/|u|``), symmetric negative
    semi-definite; with ``stop_damping`` given, a kinetic pair whose friction would stop its
    vertex within the step (``μ|f_n| ≥ s |u|``, ``s = m/h``) gets the secant ``−μ|f_n|/|u|
    (I − n nᵀ)`` instead (the lagged friction of IPC): the derivative has no part along t, so
    a linearized step applied the whole kinetic force for the whole step and sent such a
    vertex back (43 m/s backwards for one sliding at 1 m/s, measured); with the secant the
    step can at most stop it, while sliding pairs keep the exact derivative.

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
    stop_damping : s in N·s/m, scalar or (n,), ``m_i / h`` of the step: see ``jacobian_v``
        (default None: the derivative everywhere).
    normal_damping : c in N·s/m, scalar or (n,): a dashpot ``−c (v − v_c)·n n`` on the
        normal motion of every vertex in the layer (Rayleigh potential ``½ c ((v − v_c)·n)²``,
        Jacobian ``−c n nᵀ``); default 0. Explicit integrators need it: without it the
        penalty is a lossless spring and a sheet dropped 5 cm onto a floor bounced back to
        5.4 cm (backward Euler's own damping stops it).
    """

    name = "contact"

    def __init__(self, colliders, thickness, friction, stiffness, n, friction_damping=None,
                 active=None, normal_damping=None, stop_damping=None):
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
        self.stop = None if stop_damping is None else \
            np.broadcast_to(np.asarray(stop_damping, np.float64), (n,)).copy()
        c = 0.0 if normal_damping is None else normal_damping
        self.c = np.broadcast_to(np.asarray(c, np.float64), (n,)).copy()
        if np.any(self.c < 0):
            raise ValueError("contact normal damping must be non-negative")
        self._friction_on = bool(np.any(self.friction > 0) and np.any(self.eta > 0))
        self._damped = bool(np.any(self.c > 0))
        self.pattern_v = self.pattern_x if self._friction_on or self._damped else None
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
            if self._damped:
                vn = np.einsum("ij,ij->i", v[i] - q.velocity, q.normal)
                np.add.at(f, i, -(self.c[i] * vn)[:, None] * q.normal)
            if self._friction_on and self.friction[c] > 0:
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
            if self._damped:
                vn = np.einsum("ij,ij->i", v[i] - q.velocity, q.normal)
                total += float(np.sum(0.5 * self.c[i] * vn**2))
            if not self._friction_on or self.friction[c] == 0:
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
            n = q.normal
            if self._damped:
                np.add.at(J, i, -self.c[i, None, None] * (n[:, :, None] * n[:, None, :]))
            if not self._friction_on or self.friction[c] == 0:
                continue
            P = _EYE - n[:, :, None] * n[:, None, :]
            u, speed, cap, static = self._friction(c, i, q, v)
            tdir = u / np.where(speed > 0, speed, 1.0)[:, None]
            kin = cap / np.where(speed > 0, speed, 1.0)
            # the part along the sliding direction: 0 (the derivative), or the secant's where
            # the friction would stop the vertex within the step
            along = np.ones(len(i)) if self.stop is None else \
                (cap < self.stop[i] * speed).astype(np.float64)
            tt = tdir[:, :, None] * tdir[:, None, :]
            blocks = np.where(static[:, None, None], -self.eta[i, None, None] * P,
                              -kin[:, None, None] * (P - along[:, None, None] * tt))
            np.add.at(J, i, blocks)
        return J


def _shorten(t: np.ndarray, by: np.ndarray) -> np.ndarray:
    """Vectors ``t`` (k, 3) each shortened by ``by`` (k,), at most to zero (Coulomb friction
    on a tangential motion or velocity)."""
    length = np.linalg.norm(t, axis=1)
    keep = np.maximum(length - by, 0.0) / np.where(length > 0, length, 1.0)
    return t * keep[:, None]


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

    Coulomb friction ``μ`` (per collider) acts on what the check corrects, as the penalty's
    acts on what it holds: the tangential motion kept after the entry (or beside a push) is
    shortened by up to ``μ`` times the normal motion removed, and the relative tangential
    velocity by up to ``μ`` times the normal velocity removed, never past zero (a vertex
    caught every step, as one is whose fall in a step ``g h²`` exceeds half the layer, else
    slid frictionless; on a slope steeper than ``atan μ`` it now slides at ``g (sin θ − μ
    cos θ)``, and stays on a gentler one).

    Work counter: ``n_projected`` (vertex corrections in all).
    """

    def __init__(self, colliders, free: np.ndarray, thickness=0.0, max_trace: int = 48,
                 friction=0.0):
        self.colliders = tuple(colliders)
        self.thickness = _per_collider(thickness, len(self.colliders), "thickness")
        self.friction = _per_collider(friction, len(self.colliders), "friction")
        self.free = np.asarray(free, bool)
        self.max_trace = int(max_trace)
        self.n_projected = 0

    def counters(self) -> dict[str, int]:
        return {"n_projected": int(self.n_projected)}

    def get_state(self) -> dict[str, np.ndarray]:
        """The work counter, for a checkpoint (a resumed bake reports the whole bake's)."""
        return {"n_projected": np.int64(self.n_projected)}

    def set_state(self, saved) -> None:
        check_state_keys(self, saved)
        self.n_projected = int(saved["n_projected"])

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
            if getattr(col, "deforming", False):
                self._project_deforming(c, col, old, x, v, new.t, ids)
                continue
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
            # a segment that reaches ψ = 0 is at least ψ0 + ψ1 long (ψ is 1-Lipschitz); a
            # vertex the barrier's tolerance put just below the layer's boundary (ψ0 < 0 by
            # up to 1e-6 d) is checked too: it went straight through a ball
            near = psi0 >= -1e-6 * self.thickness[c] - 1e-12
            cand = (phi1 < trigger) | (near & (length > np.maximum(psi0, 0.0) + np.abs(psi1)))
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
                rn = np.einsum("ij,ij->i", rest, ne)
                tangent = _shorten(rest - rn[:, None] * ne, self.friction[c] * np.abs(rn))
                slide = ye + tangent
                ps, ns, _ = col._local(slide, False)
                out[e] = slide - np.minimum(ps - bar[e], 0.0)[:, None] * ns
            deep = inside0 | (~entered & deep_end)
            if deep.any():
                dd = np.flatnonzero(deep)
                pd, nd, _ = col._local(b[dd], False)
                target = np.where(inside0[dd], 0.0, bar[dd])
                push = np.maximum(target - pd, 0.0)
                step = b[dd] - a[dd]
                tangent = step - np.einsum("ij,ij->i", step, nd)[:, None] * nd
                kept = _shorten(tangent, self.friction[c] * push)
                out[dd] = b[dd] + (kept - tangent) + push[:, None] * nd
            moved = entered | deep
            if not moved.any():
                continue
            vid = ids[k[moved]]
            x[vid] = col.to_world(out[moved], new.t)
            q = col.query(x[vid], new.t)
            rel = v[vid] - q.velocity
            vn = np.einsum("ij,ij->i", rel, q.normal)
            u = rel - vn[:, None] * q.normal
            removed = np.maximum(-vn, 0.0)
            v[vid] -= np.minimum(vn, 0.0)[:, None] * q.normal
            v[vid] += _shorten(u, self.friction[c] * removed) - u
            self.n_projected += len(vid)
        return State(x, v, new.t)

    def _project_deforming(self, c, col, old: State, x, v, t1: float, ids) -> None:
        """The continuous check against a deforming mesh (``x``, ``v`` changed in place).

        A vertex whose straight path touches a moving triangle (point–triangle continuous
        check, ``solvers.proximity.point_triangle_hits``), having started outside the body,
        is caught there: it goes to the same barycentric point of that triangle at the end
        of the step, ``b`` out along its normal (the layer ``d`` for a vertex that started
        outside the layer, else where it started within it), plus what it still moved along
        the surface after the hit, relative to the surface, shortened by ``μ`` times what it
        moved into it (Coulomb, as for rigid colliders: μ = 0 slides freely, a large μ
        carries it with the surface). Any other vertex that ends inside the barrier is pushed
        out along the normal of the closest point (one that started inside the body to the
        surface), its step's tangential motion relative to the surface shortened by ``μ``
        times the push. Inward relative velocity is then removed, and the tangential
        relative velocity shortened by ``μ`` times what was removed."""
        d, mu = self.thickness[c], self.friction[c]
        y0, y1 = old.x[ids], x[ids]
        phi0 = col.signed_distance(y0, old.t)
        barrier = np.where(phi0 >= (1 - 1e-6) * d, d, 0.0)
        out = y1.copy()
        moved = np.zeros(len(ids), bool)
        P0 = np.asarray(col.points(old.t), np.float64)
        P1 = np.asarray(col.points(t1), np.float64)
        vi, tri, s = prox.point_triangle_hits(y0, y1, P0, P1, col.triangles, 1e-7 + 1e-3 * d)
        outside = phi0[vi] > 0
        vi, tri, s = vi[outside], tri[outside], s[outside]
        if len(vi):
            corners = col.triangles[tri]
            q = y0[vi] + s[:, None] * (y1[vi] - y0[vi])
            at_s = [P0[corners[:, k]] + s[:, None] * (P1[corners[:, k]] - P0[corners[:, k]])
                    for k in range(3)]
            _, w = closest_points_on_triangles(q, *at_s)
            a, b, cc = (P1[corners[:, k]] for k in range(3))
            nrm = np.cross(b - a, cc - a)
            nrm /= np.linalg.norm(nrm, axis=1)[:, None]
            lift = np.where(barrier[vi] > 0, d, np.clip(phi0[vi], 0.0, d))
            carried = w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * cc
            # the vertex relative to the surface point it hit moves by dr over the step,
            # through that point at s; inside the layer (from s_e: where φ, taken linear along
            # the path, reaches the barrier; 0 for a vertex that started inside the layer) its
            # tangential motion is friction's to shorten, by μ times its motion into the body
            p_start = w[:, :1] * P0[corners[:, 0]] + w[:, 1:2] * P0[corners[:, 1]] \
                + w[:, 2:] * P0[corners[:, 2]]
            dr = (y1[vi] - y0[vi]) - (carried - p_start)
            drn = np.einsum("ij,ij->i", dr, nrm)
            drt = dr - drn[:, None] * nrm
            b_i = barrier[vi]
            s_e = np.where(b_i > 0, np.maximum(s * (1.0 - b_i / phi0[vi]), 0.0), 0.0)
            slide = (s_e - s)[:, None] * drt + _shorten(
                (1.0 - s_e)[:, None] * drt, mu * (1.0 - s_e) * np.abs(drn))
            out[vi] = carried + lift[:, None] * nrm + slide
            moved[vi] = True
        phi1, n1, tri1, w1 = col.closest(out, t1)
        trigger = np.where(barrier > 0, 0.5 * barrier, 0.0)
        target = np.where(phi0 < -1e-9, 0.0, barrier)
        if len(vi):   # a slide that left the surface's tangent plane goes back to its layer
            lift_to = np.full(len(ids), -np.inf)
            lift_to[vi] = np.where(barrier[vi] > 0, d, np.clip(phi0[vi], 0.0, d))
            low = moved & (phi1 < lift_to - 1e-9)
            out[low] += ((lift_to - phi1)[low])[:, None] * n1[low]
        deep = ~moved & (phi1 < trigger)
        if deep.any():
            push = (target - phi1)[deep]
            nd = n1[deep]
            corners = col.triangles[tri1[deep]]
            surface = np.einsum("kj,kjd->kd", w1[deep], P1[corners] - P0[corners])
            step = (y1[deep] - y0[deep]) - surface
            tangent = step - np.einsum("ij,ij->i", step, nd)[:, None] * nd
            out[deep] += (_shorten(tangent, mu * push) - tangent) + push[:, None] * nd
            moved |= deep
        if not moved.any():
            return
        vid = ids[moved]
        x[vid] = out[moved]
        q = col.query(x[vid], t1)
        rel = v[vid] - q.velocity
        vn = np.einsum("ij,ij->i", rel, q.normal)
        u = rel - vn[:, None] * q.normal
        v[vid] -= np.minimum(vn, 0.0)[:, None] * q.normal
        v[vid] += _shorten(u, mu * np.maximum(-vn, 0.0)) - u
        self.n_projected += len(vid)


# --------------------------------------------------------------------------- self-contact
class SelfContact(ForceTerm):
    """Cloth against itself: point–triangle and edge–edge contact with a thickness.

    Pairs are a vertex and a triangle, or two edges, that are not within ``rings`` edges of
    each other on the rest mesh (their own neighbourhood is the cloth's business, however
    close it comes; a distance would also exclude layers that start close). Inside the
    thickness ``d`` a pair with closest points offset by ``r = Σ α_k x_k`` (α: 1 and minus the
    barycentric weights of the triangle, or the two edges' interpolation weights), both
    closest points interior to their primitives (``solvers.proximity._proximity``: each
    contact counted once), repels with energy ``½ k (d − |r|)²`` and forces
    ``f_k = k (d − |r|) α_k r/|r|``: explicit (no Jacobian), so ``k h² / m`` should stay
    below about 1.

    ``project`` then works on the step's displacements ``Δx = x' − x`` (Bridson, Fedkiw,
    Anderson 2002):

    1. the pairs within ``d`` at the start lose their approach and are eased back towards the
       thickness (a tenth of the overlap per step), with Coulomb friction ``μ`` on their
       relative tangential displacement;
    2. continuous checks: every vertex–triangle and edge–edge pair that shares no vertex
       (ring neighbours included: this is what keeps a tight fold from passing through itself)
       and comes within ``delta = d / 20`` of touching along the straight path gets an
       inelastic impulse that ends it ``d / 10`` apart, Gauss–Seidel, up to ``max_passes``
       passes;
    3. pairs still colliding merge their vertices into impact zones that move rigidly (their
       mass-weighted translation and rotation; a zone holding a pinned vertex follows the
       pins' mean displacement), repeatedly until the step is free of collisions; a zone that
       does not settle in ``max_zone_rounds`` stays where it was at the start of the step.

    Velocities change by ``(Δx_new − Δx)/h``. Masses weight every correction (pinned vertices
    have none to give), so momentum is conserved. Work counters: ``n_impulses`` (continuous
    impulses), ``n_zone_rounds``, ``n_frozen`` (zones left at the start of their step).

    Parameters
    ----------
    rest : (n, 3) rest positions, m.
    triangles : (m, 3) the cloth's triangles.
    mass : (n,) kg.
    thickness : d in m.
    stiffness : k in N/m.
    friction : μ, dimensionless.
    rings : rest-mesh rings excluded from the penalty and the velocity filter.
    free : (n,) bool, False for pinned vertices.
    """

    name = "self_contact"

    def __init__(self, rest, triangles, mass, thickness, stiffness, friction=0.0, rings=2,
                 free=None, max_passes: int = 8, max_zone_rounds: int = 40):
        self.rest = np.asarray(rest, np.float64)
        self.tris = np.ascontiguousarray(triangles, np.int64)
        self.d = float(thickness)
        self.k = float(stiffness)
        self.mu = float(friction)
        if self.d <= 0 or self.k <= 0 or self.mu < 0:
            raise ValueError("self-contact thickness and stiffness must be positive, friction "
                             "non-negative")
        n = len(self.rest)
        self.edges = prox.mesh_edges(self.tris)
        length = np.linalg.norm(self.rest[self.edges[:, 0]] - self.rest[self.edges[:, 1]], axis=1)
        cell = max(float(np.mean(length)) if len(length) else 0.0, 2.0 * self.d)
        self.finder = prox.ContactPairs(self.tris, n, prox.ring_neighbourhood(self.tris, n,
                                                                              int(rings)), cell)
        self.edges = self.finder.edges
        self.mass = np.asarray(mass, np.float64)
        self.w = np.where(np.ones(n, bool) if free is None else np.asarray(free, bool),
                          1.0 / self.mass, 0.0)
        self.delta = 0.05 * self.d
        self.sep = 0.1 * self.d
        # candidate pairs are found with this much room, so they serve a few corrections and
        # the next step's proximity without a new search
        self.margin = 0.5 * self.d
        self._reuse = None
        self.max_passes = int(max_passes)
        self.max_zone_rounds = int(max_zone_rounds)
        self.n_impulses = self.n_zone_rounds = self.n_frozen = 0
        self._cache_x = None
        self._cache = None

    # ---- proximity
    _COUNTERS = ("n_impulses", "n_zone_rounds", "n_frozen")

    def counters(self) -> dict[str, int]:
        return {k: int(getattr(self, k)) for k in self._COUNTERS}

    def get_state(self) -> dict[str, np.ndarray]:
        """The work counters, for a checkpoint (a resumed bake reports the whole bake's)."""
        return {k: np.int64(getattr(self, k)) for k in self._COUNTERS}

    def set_state(self, saved) -> None:
        check_state_keys(self, saved)
        for k in self._COUNTERS:
            setattr(self, k, int(saved[k]))

    def pairs(self, x):
        """The pairs within the thickness at positions x (n, 3), outside the rest-mesh rings:
        vertex ids (k, 4), weights α (k, 4), unit normals r/|r| (k, 3), distances |r| (k,) m."""
        if self._cache_x is not None and np.array_equal(self._cache_x, x):
            return self._cache
        x = np.ascontiguousarray(x, np.float64)
        ref = self._reuse
        if ref is not None and np.max(np.abs(x - ref[0]), initial=0.0) <= self.margin:
            cand = ref[1]        # the last step's swept pairs still hold every close pair
        else:
            cand = self.finder.find(x, self.d)
        m = len(cand.vf) + len(cand.ee)
        ids, alpha = np.zeros((m, 4), np.int64), np.zeros((m, 4))
        normal, dist = np.zeros((m, 3)), np.zeros(m)
        none = np.zeros((0, 2), np.int64)
        k_vf = prox._proximity(x, cand.vf, none, self.tris, self.edges, self.d, ids, alpha,
                               normal, dist)
        k = k_vf + prox._proximity(x, none, cand.ee, self.tris, self.edges, self.d, ids[k_vf:],
                                   alpha[k_vf:], normal[k_vf:], dist[k_vf:])
        far = ~self.finder.near(ids[:k], k_vf)
        # a fixed order (vertex–triangle pairs first, then by vertex ids), whatever search found
        # the pairs: the forces' sums and the Gauss–Seidel filter do not depend on the history
        # of the candidate cache (a resumed bake matches an uninterrupted one)
        kind = np.r_[np.zeros(k_vf, np.int64), np.ones(k - k_vf, np.int64)]
        keep = np.flatnonzero(far)
        i = ids[keep]
        keep = keep[np.lexsort((i[:, 3], i[:, 2], i[:, 1], i[:, 0], kind[keep]))]
        self._cache_x = x.copy()
        self._cache = (ids[keep], alpha[keep], normal[keep], dist[keep])
        return self._cache

    def forces(self, x, v, t=0.0):
        ids, alpha, normal, dist = self.pairs(x)
        f = np.zeros_like(x)
        if len(ids):
            mag = self.k * (self.d - dist)
            np.add.at(f, ids.ravel(), ((mag[:, None] * alpha)[:, :, None]
                                       * normal[:, None, :]).reshape(-1, 3))
        return f

    def energy(self, x, t=0.0):
        dist = self.pairs(x)[3]
        return 0.5 * self.k * float(np.sum((self.d - dist) ** 2))

    # ---- the post-step correction
    def _check(self, x0, dx, cand, apply):
        hits = np.zeros(len(cand.vf) + len(cand.ee), np.bool_)
        count = prox._ccd_pass(x0, dx, self.w, cand.vf, cand.ee, self.tris, self.edges,
                               self.delta, self.sep, apply, hits)
        return count, hits

    def _hit_vertices(self, cand, hits):
        """The four vertices (k, 4) of each colliding pair."""
        nvf = len(cand.vf)
        vf, ee = cand.vf[hits[:nvf]], cand.ee[hits[nvf:]]
        return np.concatenate([np.column_stack([vf[:, 0], self.tris[vf[:, 1]]]),
                               np.column_stack([self.edges[ee[:, 0]], self.edges[ee[:, 1]]])])

    def _rigid(self, x0, dx, members):
        """Displacements of a zone moved as one rigid body (or with its pins)."""
        w = self.w[members]
        if np.any(w == 0):
            return np.broadcast_to(dx[members][w == 0].mean(axis=0), (len(members), 3))
        m = self.mass[members]
        M = m.sum()
        c0 = (m[:, None] * x0[members]).sum(axis=0) / M
        r = x0[members] - c0
        move = (m[:, None] * dx[members]).sum(axis=0) / M
        L = np.sum(m[:, None] * np.cross(r, dx[members]), axis=0)
        inertia = np.sum(m[:, None, None] * (np.einsum("ij,ij->i", r, r)[:, None, None] * _EYE
                                             - r[:, :, None] * r[:, None, :]), axis=0)
        omega = np.linalg.lstsq(inertia, L, rcond=1e-12)[0]
        R = Rotation.from_rotvec(omega).as_matrix()
        return c0 + move + r @ R.T - x0[members]

    def _impact_zones(self, x0, dx, cand, hits):
        n = len(x0)
        parent = np.arange(n)

        def root(i):
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        start = dx.copy()
        for _ in range(self.max_zone_rounds):
            for quad in self._hit_vertices(cand, hits):
                r0 = root(quad[0])
                for j in quad[1:]:
                    rj = root(j)
                    if rj != r0:
                        parent[max(rj, r0)] = min(rj, r0)
                        r0 = min(rj, r0)
            roots = np.array([root(i) for i in range(n)])
            zoned = np.flatnonzero(np.bincount(roots, minlength=n)[roots] > 1)
            for z in np.unique(roots[zoned]):
                members = zoned[roots[zoned] == z]
                dx[members] = self._rigid(x0, start, members)
            self.n_zone_rounds += 1
            cand = self._swept(x0, dx)
            count, hits = self._check(x0, dx, cand, False)
            if count == 0:
                return dx
        # a last resort: the zones stay where they were at the start of the step (pinned
        # vertices keep their prescribed motion)
        zoned = zoned[self.w[zoned] > 0]
        dx[zoned] = 0.0
        self.n_frozen += len(np.unique(roots[zoned]))
        return dx

    def _swept(self, x0, dx):
        """Candidate pairs for the step from x0 by dx, valid while no displacement changes by
        more than ``margin``; kept for the next step's proximity (``pairs``)."""
        cand = self.finder.find(x0, self.d + 2 * self.margin, x0 + dx)
        self._reuse = (x0 + dx, cand)
        return cand

    def project(self, old: State, new: State, h: float) -> State:
        x0 = np.ascontiguousarray(old.x, np.float64)
        dx0 = new.x - x0
        dx = dx0.copy()
        ids, alpha, normal, dist = self.pairs(x0)
        prox._proximity_filter(dx, self.w, ids, alpha, normal, dist, len(ids), self.d, 0.1,
                               self.mu, h * h * self.k)
        cand = self._swept(x0, dx)
        built = dx.copy()
        for it in range(self.max_passes + 1):
            if np.max(np.abs(dx - built), initial=0.0) > self.margin:
                cand = self._swept(x0, dx)
                built = dx.copy()
            count, hits = self._check(x0, dx, cand, it < self.max_passes)
            if count == 0:
                break
            if it < self.max_passes:
                self.n_impulses += count
        else:
            dx = self._impact_zones(x0, dx, cand, hits)
        if np.max(np.abs(dx - built), initial=0.0) > self.margin:
            self._reuse = None
        change = dx - dx0
        return State(new.x + change, new.v + change / h, new.t)
