"""Integrator options as declarations: each integrator class lists the options it takes
(``Integrator.options``, name -> ``Option``), the base class validates what it is given
against them, and ``pipeline.config`` builds each method's config section from them.

Options that several methods take are declared once here and reused, so that an option name
means the same thing (type, unit, range) in every method that takes it.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from solvers.linear import LINEAR_SOLVERS

_KINDS = {float: "a number", int: "an integer", str: "a string", bool: "true or false"}


@dataclass(frozen=True)
class Option:
    """One integrator option.

    Attributes
    ----------
    name : the keyword it is passed as.
    type : ``float``, ``int``, ``str`` or ``bool`` (an int is accepted for a float).
    unit : the unit of the value ("dimensionless", "count", ...).
    default : the value a method uses when the option is not given.
    description : what the option does, one or two sentences.
    choices : the allowed values, or None for any value of ``type``.
    minimum : the smallest allowed value, or None; ``exclusive`` makes it a strict bound.
    nullable : whether None is allowed as well.
    """

    name: str
    type: type
    unit: str
    default: Any
    description: str
    choices: tuple | None = None
    minimum: float | None = None
    exclusive: bool = False
    nullable: bool = False

    def __post_init__(self):
        self.check(self.default)

    def with_default(self, default: Any, description: str | None = None) -> Option:
        """The same option with another default (and description)."""
        return replace(self, default=default, description=description or self.description)

    def check(self, value: Any) -> None:
        """Raise TypeError (wrong type) or ValueError (out of range, not a choice) for a
        value this option does not allow."""
        kind = _KINDS[self.type]
        if value is None:
            if not self.nullable:
                raise TypeError(f"option {self.name!r} needs {kind}, got None")
            return
        if self.type is float:
            ok = isinstance(value, numbers.Real)
        elif self.type is int:
            ok = isinstance(value, numbers.Integral)
        else:
            ok = isinstance(value, self.type)
        if not ok or (isinstance(value, bool) and self.type is not bool):
            raise TypeError(f"option {self.name!r} needs {kind}, got {value!r}")
        if self.choices is not None and value not in self.choices:
            raise ValueError(f"option {self.name!r} must be one of {list(self.choices)}, got "
                             f"{value!r}")
        if self.minimum is not None and (value <= self.minimum if self.exclusive
                                         else value < self.minimum):
            bound = ">" if self.exclusive else ">="
            raise ValueError(f"option {self.name!r} must be {bound} {self.minimum:g}, got "
                             f"{value!r}")


def declare(*options: Option) -> dict[str, Option]:
    """An ``Integrator.options`` table: the options by name (names must be unique)."""
    table = {o.name: o for o in options}
    if len(table) != len(options):
        raise ValueError(f"duplicate option names in {[o.name for o in options]}")
    return table


def defaults(options: Mapping[str, Option]) -> dict[str, Any]:
    """The default value of every option of a table."""
    return {name: o.default for name, o in options.items()}


# ----------------------------------------------------------------- shared declarations
LINEAR_SOLVER = Option(
    "linear_solver", str, "name", "auto",
    "Linear solver of the implicit solves: auto (PARDISO if installed, else direct), direct "
    "(SuperLU), cg (preconditioned conjugate gradients) or pardiso.",
    choices=("auto", *LINEAR_SOLVERS))
TOLERANCE = Option(
    "tolerance", float, "dimensionless", 1e-6,
    "Linear solver relative residual tolerance (iterative solvers; the direct ones are exact).",
    minimum=0.0, exclusive=True)
MAX_ITERATIONS = Option(
    "max_iterations", int, "count", 1000, "Linear solver iteration cap (iterative solvers).",
    minimum=1)
# the options of a method that solves sparse linear systems with ``make_linear_solver``
LINEAR_SOLVE = (LINEAR_SOLVER, TOLERANCE, MAX_ITERATIONS)

STRAIN_LIMIT = Option(
    "strain_limit", float, "dimensionless", 0.1,
    "After each step, project the structural springs and the membrane triangles (largest "
    "principal stretch) onto strain <= this and remove the stretching rate of the elements at "
    "the limit (0.1 = 10 % stretch; Provot 1995, Goldenthal et al. 2007 fast projection); "
    "0 = off.",
    minimum=0.0)
