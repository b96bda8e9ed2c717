"""Explicit integrators: forward and symplectic Euler, velocity Verlet, classical RK4."""

from __future__ import annotations

import numpy as np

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


class Verlet(Integrator):
    """Velocity Verlet. For velocity-dependent forces the closing acceleration is taken at the
    predicted velocity ``v + h a0`` (error O(h²), so the step stays second order); without
    damping this is exactly the symplectic, time-reversible velocity Verlet."""

    name, order = "verlet", 2
    stability_extent = 2.0

    def _step_impl(self, s, h):
        a0 = self._acc(s.x, s.v, s.t)
        v_half = s.v + 0.5 * h * a0
        x = s.x + h * v_half
        a1 = self._acc(x, s.v + h * a0, s.t + h)
        return State(x, v_half + 0.5 * h * a1, s.t + h)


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
