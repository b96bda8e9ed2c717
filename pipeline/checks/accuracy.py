"""Work–precision study: every integrator against an independent reference.

``accuracy_study`` runs every integrator of ``INTEGRATORS`` (a newly registered one appears
by itself) at a ladder of substeps per frame over a short horizon and compares the final
frame with ``reference_solution``: SciPy's ``solve_ivp`` (DOP853 by default, rtol = atol =
1e-12) on the first-order system ``y = (x, v)`` of the *free* vertices with the same
``model.forces``. Pinned rows are not state: at every evaluation they are set from the
prescribed motion, ``x = pins.positions(t)``, ``v = pins.velocities(t)`` — the same ODE as
integrating them with derivatives ``(pins.velocities, pins.accelerations)``, without the
finite-difference acceleration. The observed order is the least-squares slope of
``log(rms error)`` against ``log(h)`` over the points that neither diverged nor sit at the
reference's noise floor.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from pipeline.checks.study_runs import make_monitor, run_integrator, study_options
from pipeline.config import ShotConfig, load_config
from pipeline.scene.build import build_scene
from solvers.integrators import INTEGRATORS, options_for
from solvers.model import ClothModel

# the studies' default shots, relative to the project folder
STUDY_SUBDIR = Path("configs") / "studies"
ACCURACY_CONFIG = STUDY_SUBDIR / "accuracy.yaml"

# m: errors below this are at the reference's noise floor (rtol = atol = 1e-12 over ~0.1 m)
# and are left out of the order fits.
NOISE_FLOOR = 1e-10


# --------------------------------------------------------------------------- reference
def reference_solution(model: ClothModel, t_end: float, x0=None, v0=None,
                       method: str = "DOP853", rtol: float = 1e-12,
                       atol: float = 1e-12) -> np.ndarray:
    """Positions (n, 3) in m at ``t_end`` by ``scipy.integrate.solve_ivp``, independent of
    ``solvers.integrators``: ``y = (x_F, v_F)`` of the free vertices, ``y' = (v_F, f_F / m_F)``
    with the pinned rows of ``x`` and ``v`` prescribed at every evaluation.

    Raises RuntimeError if the solver fails.
    """
    state = model.initial_state(0.0, x0, v0)
    free, pins = model.free, model.pins
    n_free = int(free.sum())
    inv_m = 1.0 / model.mass[free, None]
    x, v = state.x.copy(), state.v.copy()

    def rhs(t, y):
        x[free] = y[:3 * n_free].reshape(-1, 3)
        v[free] = y[3 * n_free:].reshape(-1, 3)
        if len(pins):
            x[pins.indices] = pins.positions(t)
            v[pins.indices] = pins.velocities(t)
        a = model.forces(x, v, t)[free] * inv_m
        return np.concatenate([v[free].ravel(), a.ravel()])

    y0 = np.concatenate([state.x[free].ravel(), state.v[free].ravel()])
    sol = solve_ivp(rhs, (0.0, float(t_end)), y0, method=method, rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(f"reference solver {method} failed: {sol.message}")
    out = state.x.copy()
    out[free] = sol.y[:3 * n_free, -1].reshape(-1, 3)
    if len(pins):
        out[pins.indices] = pins.positions(t_end)
    return out


# --------------------------------------------------------------------------- accuracy
@dataclass(frozen=True)
class AccuracyRow:
    """One integrator at one step: errors at the final frame in m, wall time in s (median)."""

    integrator: str
    substeps: int
    dt: float
    steps: int
    wall: float
    rms_error: float
    max_error: float
    diverged: str | None
    force_evals: int
    linear_solves: int

    @property
    def ok(self) -> bool:
        return self.diverged is None and math.isfinite(self.rms_error)


@dataclass(frozen=True)
class AccuracyStudy:
    shot: str
    horizon: float            # s
    frames: int
    fps: float
    vertices: int
    reference: str            # method and tolerances
    reference_wall: float     # s
    rows: tuple[AccuracyRow, ...]
    orders: dict[str, float]  # observed order per integrator (NaN: fewer than 2 points)
    finest: dict[str, float]  # slope between the two finest valid points (NaN: fewer)
    notes: tuple[str, ...] = ()

    def declared(self, name: str) -> int:
        return INTEGRATORS[name].order


def fit_order(dt: Sequence[float], err: Sequence[float]) -> float:
    """Least-squares slope of ``log err`` against ``log dt`` (NaN with fewer than 2 points)."""
    dt, err = np.asarray(dt, float), np.asarray(err, float)
    if len(dt) < 2 or len(np.unique(dt)) < 2:
        return math.nan
    return float(np.polyfit(np.log(dt), np.log(err), 1)[0])


def observed_orders(rows: Sequence[AccuracyRow], floor: float = NOISE_FLOOR) -> dict:
    """Observed order per integrator over its non-diverged points above ``floor`` (m)."""
    out = {}
    for name in dict.fromkeys(r.integrator for r in rows):
        pts = _valid_points(rows, name, floor)
        out[name] = fit_order(*zip(*pts)) if len(pts) >= 2 else math.nan
    return out


def _valid_points(rows, name, floor):
    return [(r.dt, r.rms_error) for r in rows
            if r.integrator == name and r.ok and r.rms_error > floor]


def finest_slopes(rows: Sequence[AccuracyRow], floor: float = NOISE_FLOOR) -> dict:
    """Slope of log error against log dt between each integrator's two finest valid points:
    the asymptotic order, where the fit over all points also sees the coarse steps."""
    out = {}
    for name in dict.fromkeys(r.integrator for r in rows):
        pts = sorted(_valid_points(rows, name, floor))[:2]
        out[name] = fit_order(*zip(*pts)) if len(pts) == 2 else math.nan
    return out


# what the study sets for every method that takes it: the strain-limit projection is not part
# of the ODE the reference solves
ODE_OPTIONS = {"strain_limit": 0.0}


def study_config(path: str | Path, overrides: Sequence[str] = (), frames: int | None = None
                 ) -> ShotConfig:
    """Load a study's shot with ``overrides``; ``frames`` sets the horizon (frames after the
    start frame)."""
    extra = []
    if frames is not None:
        base = load_config(path, overrides)
        extra.append(f"frames.end={base.frames.start + int(frames)}")
    return load_config(path, [*overrides, *extra])


def work_precision(model: ClothModel, fps: float, frames: int, integrators: Sequence[str],
                   options: dict, substeps: Sequence[int] = (1, 2, 4, 8, 16, 32, 64),
                   repeat: int = 3, monitor: Callable[[ClothModel], object] | None = None,
                   x_ref: np.ndarray | None = None, x0=None, v0=None,
                   on_row: Callable[[AccuracyRow], None] | None = None) -> list[AccuracyRow]:
    """Error (vs ``x_ref``, default ``reference_solution``) and median wall time of every
    integrator at ``fps * s`` steps per second for each ``s`` in ``substeps``, over ``frames``
    frames from ``(x0, v0)``. ``options`` is one set of integrator options for all of them:
    each method takes the ones it declares (``solvers.integrators.options_for``).

    Each integrator first takes two untimed steps, so that one-off costs (numba compilation,
    loading PARDISO) do not land in the first timing. ``monitor(model)`` makes a fresh monitor
    per run (None: only non-finite states count as divergence).
    """
    unknown = [n for n in integrators if n not in INTEGRATORS]
    if unknown:
        raise ValueError(f"unknown integrator(s) {unknown}; expected some of "
                         f"{sorted(INTEGRATORS)}")
    horizon = frames / fps
    if x_ref is None:
        x_ref = reference_solution(model, horizon, x0, v0)
    rows = []
    for name in integrators:
        own = options_for(name, options)
        run_integrator(model, name, own, 1.0 / (fps * min(substeps)), 2, None, x0, v0)
        for s in sorted(set(int(s) for s in substeps)):
            h = 1.0 / (fps * s)
            walls, run = [], None
            for _ in range(max(1, int(repeat))):
                run = run_integrator(model, name, own, h, frames * s,
                                     monitor(model) if monitor is not None else None, x0, v0)
                walls.append(run.wall)
                if run.diverged:
                    break
            if run.diverged is None and not np.all(np.isfinite(run.x)):
                run.diverged = "positions are not finite"
            if run.diverged is None:
                d = np.linalg.norm(run.x - x_ref, axis=1)
                rms, mx = float(np.sqrt(np.mean(d**2))), float(np.max(d))
            else:
                rms = mx = math.nan
            row = AccuracyRow(name, s, h, run.steps, float(np.median(walls)), rms, mx,
                              run.diverged, run.counters.get("n_force_evals", 0),
                              run.counters.get("n_linear_solves", 0))
            rows.append(row)
            if on_row is not None:
                on_row(row)
    return rows


def accuracy_study(cfg: ShotConfig, integrators: Sequence[str] | None = None,
                   substeps: Sequence[int] = (1, 2, 4, 8, 16, 32, 64), repeat: int = 3,
                   reference_method: str = "DOP853", reference_tol: float = 1e-12,
                   notes: Sequence[str] = (), source: str = "<config>",
                   on_row: Callable[[AccuracyRow], None] | None = None) -> AccuracyStudy:
    """Work–precision of ``integrators`` (default: all registered) on ``cfg``'s shot over its
    frame range, with the shot's monitor and each method's options as the stability study
    chooses them (``study_runs.study_options``), ``ODE_OPTIONS`` on top; a note names the
    methods whose strain limit that switches off."""
    names = list(integrators) if integrators else list(INTEGRATORS)
    given = study_options(cfg)
    limited = [n for n in names if (limit := INTEGRATORS[n].options.get("strain_limit"))
               and options_for(n, given).get("strain_limit", limit.default) > 0]
    options = {**given, **ODE_OPTIONS}
    if limited:
        notes = [*notes, f"integrator.strain_limit switched off (0) for {', '.join(limited)}: "
                 "the projection is not part of the ODE"]
    model = build_scene(cfg, source).model
    frames = cfg.frames.count - 1
    horizon = frames / cfg.fps
    t0 = time.perf_counter()
    x_ref = reference_solution(model, horizon, method=reference_method, rtol=reference_tol,
                               atol=reference_tol)
    ref_wall = time.perf_counter() - t0
    rows = work_precision(model, float(cfg.fps), frames, names, options,
                          substeps, repeat, lambda m: make_monitor(m, cfg), x_ref,
                          on_row=on_row)
    ref = f"solve_ivp {reference_method}, rtol = atol = {reference_tol:g}"
    return AccuracyStudy(cfg.shot, horizon, frames, float(cfg.fps), model.n, ref, ref_wall,
                         tuple(rows), observed_orders(rows), finest_slopes(rows), tuple(notes))
