"""Explicit integrators: forward and symplectic Euler, velocity Verlet, classical RK4."""

from __future__ import annotations

import numpy as np

from solvers import kernels
from solvers.forces import AirDrag, Gravity, SpringSet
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


class _SpringGather:
    """The arrays of the compiled velocity-Verlet path (``kernels.verlet_steps``): the springs
    of every spring set (``ei``, ``ej``, rest length, stiffness, damping), a vertex → neighbour
    and spring adjacency (each spring once from each end), gravity and air drag per vertex,
    the free mask.

    ``of(model)`` gives None for a model the path does not cover: terms other than spring
    sets, gravity and air drag, post-step projections, moving pins, or no numba.
    """

    def __init__(self, model):
        n = model.n
        springs = model.springs
        edges = np.concatenate([s.edges for s in springs]) if springs \
            else np.zeros((0, 2), np.int64)
        self.ei, self.ej = (np.ascontiguousarray(edges[:, c]) for c in (0, 1))
        self.l0, self.ks, self.kd = (
            np.concatenate([getattr(s, a) for s in springs]) if springs else np.zeros(0)
            for a in ("l0", "ks", "kd"))
        ends = np.concatenate([edges, edges[:, ::-1]])
        spring = np.tile(np.arange(len(edges)), 2)
        order = np.lexsort((ends[:, 1], ends[:, 0]))   # by vertex, then neighbour
        self.ptr = np.concatenate([[0], np.cumsum(np.bincount(ends[:, 0], minlength=n))])
        self.nbr = np.ascontiguousarray(ends[order, 1])
        self.spr = np.ascontiguousarray(spring[order])
        self.with_d = bool(np.any(self.kd > 0))
        self.inv_m = 1.0 / model.mass
        self.free = np.ascontiguousarray(model.free)
        self.base = np.zeros((n, 3))
        self.drag = np.zeros(n)
        for term in model.terms:
            if isinstance(term, Gravity):
                self.base += term.g
            elif isinstance(term, AirDrag):
                self.drag += term.c * self.inv_m
        self.base[~self.free] = 0.0
        self.drag[~self.free] = 0.0
        self._coef = np.empty(len(edges))
        self._inv_l = np.empty(len(edges))

    @classmethod
    def of(cls, model):
        covered = (SpringSet, Gravity, AirDrag)
        if (not kernels.HAVE_NUMBA or model.projections or model.pins.moving
                or not all(type(t) in covered for t in model.terms)):
            return None
        return cls(model)

    def arrays(self):
        """The kernels' model arguments, from ``ei`` to ``free``."""
        return (self.ei, self.ej, self.l0, self.ks, self.kd, self.with_d, self._coef,
                self._inv_l, self.ptr, self.nbr, self.spr, self.inv_m, self.base, self.drag,
                self.free)

    def acceleration(self, x, v):
        out = np.empty_like(x)
        kernels.spring_accelerations(x, v, *self.arrays(), out)
        return out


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
        new = State(x, v, state.t + n * h)
        self.model.pins.apply(new.x, new.v, new.t)
        self.n_steps += n
        self.n_force_evals += n
        self.error_estimate = float(est[-1])
        self.frame_error = float(est.sum())
        self._last, self._a = new, a
        if self.monitor is not None:
            self.monitor.check(new, self.n_steps - 1, h, self)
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
