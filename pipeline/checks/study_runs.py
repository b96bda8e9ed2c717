"""Running one integrator over a model for a study: the state, the energy balance and the
work counters of the run."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from pipeline.config import ShotConfig
from pipeline.run.stepping import step_frames
from solvers.forces import Gravity
from solvers.integrators import make_integrator, options_for
from solvers.model import ClothModel
from solvers.monitor import StabilityMonitor


# --------------------------------------------------------------------------- running
@dataclass
class Run:
    """One integrator run from ``(x0, v0)`` at ``t = 0``.

    x, v : (n, 3) final state (None if the run stopped early).
    steps : steps taken; wall : s, integrator construction and the steps (not the
        study's own bookkeeping between them).
    diverged : None, or the reason the run stopped (``DivergenceError`` text or non-finite).
    diverged_step : 0-based step index that tripped, or None.
    max_strain : largest structural strain over the steps taken.
    energy_excess : J, ``E(T) - E(0) - W_ext(T)`` (see ``energy_balance``), NaN unless asked.
    energy_scale : J, the scale ``energy_excess`` is judged against.
    counters : the integrator's work counters (``Integrator.counters()``).
    """

    x: np.ndarray | None
    v: np.ndarray | None
    steps: int
    wall: float
    diverged: str | None = None
    diverged_step: int | None = None
    max_strain: float = 0.0
    energy_excess: float = math.nan
    energy_scale: float = math.nan
    counters: dict = field(default_factory=dict)


def study_options(cfg: ShotConfig, **fixed) -> dict:
    """The integrator options of a study that runs several methods on ``cfg``'s shot.

    The config's ``integrator`` section is validated for the method it names; the options it
    sets (in the file or by ``--set``, defaults not included) are the study's options for
    every method, ``fixed`` (settings the study imposes) on top. Each method takes the ones
    it declares (``solvers.integrators.options_for``: shared options have one meaning in
    every method); all its other options are its declared defaults, as in a shot that names
    it. E.g. ``{name: implicit_euler_newton, max_newton_iterations: 8}`` caps Newton at 8
    iterations and leaves every method's other options at their defaults.
    """
    return {**cfg.integrator.given_options(), **fixed}


def integrator_options(cfg: ShotConfig, name: str, **fixed) -> dict:
    """The options of integrator ``name`` in a study of ``cfg``'s shot (``study_options``)."""
    return options_for(name, study_options(cfg, **fixed))


def make_monitor(model: ClothModel, cfg: ShotConfig) -> StabilityMonitor | None:
    mon = cfg.monitor
    return None if mon is None else StabilityMonitor(model, mon.max_strain, mon.max_speed)


class _Power:
    """Power (W) of the forces that can add energy to the cloth: non-potential terms (wind)
    on all vertices, and the pins' reactions ``m a_p - f_p`` on moving pinned vertices."""

    def __init__(self, model: ClothModel):
        self.model = model
        self.lagged = [t for t in model.terms if not t.potential_form]
        self.moving = model.pins.moving

    @property
    def active(self) -> bool:
        return bool(self.lagged) or self.moving

    def __call__(self, x, v, t) -> float:
        m = self.model
        p = 0.0
        for term in self.lagged:
            p += float(np.sum(term.forces(x, v, t) * v))
        if self.moving:
            idx = m.pins.indices
            reaction = m.mass[idx, None] * m.pins.accelerations(t) - m.forces(x, v, t)[idx]
            p += float(np.sum(reaction * v[idx]))
        return p


def total_energy(model: ClothModel, x, v, t) -> float:
    """Kinetic plus potential energy in J."""
    return model.kinetic_energy(v) + model.potential_energy(x, t)


def energy_scale(model: ClothModel, x0, v0, work: float) -> float:
    """J: what an energy error is compared with — the initial kinetic and elastic energy,
    the weight times the mesh's size, and the external work."""
    gravity = sum(float(np.sum(np.abs(t.g))) for t in model.terms if isinstance(t, Gravity))
    extent = float(np.linalg.norm(np.ptp(model.mesh.rest, axis=0)))
    elastic = sum(s.energy(x0) for s in model.springs)
    return (model.kinetic_energy(v0) + elastic + float(np.sum(model.mass)) * gravity * extent
            + abs(work))


def run_integrator(model: ClothModel, name: str, options: dict, h: float, n_steps: int,
                   monitor: StabilityMonitor | None = None, x0=None, v0=None,
                   energy: bool = False) -> Run:
    """Step ``name`` ``n_steps`` times by ``h`` s from ``(x0, v0)`` (default rest, at rest).

    Divergence (``DivergenceError`` from ``monitor``, or a non-finite state when there is no
    monitor) ends the run and is recorded, not raised. With ``energy`` the energy balance
    (total energy change minus external work, trapezoidal in time) is tracked every step.
    """
    state = model.initial_state(0.0, x0, v0)
    x_start, v_start = state.x.copy(), state.v.copy()
    power = _Power(model) if energy else None
    work, p_old = 0.0, (power(state.x, state.v, 0.0) if power is not None and power.active
                        else 0.0)
    e0 = total_energy(model, state.x, state.v, 0.0) if energy else math.nan
    max_strain = model.max_strain(state.x)
    t0 = time.perf_counter()
    integ = make_integrator(name, model, monitor, **options)
    setup = time.perf_counter() - t0

    def after_step(k, s, _work):
        """Per step ``k`` (0-based): True ends the run on a non-finite state."""
        nonlocal work, p_old, max_strain
        if monitor is None and not (np.all(np.isfinite(s.x)) and np.all(np.isfinite(s.v))):
            return True
        if energy:
            max_strain = max(max_strain, model.max_strain(s.x))
            if power.active:
                p_new = power(s.x, s.v, s.t)
                work += 0.5 * h * (p_old + p_new)
                p_old = p_new
        return False

    with np.errstate(all="ignore"):   # a diverging run overflows on its way to the monitor
        stepped = step_frames(integ, state, h, range(n_steps), on_frame=after_step)
    diverged, at = None, None
    if stepped.divergence is not None:
        diverged, at = str(stepped.divergence), stepped.divergence.step
    elif stepped.stopped:
        diverged, at = "positions or velocities are not finite", stepped.frames - 1
    state = stepped.state
    run = Run(None if diverged else state.x, None if diverged else state.v,
              stepped.frames if diverged is None else at, setup + stepped.seconds, diverged, at,
              max_strain, counters=integ.counters())
    if energy and diverged is None:
        run.max_strain = max_strain
        run.energy_excess = total_energy(model, state.x, state.v, state.t) - e0 - work
        run.energy_scale = energy_scale(model, x_start, v_start, work)
    return run
