"""Time integrators, after SciPy's ``OdeSolver``: one class each, a declared ``order``, work
counters (``counters()``), declared options (``options``, name -> ``Option``) and a registry that
config names map to.

The registry ``INTEGRATORS`` is this module's own table (as ``solve_ivp`` owns ``METHODS``):
the method modules define classes and register nothing.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from solvers.model import ClothModel
from solvers.monitor import StabilityMonitor

from .base import Integrator
from .explicit import RK4, ExplicitEuler, Leapfrog, SymplecticEuler, Verlet, leapfrog_kernel
from .implicit import BDF2, BackwardEuler, ImplicitEulerNewton, ImplicitIntegrator
from .options import Option
from .projective import Projective
from .xpbd import XPBD

INTEGRATORS: dict[str, type[Integrator]] = {
    cls.name: cls for cls in (ExplicitEuler, SymplecticEuler, Verlet, Leapfrog, RK4,
                              BackwardEuler, ImplicitEulerNewton, BDF2, Projective, XPBD)
}


# the config name of "the method that meets the tolerance at the least cost"
AUTO = "auto"

# Measured on the reference sheet at 65² (README, Accuracy): one implicit step (assembly,
# PARDISO factorization and solve, 24-42 ms) costs about as much as this many compiled
# leapfrog steps (per-vertex kernel ~0.09 ms each on two threads; the offset-family kernel of
# a structured grid ~0.035 ms), and backward Euler needs about this many steps a frame, times
# (1 cm / tolerance), to keep a tolerance. Leapfrog is the cheaper while its stability limit
# needs fewer steps than the two multiplied.
IMPLICIT_STEP_COST = 400          # compiled leapfrog steps (per-vertex kernel)
IMPLICIT_STEP_COST_FAMILIES = 1000    # … on offset families (a structured grid)
IMPLICIT_STEPS_AT_1CM = 1000      # backward-Euler steps a frame for a 1 cm tolerance


def stability_steps(model: ClothModel, frame_dt: float, name: str = "leapfrog") -> float:
    """About how many steps a frame of ``frame_dt`` s the explicit method ``name`` needs at
    its stability limit on ``model`` at rest (the fastest mode, shrunk by its damping, at
    ``substeps: auto``'s margin): what its controller will not go below."""
    import numpy as np

    from solvers.monitor import damped_extent, fastest_frequency, mode_damping

    from .adaptive import STABILITY_MARGIN

    x = model.mesh.rest
    omega, mode = fastest_frequency(model, x)
    zeta = mode_damping(model, x, np.zeros_like(x), 0.0, mode, omega)
    return frame_dt * omega / (STABILITY_MARGIN * _registered(name).stability_extent
                               * damped_extent(zeta))


def choose_integrator(model: ClothModel, frame_dt: float, tolerance: float) -> tuple[str, str]:
    """The registered method that keeps ``tolerance`` (m) on ``model`` over frames of
    ``frame_dt`` s at the least cost, and why: ``leapfrog`` (one compiled pass a step) while
    the substeps its stability limit needs at the fastest mode cost less than the implicit
    steps the tolerance needs, else ``backward_euler`` (unconditionally stable)."""
    explicit = stability_steps(model, frame_dt, "leapfrog")
    implicit_steps = IMPLICIT_STEPS_AT_1CM * (0.01 / tolerance)
    per_step = (IMPLICIT_STEP_COST_FAMILIES if leapfrog_kernel(model) == "families"
                else IMPLICIT_STEP_COST)
    implicit = per_step * implicit_steps
    cost = (f"about {implicit_steps:.0f} implicit steps a frame for {tolerance:g} m, each "
            f"costing about {per_step} leapfrog steps")
    if explicit <= implicit:
        return "leapfrog", (f"leapfrog: its stability limit needs about {explicit:.0f} steps "
                            f"a frame, cheaper than {cost}")
    return "backward_euler", (f"backward_euler: leapfrog would need about {explicit:.0f} "
                              f"steps a frame (stiff cloth), more than {cost}")


def _registered(name: str) -> type[Integrator]:
    try:
        return INTEGRATORS[name]
    except KeyError:
        raise ValueError(f"unknown integrator {name!r}; expected one of {sorted(INTEGRATORS)}") \
            from None


def make_integrator(name: str, model: ClothModel, monitor: StabilityMonitor | None = None,
                    **options) -> Integrator:
    """The integrator registered under ``name``, with ``options`` as its class declares them
    (an option it does not declare is a TypeError naming those it does)."""
    return _registered(name)(model, monitor, **options)


def options_for(name: str, options: Mapping[str, Any]) -> dict[str, Any]:
    """The entries of ``options`` that integrator ``name`` declares.

    For callers that run several methods with one documented set of options (the studies,
    the bench): each method gets the options of the set it takes, under the same name and
    meaning (shared options are declared once, ``solvers.integrators.options``). A name in
    the set that no registered integrator declares is a ValueError, so a typo is never
    dropped.
    """
    cls = _registered(name)
    known = {k for c in INTEGRATORS.values() for k in c.options}
    stray = sorted(set(options) - known)
    if stray:
        raise ValueError(f"no integrator takes the option(s) {', '.join(stray)}; the options "
                         f"are: {', '.join(sorted(known))}")
    return {k: v for k, v in options.items() if k in cls.options}


__all__ = ["AUTO", "BDF2", "INTEGRATORS", "RK4", "BackwardEuler", "ExplicitEuler",
           "ImplicitEulerNewton", "ImplicitIntegrator", "Integrator", "Leapfrog", "Option",
           "Projective",
           "SymplecticEuler", "Verlet", "choose_integrator", "leapfrog_kernel", "make_integrator",
           "options_for",
           "stability_steps"]
