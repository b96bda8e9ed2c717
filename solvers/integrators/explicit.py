"""Explicit integrators: forward and symplectic Euler, velocity Verlet, leapfrog, classical
RK4."""

from __future__ import annotations

import numpy as np

from solvers import kernels
from solvers.fem import HingeBending
from solvers.forces import AirDrag, Gravity, SpringSet, Wind
from solvers.model import State

from .base import Integrator


class ExplicitEuler(Integrator):
    """Forward Euler: ``x' = x + h v``, ``v' = v + h a(x, v, t)``."""

    name, order = "explicit_euler", 1

    def _step_impl(self, s, h):
        a = self._acc(s.x, s.v, s.t)
        return State(s.x + h * s.v, s.v + h * a, s.t + h)


class SymplecticEuler(Integrator):
    """Semi-implicit (symplectic) Euler: ``v' = v + h a(x, v, t)``, ``x' = x + h v'``."""

    name, order = "symplectic_euler", 1
    stability_extent = 2.0

    def _step_impl(self, s, h):
        v = s.v + h * self._acc(s.x, s.v, s.t)
        return State(s.x + h * v, v, s.t + h)


def spring_arrays(model):
    """Every spring set of ``model`` in one list, the sets in model order: ``(ei, ej, l0, ks,
    kd)``, contiguous (empty without springs)."""
    springs = model.springs
    edges = np.concatenate([s.edges for s in springs]) if springs \
        else np.zeros((0, 2), np.int64)
    ei, ej = (np.ascontiguousarray(edges[:, c]) for c in (0, 1))
    l0, ks, kd = (np.ascontiguousarray(np.concatenate([getattr(s, a) for s in springs]))
                  if springs else np.zeros(0) for a in ("l0", "ks", "kd"))
    return ei, ej, l0, ks, kd


def constant_accelerations(model):
    """The compiled paths' explicit terms: gravity's acceleration ``base`` (n, 3) and air
    drag's ``drag`` (n,) such that ``a = base - drag v``, both zero at the pins."""
    base = np.zeros((model.n, 3))
    drag = np.zeros(model.n)
    for term in model.terms:
        if isinstance(term, Gravity):
            base += term.g
        elif isinstance(term, AirDrag):
            drag += term.c * (1.0 / model.mass)   # c · m⁻¹, as the kernels take it
    base[~model.free] = 0.0
    drag[~model.free] = 0.0
    return base, drag


MAX_FAMILIES = 32   # a structured grid's springs: 6 (structural, shear, bend; 2 each)


def offset_families(ei, ej, l0, ks, kd, n):
    """The springs ``(ei, ej, l0, ks, kd)`` on ``n`` vertices grouped by index offset: each
    spring is taken from its lower vertex ``a`` to ``a + o``; family ``q`` holds one spring
    per ``a`` at offset ``off[q]`` (a second spring on the same pair goes to a second family
    of that offset). Returns ``(off, kl, ks, kd)``, the last three (F, n) with ``k_s l0``,
    ``k_s``, ``k_d`` at the lower vertices and zero elsewhere, or None where the families
    would hold more than twice as many slots as there are springs, or exceed
    ``MAX_FAMILIES``."""
    m = len(ei)
    if m == 0:
        return None
    lo = np.minimum(ei, ej).astype(np.int64)
    o = np.abs(ej.astype(np.int64) - ei)
    order = np.lexsort((lo, o))
    lo, o = lo[order], o[order]
    same = np.r_[False, (o[1:] == o[:-1]) & (lo[1:] == lo[:-1])]
    run_start = np.maximum.accumulate(np.where(same, 0, np.arange(m)))
    layer = np.arange(m) - run_start          # 0 for the first spring on a pair, 1, …
    keys, family = np.unique(np.stack([o, layer], 1), axis=0, return_inverse=True)
    count = len(keys)
    if count > MAX_FAMILIES or count * n > 2 * m:
        return None
    family = family.ravel()
    kl_f, ks_f, kd_f = (np.zeros((count, n)) for _ in range(3))
    ks_f[family, lo] = ks[order]
    kl_f[family, lo] = (ks * l0)[order]
    kd_f[family, lo] = kd[order]
    return np.ascontiguousarray(keys[:, 0]), kl_f, ks_f, kd_f


class _SpringGather:
    """The arrays of the compiled velocity-Verlet path (``kernels.verlet_steps``): the springs
    of every spring set (``ei``, ``ej``, rest length, stiffness, damping), a vertex → neighbour
    and spring adjacency (each spring once from each end), gravity and air drag per vertex,
    the free mask.

    ``of(model)`` gives None for a model the path does not cover: terms other than spring
    sets, gravity and air drag, post-step projections, moving pins, or no numba;
    ``of(model, elements=True)`` (the leapfrog kernel) also takes elastic discrete-shell
    hinges (``HingeBending`` without plasticity: ``hinges`` (h, 4), ``hk``, ``hrest``,
    ``hbeta`` per hinge) and one ``Wind`` term (``tris`` (m, 3), its coefficient ``wind_c``,
    the term ``wind``); ``hpos`` (h, 4) and ``tpos`` (m, 3) give each element corner's
    row in the vertex-ordered list of corners and ``hptr`` each vertex's first row.
    """

    def __init__(self, model):
        n = model.n
        bends = [t for t in model.terms if type(t) is HingeBending]
        self.hinges = np.ascontiguousarray(
            np.concatenate([t.hinges for t in bends]) if bends else np.zeros((0, 4), np.int64))
        self.hk, self.hrest, self.hbeta = (
            np.ascontiguousarray(np.concatenate(parts) if bends else np.zeros(0))
            for parts in ([t.k for t in bends], [t.rest_angle for t in bends],
                          [np.full(len(t.hinges), t.beta) for t in bends]))
        winds = [t for t in model.terms if type(t) is Wind]
        self.tris = np.ascontiguousarray(winds[0].tris if winds else np.zeros((0, 3), np.int64))
        self.wind_c = winds[0].c if winds else 0.0
        self.wind = winds[0] if winds else None
        corner = np.concatenate([self.hinges.ravel(), self.tris.ravel()])
        order = np.argsort(corner, kind="stable")      # element corners by vertex
        pos = np.empty(len(corner), np.int64)
        pos[order] = np.arange(len(corner))
        self.hpos = np.ascontiguousarray(pos[:self.hinges.size].reshape(-1, 4))
        self.tpos = np.ascontiguousarray(pos[self.hinges.size:].reshape(-1, 3))
        self.hptr = np.concatenate([[0], np.cumsum(np.bincount(corner, minlength=n))])
        self.elements = bool(len(corner))
        self.ei, self.ej, self.l0, self.ks, self.kd = spring_arrays(model)
        edges = np.stack([self.ei, self.ej], axis=1)
        ends = np.concatenate([edges, edges[:, ::-1]])
        spring = np.tile(np.arange(len(edges)), 2)
        order = np.lexsort((ends[:, 1], ends[:, 0]))   # by vertex, then neighbour
        self.ptr = np.concatenate([[0], np.cumsum(np.bincount(ends[:, 0], minlength=n))])
        self.nbr = np.ascontiguousarray(ends[order, 1])
        self.spr = np.ascontiguousarray(spring[order])
        self.with_d = bool(np.any(self.kd > 0))
        self.inv_m = 1.0 / model.mass
        self.free = np.ascontiguousarray(model.free)
        self.base, self.drag = constant_accelerations(model)
        self._coef = np.empty(len(edges))
        self._inv_l = np.empty(len(edges))
        self._slots = None
        self._families = None

    def slots(self):
        """The leapfrog kernel's per-vertex spring slots ``(nb, kl, ks, kd)``, each (n, K) with
        K the largest vertex degree: neighbour, ``k_s l0``, ``k_s``, ``k_d`` of each spring at
        the vertex, in the adjacency's order; the padding slots point at the vertex itself
        with zero stiffness. Built on first use."""
        if self._slots is None:
            n = len(self.inv_m)
            degree = np.diff(self.ptr)
            width = max(int(degree.max(initial=0)), 1)
            row = np.repeat(np.arange(n), degree)
            col = np.arange(len(self.nbr)) - np.repeat(self.ptr[:-1], degree)
            nb = np.repeat(np.arange(n, dtype=np.int32)[:, None], width, axis=1)
            nb[row, col] = self.nbr
            kl, ks, kd = (np.zeros((n, width)) for _ in range(3))
            ks[row, col] = self.ks[self.spr]
            kl[row, col] = self.ks[self.spr] * self.l0[self.spr]
            kd[row, col] = self.kd[self.spr]
            self._slots = (nb, kl, ks, kd)
        return self._slots

    def families(self):
        """The offset-family layout of the springs (``kernels.leapfrog_family_steps``):
        ``(off, kl, ks, kd)`` with family ``q`` the springs from vertex ``i`` to ``i +
        off[q]``, (F, n) arrays zero where there is none; None where the springs do not fall
        into few families (more than twice as many family slots as springs, or over
        ``MAX_FAMILIES``), as on a mesh that is not a structured grid, or with hinges or wind
        (the family kernel has neither). Built on first use."""
        if self._families is None:
            self._families = () if self.elements else (
                offset_families(self.ei, self.ej, self.l0, self.ks, self.kd,
                                len(self.inv_m)) or ())
        return self._families or None

    @classmethod
    def of(cls, model, elements=False):
        covered = (SpringSet, Gravity, AirDrag) + ((HingeBending, Wind) if elements else ())
        if (not kernels.HAVE_NUMBA or model.projections or model.pins.moving
                or not all(type(t) in covered for t in model.terms)
                or any(t.plastic for t in model.terms if type(t) is HingeBending)
                or sum(type(t) is Wind for t in model.terms) > 1):
            return None
        return cls(model)

    def element_arrays(self, t0, h, steps):
        """The leapfrog kernel's hinge and wind arguments, ``hinges`` to ``HF`` (scratch),
        with the wind velocity at the end of each of ``steps`` steps of ``h`` from ``t0``."""
        W = np.zeros((0, 3))
        if self.wind is not None:
            times = t0 + h * np.arange(1, steps + 1)
            many = self.wind.velocities
            W = np.ascontiguousarray(
                many(times) if many is not None else [self.wind.velocity(t) for t in times],
                np.float64).reshape(-1, 3)
        return (self.hinges, self.hk, self.hrest, self.hbeta, self.hpos, self.tris,
                self.wind_c, self.tpos, W, self.hptr,
                np.zeros((6, self.hinges.size + self.tris.size)))

    def arrays(self):
        """The kernels' model arguments, from ``ei`` to ``free``."""
        return (self.ei, self.ej, self.l0, self.ks, self.kd, self.with_d, self._coef,
                self._inv_l, self.ptr, self.nbr, self.spr, self.inv_m, self.base, self.drag,
                self.free)

    def acceleration(self, x, v):
        out = np.empty_like(x)
        kernels.spring_accelerations(x, v, *self.arrays(), out)
        return out


def _close_advance(integ: Integrator, new: State, h: float, n: int, est) -> State:
    """The common end of a compiled ``advance`` of ``n`` steps: pins set at the end time,
    the work counters (one force evaluation a step), the last step's and the frame's error
    estimates from the per-step ``est``, and the monitor's check."""
    integ.model.pins.apply(new.x, new.v, new.t)
    integ.n_steps += n
    integ.n_force_evals += n
    integ.error_estimate = float(est[-1])
    integ.frame_error = float(est.sum())
    if integ.monitor is not None:
        integ.monitor.check(new, integ.n_steps - 1, h, integ)
    return new


class Verlet(Integrator):
    """Velocity Verlet: ``v½ = v + ½h a``, ``x' = x + h v½``, ``a' = a(x', v + h a)``,
    ``v' = v½ + ½h a'``. Velocity-dependent forces are taken at the predicted velocity
    ``v + h a`` (error O(h²), so the step stays second order); without damping this is
    exactly the symplectic, time-reversible velocity Verlet.

    ``error_estimate`` after a step: the local error of its positions, ``h²/6 · rms|a' - a|``
    in m (the leading term ``h³ x⁽³⁾/6``, RMS over the vertices). A model of spring sets,
    gravity and air drag with fixed pins runs whole frames in one compiled call
    (``advance``, on as many threads as the process has), which carries the acceleration
    from step to step: one evaluation a step, plus a damping pass where there is damping.
    """

    name, order = "verlet", 2
    stability_extent = 2.0
    error_control = "embedded"

    def __init__(self, model, monitor=None, **options):
        super().__init__(model, monitor, **options)
        self._gather = _SpringGather.of(model)
        self._a = None        # acceleration at the state in self._last (compiled path)
        self._last = None

    def _continues(self, s):
        last = self._last
        return last is not None and s.x is last.x and s.v is last.v

    def _step_impl(self, s, h):
        a0 = self._acc(s.x, s.v, s.t)
        v_half = s.v + 0.5 * h * a0
        x = s.x + h * v_half
        a1 = self._acc(x, s.v + h * a0, s.t + h)
        self.error_estimate = h * h / 6.0 * float(np.sqrt(np.mean(np.sum((a1 - a0) ** 2, 1))))
        return State(x, v_half + 0.5 * h * a1, s.t + h)

    def advance(self, state, h, n):
        """``n`` steps of ``h`` in one compiled call where the model allows (see the class),
        the monitor checked after the last; None where it does not."""
        if self._gather is None or self._plastic or n < 1:
            return None
        g = self._gather
        if self._continues(state):
            a = self._a.copy()
        else:
            self.n_force_evals += 1
            a = g.acceleration(state.x, state.v)
        x, v = state.x.copy(), state.v.copy()
        est = np.zeros(n)
        kernels.verlet_steps(x, v, a, n, float(h), *g.arrays(), np.empty_like(x),
                             np.empty_like(x), np.zeros_like(x), est)
        new = _close_advance(self, State(x, v, state.t + n * h), h, n, est)
        self._last, self._a = new, a
        return new

    def get_state(self, state):
        """The base state plus ``acceleration`` (n, 3), the opening acceleration of the next
        step where ``state`` is the one this integrator produced last (empty otherwise)."""
        a = self._a if self._continues(state) else None
        return {**super().get_state(state),
                "acceleration": np.zeros((0, 3)) if a is None else a.copy()}

    def set_state(self, saved, state):
        super().set_state(saved, state)
        a = np.asarray(saved["acceleration"], np.float64)
        self._last, self._a = (state, a.copy()) if a.size else (None, None)


def leapfrog_kernel(model) -> str | None:
    """The compiled kernel ``leapfrog`` runs ``model`` on: ``"families"`` (its springs fall
    into offset families: a structured grid), ``"vertices"`` (per-vertex slots) or None (the
    model takes the numpy steps)."""
    gather = _SpringGather.of(model, elements=True)
    if gather is None:
        return None
    return "families" if gather.families() is not None else "vertices"


def _family_steps(g, families, state, a, ad, steps, h, est):
    """``steps`` leapfrog steps through ``kernels.leapfrog_family_steps``: the state to its
    structure-of-arrays layout and back; returns ``(x, v, a, ad)``, each (n, 3)."""
    off, kl, ks, kd = families
    n = len(g.inv_m)
    pad = int(off.max())
    X, V = np.zeros((3, n + 2 * pad)), np.zeros((3, n + 2 * pad))
    X[:, pad:pad + n] = state.x.T
    V[:, pad:pad + n] = state.v.T
    A, AD = np.ascontiguousarray(a.T), np.ascontiguousarray(ad.T)
    E, C = np.zeros((3, len(off) * (n + pad))), np.zeros((2, len(off) * (n + pad)))
    threads = kernels.numba.get_num_threads()
    block = -(-n // threads)
    kernels.leapfrog_family_steps(X, V, A, AD, steps, h, tuple(int(o) for o in off), kl, ks,
                                  kd, g.with_d, g.inv_m * g.free, g.free.astype(np.float64),
                                  np.ascontiguousarray(g.base.T), g.drag, E, C, est, pad,
                                  block)
    x, v = (np.ascontiguousarray(B[:, pad:pad + n].T) for B in (X, V))
    return x, v, np.ascontiguousarray(A.T), np.ascontiguousarray(AD.T)


class Leapfrog(Integrator):
    """Leapfrog (Störmer–Verlet, kick–drift–kick) with the dampers half a step behind:
    ``v½ = v + ½h a``, ``x' = x + h v½``, ``a' = a(x', v½)``, ``v' = v½ + ½h a'``, and ``a'``
    carried into the next step (one evaluation a step). Without velocity-dependent forces
    this is velocity Verlet exactly (second order, symplectic). Air drag (per vertex, linear)
    is taken at the end velocity ``v' = v½ + ½h a'``, solved exactly by one division, and
    keeps the order 2. The other dampers (springs' ``k_d``, wind's relative velocity), seen
    at the half-step velocity, add an error term of first order, proportional to the
    damping: the declared order is 1, which a damped oscillator shows; on lightly
    damped cloth that term is far below the second-order one (the reference sheet: the same
    error as ``verlet`` at the same step, README, Accuracy). It is stable to the same step as
    the undamped method (a damper at the predicted ``v + h a``, without ``verlet``'s
    correction pass, is not).

    On a model of spring sets, gravity, air drag, elastic hinges (``HingeBending``, the
    bending of a mesh garment) and wind with fixed pins, whole frames run in one compiled call
    (``advance``), the fastest explicit path here (README, Accuracy). Where the
    springs fall into a few index-offset families (``offset_families``: a structured grid,
    as a procedural garment is), each spring is computed once and every loop runs over
    consecutive vertices (2.5x faster at 65²: 36 against 89 µs a step on two threads); on
    other meshes, and with hinges or wind, each vertex sums its own springs (both ends of a
    spring computed, no scatter, no atomics) and its elements' forces from a pass over the
    hinges and the wind's triangles.
    Other models take the numpy steps, which pay a second evaluation a step for the dampers'
    share of the error estimate.

    ``error_estimate`` after a step: ``h²/6 · rms|a' - a|`` (the leading term of the
    positions' local error) plus ``h²/2 · rms|a'_d - a_d|`` (the lagging dampers' share,
    ``a_d`` their part of the acceleration), in m.
    """

    name, order = "leapfrog", 1
    # its order on models without velocity-dependent forces (velocity Verlet's)
    undamped_order = 2
    # both terms of its estimate are local (h³ a step), so a frame's sum scales as h²: the
    # controller asked for n·ratio substeps with the declared order 1 (176,898 where 160 did)
    estimate_order = 2
    stability_extent = 2.0
    error_control = "embedded"

    def __init__(self, model, monitor=None, **options):
        super().__init__(model, monitor, **options)
        self._gather = _SpringGather.of(model, elements=True)
        self._drag = constant_accelerations(model)[1]   # air drag's rate b A_i / m_i, 1/s
        self._carry = None     # (a, a_d) at the state in self._last
        self._last = None
        self._pending = None

    def _continues(self, s):
        last = self._last
        return last is not None and s.x is last.x and s.v is last.v

    def _lagging_share(self, x, v, t, a):
        """The part of ``a = a(x, v)`` that the step takes at the half-step velocity: the
        velocity-dependent forces (linear in v) but air drag, which it takes at the step's
        end velocity."""
        return a - self._acc(x, np.zeros_like(v), t) + self._drag[:, None] * v

    def _opening(self, s):
        if self._continues(s):
            return self._carry
        a = self._acc(s.x, s.v, s.t)
        return a, self._lagging_share(s.x, s.v, s.t, a)

    def _step_impl(self, s, h):
        a, ad = self._opening(s)
        v_half = s.v + 0.5 * h * a
        x = s.x + h * v_half
        t = s.t + h
        self.model.pins.apply(x, v_half, t)
        raw = self._acc(x, v_half, t)
        ad1 = self._lagging_share(x, v_half, t, raw)
        # air drag at the end velocity v' = v½ + ½h a': a' = a(x', v½) / (1 + ½h b A/m)
        a1 = raw / (1.0 + 0.5 * h * self._drag)[:, None]
        self.error_estimate = h * h * (float(np.sqrt(np.mean(np.sum((a1 - a) ** 2, 1)))) / 6.0
                                       + 0.5 * float(np.sqrt(np.mean(np.sum((ad1 - ad) ** 2,
                                                                             1)))))
        new = State(x, v_half + 0.5 * h * a1, t)
        self._pending = (new, (a1, ad1))
        return new

    def step(self, state, h):
        new = super().step(state, h)
        pending, self._pending = self._pending, None
        if pending is not None and new.x is pending[0].x and new.v is pending[0].v:
            self._last, self._carry = new, pending[1]
        else:   # a projection replaced the state: the next step evaluates afresh
            self._last, self._carry = None, None
        return new

    def advance(self, state, h, n):
        """``n`` steps of ``h`` in one compiled call where the model allows (see the class),
        the monitor checked after the last; None where it does not."""
        if self._gather is None or self._plastic or n < 1:
            return None
        g = self._gather
        if self._continues(state):
            a, ad = (c.copy() for c in self._carry)
        elif g.elements:    # the model's own evaluation (the springs' kernel has no elements)
            a = self._acc(state.x, state.v, state.t)
            ad = self._lagging_share(state.x, state.v, state.t, a)
        else:
            self.n_force_evals += 2
            a = g.acceleration(state.x, state.v)
            ad = (a - g.acceleration(state.x, np.zeros_like(state.v))
                  + g.drag[:, None] * state.v)
        est = np.zeros(n)
        families = g.families()
        if families is None:
            x, v = state.x.copy(), state.v.copy()
            kernels.leapfrog_steps(x, v, a, ad, n, float(h), *g.slots(), g.with_d, g.inv_m,
                                   g.base, g.drag, g.free, np.empty_like(x), np.empty_like(x),
                                   est, *g.element_arrays(state.t, float(h), n))
        else:
            x, v, a, ad = _family_steps(g, families, state, a, ad, n, float(h), est)
        new = _close_advance(self, State(x, v, state.t + n * h), h, n, est)
        self._last, self._carry = new, (a, ad)
        return new

    def get_state(self, state):
        """The base state plus ``acceleration`` and ``damper_acceleration`` (n, 3) at
        ``state`` where it is the one this integrator produced last (empty otherwise)."""
        carry = self._carry if self._continues(state) else None
        empty = np.zeros((0, 3))
        return {**super().get_state(state),
                "acceleration": empty if carry is None else carry[0].copy(),
                "damper_acceleration": empty if carry is None else carry[1].copy()}

    def set_state(self, saved, state):
        super().set_state(saved, state)
        a = np.asarray(saved["acceleration"], np.float64)
        ad = np.asarray(saved["damper_acceleration"], np.float64)
        self._last, self._carry = (state, (a.copy(), ad.copy())) if a.size else (None, None)


class RK4(Integrator):
    """The classical fourth-order Runge–Kutta method on ``(x, v)``."""

    name, order = "rk4", 4
    stability_extent = 2.0 * np.sqrt(2.0)

    def _step_impl(self, s, h):
        x, v, t = s.x, s.v, s.t
        k1x, k1v = v, self._acc(x, v, t)
        k2x = v + 0.5 * h * k1v
        k2v = self._acc(x + 0.5 * h * k1x, k2x, t + 0.5 * h)
        k3x = v + 0.5 * h * k2v
        k3v = self._acc(x + 0.5 * h * k2x, k3x, t + 0.5 * h)
        k4x = v + h * k3v
        k4v = self._acc(x + h * k3x, k4x, t + h)
        return State(x + h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x),
                     v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v), t + h)
