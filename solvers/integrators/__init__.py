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
from .explicit import RK4, ExplicitEuler, SymplecticEuler, Verlet
from .implicit import BDF2, BackwardEuler, ImplicitEulerNewton, ImplicitIntegrator
from .options import Option
from .projective import Projective

INTEGRATORS: dict[str, type[Integrator]] = {
    cls.name: cls for cls in (ExplicitEuler, SymplecticEuler, Verlet, RK4, BackwardEuler,
                              ImplicitEulerNewton, BDF2, Projective)
}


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


__all__ = ["BDF2", "INTEGRATORS", "RK4", "BackwardEuler", "ExplicitEuler", "ImplicitEulerNewton",
           "ImplicitIntegrator", "Integrator", "Option", "Projective", "SymplecticEuler",
           "Verlet", "make_integrator", "options_for"]
