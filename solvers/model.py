"""The frozen cloth model, the small simulation state, and pins (prescribed vertices)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .forces import ForceTerm, SpringSet
from .mesh import TriMesh

Motion = Callable[[float], np.ndarray]
"""A prescribed translation: time t in s -> (3,) offset in m from the rest position."""


@dataclass(frozen=True)
class State:
    """Positions ``x`` (n, 3) in m, velocities ``v`` (n, 3) in m/s, time ``t`` in s."""

    x: np.ndarray
    v: np.ndarray
    t: float


@dataclass(frozen=True)
class PinGroup:
    """Vertices that follow their rest positions plus an optional displacement ``motion(t)``:
    a translation (3,) m, or one (k, 3) per vertex.

    ``velocity(t)`` (m/s) may be given; otherwise it is taken by a central difference of the
    motion with a 1e-6 s step (exact for piecewise-linear motion away from its keys).
    ``rigid``: whether the motion keeps the distances between the group's vertices (points
    bound to a rigid body: True; to a deforming body: False); None (the default) infers it: a
    motion that returns one 3-vector is a translation, one that returns a row per vertex may
    spread them.
    """

    indices: np.ndarray
    motion: Motion | None = None
    velocity: Motion | None = None
    rigid: bool | None = None

    def keeps_distances(self) -> bool:
        """Whether the group's vertices keep their distances to one another (``rigid``)."""
        if self.motion is None:
            return True
        if self.rigid is not None:
            return bool(self.rigid)
        return np.ndim(self.motion(0.0)) == 1


class Projection(Protocol):
    """A post-step correction: ``project(old, new, h)`` takes the states before and after a
    step of h s and returns the corrected end state."""

    def project(self, old: State, new: State, h: float) -> State: ...


class Pins:
    """All pinned vertices of a model. Pins are eliminated from implicit solves and set
    exactly in explicit steps; they are never modelled as stiff springs."""

    def __init__(self, rest: np.ndarray, groups: Sequence[PinGroup] = ()):
        self.groups = tuple(groups)
        idx = [np.asarray(g.indices, np.int64).reshape(-1) for g in self.groups]
        self.indices = np.concatenate(idx) if idx else np.zeros(0, np.int64)
        n = len(rest)
        if self.indices.size and (self.indices.min() < 0 or self.indices.max() >= n):
            raise ValueError(f"pinned vertex index outside 0..{n - 1}")
        if len(np.unique(self.indices)) != len(self.indices):
            raise ValueError("a vertex is pinned by more than one pin group")
        self.rest = rest[self.indices].copy()
        self._slices = np.cumsum([0] + [len(i) for i in idx])
        self.moving = any(g.motion is not None for g in self.groups)
        # the pins keep their distances to one another: none moves, or every group moves by
        # one and the same rigid motion (one group, or groups given the same motion object)
        self.rigid = not self.moving or (
            all(g.motion is not None and g.keeps_distances() for g in self.groups)
            and len({id(g.motion) for g in self.groups}) == 1)

    def __len__(self):
        return len(self.indices)

    def positions(self, t: float) -> np.ndarray:
        """Prescribed positions (k, 3) at time t."""
        out = self.rest.copy()
        for g, a, b in zip(self.groups, self._slices[:-1], self._slices[1:]):
            if g.motion is not None:
                out[a:b] += np.asarray(g.motion(t), np.float64)
        return out

    def velocities(self, t: float) -> np.ndarray:
        """Prescribed velocities (k, 3) at time t."""
        out = np.zeros_like(self.rest)
        eps = 1e-6
        for g, a, b in zip(self.groups, self._slices[:-1], self._slices[1:]):
            if g.velocity is not None:
                out[a:b] = np.asarray(g.velocity(t), np.float64)
            elif g.motion is not None:
                ahead, behind = np.asarray(g.motion(t + eps)), np.asarray(g.motion(t - eps))
                out[a:b] = (ahead - behind) / (2 * eps)
        return out

    def accelerations(self, t: float) -> np.ndarray:
        """Prescribed accelerations (k, 3), by a central difference of the velocity."""
        if not self.moving:
            return np.zeros_like(self.rest)
        eps = 1e-4
        return (self.velocities(t + eps) - self.velocities(t - eps)) / (2 * eps)

    def apply(self, x: np.ndarray, v: np.ndarray, t: float) -> None:
        """Set pinned rows of ``x`` and ``v`` in place to their prescribed values at t."""
        if len(self.indices):
            x[self.indices] = self.positions(t)
            v[self.indices] = self.velocities(t)


@dataclass(frozen=True)
class ClothModel:
    """Everything that does not change during a shot: topology, masses, force terms, pins.

    Attributes
    ----------
    mesh : the rest mesh (all garments merged).
    mass : (n,) kg per vertex.
    terms : the force terms the scene needs, and only those.
    pins : the pinned vertices.
    projections : post-step corrections (``Projection``), applied in order by every
        integrator after its step and before the pins (contact's continuous collision check,
        self-contact impulses; see solvers.contact).
    """

    mesh: TriMesh
    mass: np.ndarray
    terms: tuple[ForceTerm, ...]
    pins: Pins
    projections: tuple[Projection, ...] = ()
    free: np.ndarray = field(init=False)

    def __post_init__(self):
        mass = np.asarray(self.mass, np.float64)
        if mass.shape != (self.mesh.n_vertices,) or np.any(~(mass > 0)):
            raise ValueError("mass must be positive, one value per vertex")
        object.__setattr__(self, "mass", mass)
        object.__setattr__(self, "terms", tuple(self.terms))
        object.__setattr__(self, "projections", tuple(self.projections))
        free = np.ones(self.mesh.n_vertices, bool)
        free[self.pins.indices] = False
        object.__setattr__(self, "free", free)

    @property
    def n(self) -> int:
        return self.mesh.n_vertices

    @property
    def stateful(self) -> tuple:
        """The terms, then the projections that are not also terms: every part whose
        ``get_state``/``set_state`` a checkpoint keeps (a projection without them keeps
        nothing)."""
        extra = tuple(p for p in self.projections
                      if not any(p is t for t in self.terms) and hasattr(p, "get_state"))
        return self.terms + extra

    def counters(self) -> dict[str, int]:
        """The work counters of the terms and projections that keep any (``counters()``:
        contact's ``n_projected``, self-contact's ``n_impulses``, ...), merged; empty for a
        model without them."""
        out: dict[str, int] = {}
        for part in self.terms + self.projections:
            if hasattr(part, "counters"):
                out.update(part.counters())
        return out

    @property
    def springs(self) -> tuple[SpringSet, ...]:
        return tuple(t for t in self.terms if isinstance(t, SpringSet))

    @property
    def strain_terms(self) -> tuple[ForceTerm, ...]:
        """The terms whose stretch ``max_strain`` measures and the strain limiter projects:
        those flagged ``limit_strain``, and every spring set where no spring set is flagged."""
        springs = [s for s in self.springs if s.limit_strain] or list(self.springs)
        others = [t for t in self.terms if t.limit_strain and not isinstance(t, SpringSet)]
        return tuple(springs + others)

    def forces(self, x: np.ndarray, v: np.ndarray, t: float) -> np.ndarray:
        """Total force (n, 3) in N."""
        f = np.zeros_like(x)
        for term in self.terms:
            f += term.forces(x, v, t)
        return f

    def acceleration(self, x: np.ndarray, v: np.ndarray, t: float) -> np.ndarray:
        """``f / m`` with pinned rows replaced by their prescribed acceleration."""
        a = self.forces(x, v, t) / self.mass[:, None]
        if len(self.pins):
            a[self.pins.indices] = self.pins.accelerations(t)
        return a

    def potential_energy(self, x: np.ndarray, t: float = 0.0) -> float:
        return float(sum(term.energy(x, t) for term in self.terms))

    def kinetic_energy(self, v: np.ndarray) -> float:
        return 0.5 * float(np.sum(self.mass * np.einsum("ij,ij->i", v, v)))

    def initial_state(self, t: float = 0.0, x=None, v=None) -> State:
        """The rest shape at rest (or given ``x``, ``v``), pins at their prescribed values."""
        x = self.mesh.rest.copy() if x is None else np.array(x, np.float64)
        v = np.zeros_like(x) if v is None else np.array(v, np.float64)
        self.pins.apply(x, v, t)
        return State(x, v, float(t))

    def max_strain(self, x: np.ndarray) -> float:
        """Largest engineering strain of the ``strain_terms`` at positions x (n, 3), 0 where
        none stretches: ``(l - l0)/l0`` of a spring, the largest principal stretch minus one
        of a membrane triangle."""
        measured = self.strain_terms
        if not measured:
            return 0.0
        return float(max(np.max(t.strain(x), initial=0.0) for t in measured))
