"""Time integrators, after SciPy's ``OdeSolver``: one class each, a declared ``order``, work
counters as attributes, and a registry that config names map to.

The registry ``INTEGRATORS`` is this module's own table (as ``solve_ivp`` owns ``METHODS``):
the method modules define classes and register nothing.
"""

from __future__ import annotations

from solvers.model import ClothModel
from solvers.monitor import StabilityMonitor

from .base import Integrator
from .explicit import RK4, ExplicitEuler, SymplecticEuler, Verlet
from .implicit import BDF2, BackwardEuler, ImplicitEulerNewton, ImplicitIntegrator
from .projective import Projective

INTEGRATORS: dict[str, type[Integrator]] = {
    cls.name: cls for cls in (ExplicitEuler, SymplecticEuler, Verlet, RK4, BackwardEuler,
                              ImplicitEulerNewton, BDF2, Projective)
}


def make_integrator(name: str, model: ClothModel, monitor: StabilityMonitor | None = None,
                    **options) -> Integrator:
    """The integrator registered under ``name``. Options an integrator does not take (such as
    linear-solver settings for an explicit method) are dropped here, so one config section
    serves every method."""
    try:
        cls = INTEGRATORS[name]
    except KeyError:
        raise ValueError(f"unknown integrator {name!r}; expected one of {sorted(INTEGRATORS)}") \
            from None
    return cls(model, monitor, **{k: v for k, v in options.items() if k in cls.options})


__all__ = ["BDF2", "INTEGRATORS", "RK4", "BackwardEuler", "ExplicitEuler", "ImplicitEulerNewton",
           "ImplicitIntegrator", "Integrator", "Projective", "SymplecticEuler", "Verlet",
           "make_integrator"]
