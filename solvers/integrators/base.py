"""The integrator base class, after SciPy's ``OdeSolver``.

``step(state, h) -> State`` owns the bookkeeping (pins set exactly, counters, the divergence
check); each method implements ``_step_impl``. The model is frozen; integrators keep only
what they may reuse (an assembler with its sparsity pattern, a linear solver with its
symbolic analysis, BDF2's previous step).
"""

from __future__ import annotations

import numpy as np

from solvers.model import ClothModel, State
from solvers.monitor import StabilityMonitor, stiffness_bounds

from .options import Option, defaults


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
        self._plastic = [t for t in model.terms if t.plastic]

    def step(self, state: State, h: float) -> State:
        """Advance ``state`` by ``h`` seconds; raises DivergenceError from the monitor."""
        new = self._post_step(self._step_impl(state, float(h)), float(h))
        for projection in self.model.projections:   # e.g. contact's continuous check
            new = projection.project(state, new, float(h))
        self.model.pins.apply(new.x, new.v, new.t)
        for term in self._plastic:   # stateful rest shapes (bending plasticity) creep
            term.update_plasticity(new.x, float(h))
        if self.monitor is not None:
            self.monitor.check(new, self.n_steps, h, self)
        self.n_steps += 1
        return new

    def _step_impl(self, state: State, h: float) -> State:
        raise NotImplementedError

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

    def counters(self) -> dict[str, int]:
        """The work done so far, by counter name (the keys of a shot report's ``work``).

        Every method reports ``n_steps``, ``n_force_evals``, ``n_unconverged`` and
        ``n_assemblies`` (sparse-system assemblies, 0 for a method that assembles none);
        subclasses add their own counters to this dict.
        """
        return {"n_steps": int(self.n_steps), "n_force_evals": int(self.n_force_evals),
                "n_unconverged": int(self.n_unconverged), "n_assemblies": 0}
