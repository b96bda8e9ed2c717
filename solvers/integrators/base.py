"""The integrator base class, after SciPy's ``OdeSolver``.

``step(state, h) -> State`` owns the bookkeeping (pins set exactly, counters, the divergence
check); each method implements ``_step_impl``. The model is frozen; integrators keep only
what they may reuse (an assembler with its sparsity pattern, a linear solver with its
symbolic analysis, BDF2's previous step).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from solvers.model import ClothModel, State
from solvers.monitor import StabilityMonitor, stiffness_bounds

from .options import Option, defaults

# rounds of strain limit and projections after a step whose projections moved vertices
_LIMIT_ROUNDS = 2


class Integrator:
    """Base class.

    Parameters
    ----------
    model : the frozen cloth model.
    monitor : a StabilityMonitor run after every step, or None.
    options : method options, as declared in the class's ``options`` table (name ->
        ``solvers.integrators.options.Option``); an option the method does not declare is a
        TypeError naming the ones it does, a value the declaration does not allow a TypeError
        or ValueError. ``opts`` holds every declared option's value (given or default).

    Work counters, all read through ``counters()``: ``n_steps``, ``n_force_evals``,
    ``n_unconverged`` (solves or Newton loops that missed their tolerance), ``n_assemblies``;
    each method adds its own (see its class). ``last_iterations`` and ``last_residual``
    describe the last step.
    """

    name = "base"
    order = 0
    implicit = False
    # how ``substeps: auto`` estimates this method's error: "embedded" (each step sets
    # ``error_estimate``, the local error of its positions, RMS over the vertices, m),
    # "doubling" (each frame is taken twice, at n/2 and n substeps, and compared), or None
    error_control: str | None = None
    # the power of the substep to which a frame's summed error estimate scales, where it is
    # not ``order`` (the controller's exponent); None: ``order``
    estimate_order: int | None = None
    options: dict[str, Option] = {}

    def __init__(self, model: ClothModel, monitor: StabilityMonitor | None = None, **options):
        unknown = sorted(set(options) - set(self.options))
        if unknown:
            takes = ", ".join(sorted(self.options)) or "none"
            raise TypeError(f"{self.name}: unknown option(s) {', '.join(unknown)}; the options "
                            f"{self.name} takes: {takes}")
        for key, value in options.items():
            try:
                self.options[key].check(value)
            except (TypeError, ValueError) as exc:
                raise type(exc)(f"{self.name}: {exc}") from None
        self.model = model
        self.monitor = monitor
        self.opts = {**defaults(self.options), **options}
        # a StrainLimiter applied after every step (methods with a ``strain_limit`` option)
        self.limiter = None
        self.n_steps = 0
        self.n_force_evals = 0
        self.last_iterations = 0
        self.last_residual = 0.0
        self.n_unconverged = 0
        self.error_estimate = float("nan")
        # the summed local error estimates of the last ``advance`` (m)
        self.frame_error = float("nan")
        self._plastic = [t for t in model.terms if t.plastic]

    def step(self, state: State, h: float) -> State:
        """Advance ``state`` by ``h`` seconds; raises DivergenceError from the monitor."""
        new = self._post_step(self._step_impl(state, float(h)), float(h))
        for rounds in range(_LIMIT_ROUNDS + 1):
            limited = new.x
            for projection in self.model.projections:   # e.g. contact's continuous check
                new = projection.project(state, new, float(h))
            if (self.limiter is None or rounds == _LIMIT_ROUNDS or new.x is limited
                    or np.array_equal(new.x, limited) or not self.limiter.exceeded(new.x)):
                break
            # the projections move single vertices and know nothing of the springs (a sheet
            # falling on a ball at one step a frame, each vertex stopped where its straight
            # path met the surface: 1 / cos of the slope apart, and the bake diverged): the
            # strain limit again, then the projections again on what it moved
            new = self._post_step(new, float(h))
        self.model.pins.apply(new.x, new.v, new.t)
        for term in self._plastic:   # stateful rest shapes (bending plasticity) creep
            term.update_plasticity(new.x, float(h))
        if self.monitor is not None:
            self.monitor.check(new, self.n_steps, h, self)
        self.n_steps += 1
        return new

    def _step_impl(self, state: State, h: float) -> State:
        raise NotImplementedError

    def advance(self, state: State, h: float, n: int) -> State | None:
        """``n`` steps of ``h`` at once, where a method has a faster path for whole frames
        than ``n`` calls of ``step`` (the same steps; the monitor checks the last state only;
        ``frame_error`` gets the sum of the steps' error estimates); None where it has not,
        and the caller steps one at a time."""
        return None

    def _post_step(self, new: State, h: float) -> State:
        """A correction applied to every step's result before pins and the monitor: the
        strain limiter's projection of the positions, then of the velocities."""
        if self.limiter is None:
            return new
        x = self.limiter.project(new.x)
        return State(x, self.limiter.limit_velocity(x, new.v), new.t)

    def _acc(self, x, v, t):
        self.n_force_evals += 1
        return self.model.acceleration(x, v, t)

    # largest stable step as a multiple of 1/ω_max (imaginary-axis extent of the method)
    stability_extent: float | None = None

    def suggest_step(self, h: float) -> tuple[float | None, str]:
        """A step that should be stable for this model and method, and a word of advice."""
        if self.implicit:
            return h / 4.0, "reduce the step or raise substeps; check pins and material values"
        w2, gamma = stiffness_bounds(self.model)
        if w2 <= 0:
            return h / 4.0, ""
        if self.stability_extent is None:
            # explicit Euler: |1 + hλ| < 1 for λ = -γ/2 ± iω needs h < γ/ω²
            if gamma <= 0:
                return None, ("explicit_euler is unstable at any step on undamped springs: "
                              "use symplectic_euler, verlet or an implicit integrator")
            return 0.9 * gamma / w2, "or use an implicit integrator (backward_euler)"
        return 0.9 * self.stability_extent / np.sqrt(w2), \
            "or use an implicit integrator (backward_euler)"

    def get_state(self, state: State) -> dict[str, np.ndarray | float | int]:
        """What this integrator carries from one step to the next, for a checkpoint taken at
        ``state`` (the state the run continues from, as ``step`` returned it or rebuilt from
        it): the work counters, ``last_iterations``, ``last_residual``, the strain limiter's
        counters and what each method adds (BDF2's previous step, the linear solver's warm
        start). Numpy arrays (copies) and scalars by name; the keys are the same for every
        instance of a class.
        """
        saved = {"n_steps": int(self.n_steps), "n_force_evals": int(self.n_force_evals),
                 "n_unconverged": int(self.n_unconverged),
                 "last_iterations": int(self.last_iterations),
                 "last_residual": float(self.last_residual)}
        if self.limiter is not None:
            saved["limiter_projections"] = int(self.limiter.n_projections)
            saved["limiter_iterations"] = int(self.limiter.n_iterations)
        return saved

    def set_state(self, saved: Mapping[str, Any], state: State) -> None:
        """Restore ``get_state(state)`` of an integrator made like this one (same model and
        options) into this fresh one, which then continues from ``state`` (equal in value to
        the state it was taken at) exactly as the original would have. A key missing or
        extra is a ValueError naming them. Subclasses call this first, then restore theirs.
        """
        expected = set(self.get_state(state))
        if set(saved) != expected:
            raise ValueError(f"{self.name}: integrator state keys {sorted(saved)}, expected "
                             f"{sorted(expected)}")
        self.n_steps = int(saved["n_steps"])
        self.n_force_evals = int(saved["n_force_evals"])
        self.n_unconverged = int(saved["n_unconverged"])
        self.last_iterations = int(saved["last_iterations"])
        self.last_residual = float(saved["last_residual"])
        if self.limiter is not None:
            self.limiter.n_projections = int(saved["limiter_projections"])
            self.limiter.n_iterations = int(saved["limiter_iterations"])

    def counters(self) -> dict[str, int]:
        """The work done so far, by counter name (the keys of a shot report's ``work``).

        Every method reports ``n_steps``, ``n_force_evals``, ``n_unconverged`` and
        ``n_assemblies`` (sparse-system assemblies, 0 for a method that assembles none);
        subclasses add their own counters to this dict.
        """
        return {"n_steps": int(self.n_steps), "n_force_evals": int(self.n_force_evals),
                "n_unconverged": int(self.n_unconverged), "n_assemblies": 0}
