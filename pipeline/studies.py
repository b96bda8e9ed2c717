"""Integrator studies (issue 6): work–precision against an independent reference, and a
stability sweep over stiffness, step and extreme inputs.

Numerics only: the studies return rows (dataclasses); ``pipeline.study_report`` writes the
CSV, Markdown and PNG files and the CLI (``muslin study ...``) ties the two together.

Accuracy
--------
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

Stability
---------
``stability_study`` runs every integrator over spring stiffness × step, plus extreme cases
(hurricane wind, very light and very heavy cloth, degenerate triangles, a crumpled start, a
large initial velocity, pins pulled apart), and classifies each run with ``classify``.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from solvers.forces import SpringSet
from solvers.integrators import INTEGRATORS, make_integrator
from solvers.mesh import TriMesh
from solvers.model import ClothModel, Pins
from solvers.monitor import DivergenceError, StabilityMonitor

from .config import ConfigError, ShotConfig, load_config
from .scene import build_scene

STUDY_DIR = Path(__file__).resolve().parents[1] / "configs" / "studies"
ACCURACY_CONFIG = STUDY_DIR / "accuracy.yaml"
STABILITY_CONFIG = STUDY_DIR / "stability.yaml"

# m: errors below this are at the reference's noise floor (rtol = atol = 1e-12 over ~0.1 m)
# and are left out of the order fits.
NOISE_FLOOR = 1e-10


# --------------------------------------------------------------------------- running
@dataclass
class Run:
    """One integrator run from ``(x0, v0)`` at ``t = 0``.

    x, v : (n, 3) final state (None if the run stopped early).
    steps : steps taken; wall : s, integrator construction and stepping.
    diverged : None, or the reason the run stopped (``DivergenceError`` text or non-finite).
    diverged_step : 0-based step index that tripped, or None.
    max_strain : largest structural strain over the steps taken.
    energy_excess : J, ``E(T) - E(0) - W_ext(T)`` (see ``energy_balance``), NaN unless asked.
    energy_scale : J, the scale ``energy_excess`` is judged against.
    counters : the integrator's work counters.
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


def integrator_options(cfg: ShotConfig) -> dict:
    """The config's integrator options, for ``make_integrator`` with any method name."""
    return cfg.integrator.model_dump(exclude={"name"})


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
    gravity = sum(float(np.sum(np.abs(t.g))) for t in model.terms if hasattr(t, "g"))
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
    diverged, at = None, None
    k = 0
    with np.errstate(all="ignore"):   # a diverging run overflows on its way to the monitor
        try:
            for k in range(n_steps):
                state = integ.step(state, h)
                if monitor is None and not (np.all(np.isfinite(state.x))
                                            and np.all(np.isfinite(state.v))):
                    diverged, at = "positions or velocities are not finite", k
                    break
                if energy:
                    max_strain = max(max_strain, model.max_strain(state.x))
                    if power.active:
                        p_new = power(state.x, state.v, state.t)
                        work += 0.5 * h * (p_old + p_new)
                        p_old = p_new
        except DivergenceError as exc:
            diverged, at = str(exc), exc.step
    wall = time.perf_counter() - t0
    run = Run(None if diverged else state.x, None if diverged else state.v,
              k + 1 if diverged is None else at, wall, diverged, at, max_strain,
              counters=_counters(integ))
    if energy and diverged is None:
        run.max_strain = max_strain
        run.energy_excess = total_energy(model, state.x, state.v, state.t) - e0 - work
        run.energy_scale = energy_scale(model, x_start, v_start, work)
    return run


def _counters(integ) -> dict:
    names = ("n_steps", "n_force_evals", "n_linear_solves", "n_newton", "n_unconverged",
             "n_iterations", "n_factorizations")
    return {k: int(getattr(integ, k)) for k in names if hasattr(integ, k)}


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


def study_config(path: str | Path, overrides: Sequence[str] = (), frames: int | None = None
                 ) -> tuple[ShotConfig, list[str]]:
    """Load a study's shot with ``overrides``; ``frames`` sets the horizon (frames after the
    start frame). The strain-limit projection is switched off (it is not part of the ODE the
    reference solves); the returned notes say so when the config had it on."""
    extra = []
    if frames is not None:
        base = load_config(path, overrides)
        extra.append(f"frames.end={base.frames.start + int(frames)}")
    cfg = load_config(path, [*overrides, *extra])
    notes = []
    if cfg.integrator.strain_limit > 0:
        notes.append(f"integrator.strain_limit {cfg.integrator.strain_limit:g} switched off "
                     "(0): the projection is not part of the ODE")
        cfg = load_config(path, [*overrides, *extra, "integrator.strain_limit=0"])
    return cfg, notes


def work_precision(model: ClothModel, fps: float, frames: int, integrators: Sequence[str],
                   options: dict, substeps: Sequence[int] = (1, 2, 4, 8, 16, 32, 64),
                   repeat: int = 3, monitor: Callable[[ClothModel], object] | None = None,
                   x_ref: np.ndarray | None = None, x0=None, v0=None,
                   on_row: Callable[[AccuracyRow], None] | None = None) -> list[AccuracyRow]:
    """Error (vs ``x_ref``, default ``reference_solution``) and median wall time of every
    integrator at ``fps * s`` steps per second for each ``s`` in ``substeps``, over ``frames``
    frames from ``(x0, v0)``.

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
        run_integrator(model, name, options, 1.0 / (fps * min(substeps)), 2, None, x0, v0)
        for s in sorted(set(int(s) for s in substeps)):
            h = 1.0 / (fps * s)
            walls, run = [], None
            for _ in range(max(1, int(repeat))):
                run = run_integrator(model, name, options, h, frames * s,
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
    frame range, with the shot's integrator options and monitor (see ``work_precision``)."""
    names = list(integrators) if integrators else list(INTEGRATORS)
    model = build_scene(cfg, source).model
    frames = cfg.frames.count - 1
    horizon = frames / cfg.fps
    t0 = time.perf_counter()
    x_ref = reference_solution(model, horizon, method=reference_method, rtol=reference_tol,
                               atol=reference_tol)
    ref_wall = time.perf_counter() - t0
    rows = work_precision(model, float(cfg.fps), frames, names, integrator_options(cfg),
                          substeps, repeat, lambda m: make_monitor(m, cfg), x_ref,
                          on_row=on_row)
    ref = f"solve_ivp {reference_method}, rtol = atol = {reference_tol:g}"
    return AccuracyStudy(cfg.shot, horizon, frames, float(cfg.fps), model.n, ref, ref_wall,
                         tuple(rows), observed_orders(rows), finest_slopes(rows), tuple(notes))


# --------------------------------------------------------------------------- stability
STABLE, DIVERGED, ENERGY, STRAIN, REJECTED, FAILED = (
    "stable", "diverged", "energy growth", "strain beyond limit", "rejected", "failed")
CLASSES = (STABLE, ENERGY, STRAIN, DIVERGED, REJECTED, FAILED)

STIFFNESS = (1e1, 1e3, 1e5, 1e7)               # N/m
STEPS = (1 / 24, 1 / 100, 1 / 250, 1 / 1000)   # s
EXTREME_STIFFNESS = 1e3                        # N/m
EXTREME_STEPS = (1 / 24, 1 / 250)              # s


@dataclass(frozen=True)
class Thresholds:
    """What ``classify`` calls growth and over-stretch.

    energy : an energy excess ``E(T) - E(0) - W_ext(T)`` above this fraction of the energy
        scale (``energy_scale``) is energy growth; the exact solution has excess <= 0
        (damping only removes energy).
    strain : a structural strain above this (dimensionless, 1.0 = twice the rest length)
        at any step of a run that did not diverge is "strain beyond limit".
    blowup_strain : the monitor's strain limit during study runs: beyond it a run has
        diverged (a shot's own monitor, default 1.0, would stop at ``strain`` already; the
        study runs on to tell over-stretched cloth from blown-up numbers).
    """

    energy: float = 0.1
    strain: float = 1.0
    blowup_strain: float = 10.0


def classify(run: Run, thresholds: Thresholds = Thresholds()) -> tuple[str, str]:
    """``(class, detail)`` of a finished run: diverged, energy growth, strain beyond limit,
    or stable (the first that applies)."""
    if run.diverged is not None:
        return DIVERGED, f"step {run.diverged_step}: {run.diverged}"
    if not (math.isfinite(run.energy_excess) and math.isfinite(run.max_strain)):
        return DIVERGED, "non-finite energy or strain"
    ratio = run.energy_excess / run.energy_scale if run.energy_scale > 0 else 0.0
    if ratio > thresholds.energy:
        return ENERGY, (f"energy gained {run.energy_excess:.3g} J beyond the external work "
                        f"({ratio:.2g} x the energy scale {run.energy_scale:.3g} J)")
    if run.max_strain > thresholds.strain:
        return STRAIN, f"max strain {run.max_strain:.3g} > {thresholds.strain:g}"
    return STABLE, f"energy excess {ratio:+.2g} of scale, max strain {run.max_strain:.3g}"


@dataclass(frozen=True)
class StabilityRow:
    """One stability run. ``stiffness`` N/m (NaN for cases that keep the config's), ``dt`` s,
    ``wall`` s; ``step`` the step that diverged (or None)."""

    case: str
    integrator: str
    stiffness: float
    dt: float
    status: str
    detail: str
    wall: float
    steps: int
    step: int | None
    max_strain: float
    energy_ratio: float


@dataclass(frozen=True)
class Case:
    """A stability case: config overrides, and optionally a change of the built model or of
    the initial state. ``prepare(model, cfg, rng) -> (model, x0, v0)``; ``mesh_file`` writes a
    mesh into a folder and returns the overrides that use it."""

    name: str
    overrides: tuple[str, ...] = ()
    prepare: Callable | None = None
    mesh_file: Callable[[Path], tuple[str, ...]] | None = None
    description: str = ""


def _spring_overrides(k: float) -> tuple[str, ...]:
    """Structural and shear springs of stiffness k N/m, bending k/10 (damping kept)."""
    base = "garments.0.material.springs"
    return (f"{base}.structural.stiffness={k:g}", f"{base}.shear.stiffness={k:g}",
            f"{base}.bend.stiffness={k / 10:g}")


def _grid_rows(cfg: ShotConfig) -> tuple[int, int]:
    grid = cfg.garments[0].grid
    if grid is None or len(cfg.garments) != 1:
        raise ValueError("this case needs a shot of one grid garment")
    return grid.resolution


def with_rest(model: ClothModel, rest: np.ndarray) -> ClothModel:
    """The model with a new rest shape: spring rest lengths from ``rest``, masses, pins and
    the other terms kept. Raises ValueError where the solver rejects the shape."""
    mesh = model.mesh
    new_mesh = TriMesh(rest, mesh.triangles, mesh.quads, mesh.uvs, mesh.grid_shape)
    terms = []
    for term in model.terms:
        if isinstance(term, SpringSet):
            l0 = np.linalg.norm(rest[term.edges[:, 0]] - rest[term.edges[:, 1]], axis=1)
            term = SpringSet(term.name, term.edges, l0, term.ks, term.kd, term.n)
        terms.append(term)
    # the pins' rest rows move with the shape
    return ClothModel(new_mesh, model.mass, tuple(terms), Pins(rest, model.pins.groups))


def _collapsed_row(model, cfg, rng):
    """Row 1 of the grid moved onto row 0: coincident vertices, zero-area triangles."""
    nx, _ = _grid_rows(cfg)
    rest = model.mesh.rest.copy()
    rest[nx:2 * nx] = rest[:nx]
    return with_rest(model, rest), None, None


def _sliver(model, cfg, rng):
    """Vertex (i+1, j+1) of a middle cell moved onto the midpoint of (i, j)-(i+1, j): the cell's
    triangle (v00, v10, v11) has zero area though no two vertices coincide."""
    nx, ny = _grid_rows(cfg)
    rest = model.mesh.rest.copy()
    v00 = (ny // 2) * nx + nx // 2 - 1
    rest[v00 + nx + 1] = 0.5 * (rest[v00] + rest[v00 + 1])
    return with_rest(model, rest), None, None


def _crumpled(model, cfg, rng):
    """Rest positions perturbed by up to 0.4 of the spring spacing in every direction."""
    l0 = min(float(np.min(s.l0)) for s in model.springs)
    x0 = model.mesh.rest + rng.uniform(-0.4, 0.4, model.mesh.rest.shape) * l0
    return model, x0, None


def _fast(model, cfg, rng):
    """Every vertex starts at 20 m/s along the sheet's mean normal (pins still held)."""
    x, t = model.mesh.rest, model.mesh.triangles
    normal = np.cross(x[t[:, 1]] - x[t[:, 0]], x[t[:, 2]] - x[t[:, 0]]).sum(axis=0)
    v0 = np.tile(20.0 * normal / np.linalg.norm(normal), (model.n, 1))
    return model, None, v0


def _obj_with_collapsed_row(folder: Path) -> tuple[str, ...]:
    """A 5 × 5 grid OBJ (0.5 m) whose second row sits on the first: zero-area quads."""
    n = 5
    u = np.linspace(0.0, 0.5, n)
    rows = np.concatenate([[0.0], u[1:]])
    rows[1] = 0.0
    verts = "".join(f"v {a:.6f} {b:.6f} 1.0\n" for b in rows for a in u)
    faces = "".join(f"f {j * n + i + 1} {j * n + i + 2} {(j + 1) * n + i + 2} "
                    f"{(j + 1) * n + i + 1}\n" for j in range(n - 1) for i in range(n - 1))
    path = folder / "collapsed_row.obj"
    path.write_text(verts + faces)
    return (f"garments.0.mesh={{path: '{path}'}}", "garments.0.grid=null",
            "garments.0.pins=[{indices: [20, 24]}]")


def extreme_cases(cfg: ShotConfig) -> tuple[Case, ...]:
    """The extreme inputs of the stability study, for a one-garment grid shot."""
    size = cfg.garments[0].grid.size if cfg.garments[0].grid is not None else (1.0, 1.0)
    w = float(size[0])
    fps, start = cfg.fps, cfg.frames.start
    # pins at the grid's two y_min corners, moved apart along x to 3x the rest distance
    end_frame = start + 0.5 * fps
    pulled = (f"garments.0.pins=[{{corner: [x_min, y_min], motion: {{translate: {{keys: "
              f"[[{start}, [0, 0, 0]], [{end_frame:g}, [{-w:g}, 0, 0]]], interpolation: "
              f"smooth}}}}}}, {{corner: [x_max, y_min], motion: {{translate: {{keys: "
              f"[[{start}, [0, 0, 0]], [{end_frame:g}, [{w:g}, 0, 0]]], interpolation: "
              f"smooth}}}}}}]")
    return (
        Case("hurricane wind", ("wind={direction: [0.2, 0.3, 1.0], speed: 50.0, drag: 0.5}",),
             description="50 m/s wind through the sheet"),
        Case("very light", ("garments.0.material.density=0.001",),
             description="1 g/m² cloth"),
        Case("very heavy", ("garments.0.material.density=2.0",),
             description="2 kg/m² cloth"),
        Case("degenerate: collapsed row", prepare=_collapsed_row,
             description="grid row 1 moved onto row 0 (coincident vertices)"),
        Case("degenerate: sliver", prepare=_sliver,
             description="a zero-area triangle without coincident vertices"),
        Case("degenerate: OBJ", mesh_file=_obj_with_collapsed_row,
             description="an OBJ with a collapsed row, through the mesh loader"),
        Case("crumpled", prepare=_crumpled,
             description="rest positions perturbed by ±0.4 spacing"),
        Case("fast start", prepare=_fast, description="20 m/s initial velocity"),
        Case("pins pulled 3x", (pulled,),
             description="the two pinned corners moved apart to 3x their rest distance in "
                         "0.5 s"),
    )


def _material_overrides(cfg: ShotConfig) -> None:
    if cfg.garments[0].material.springs is None:
        raise ConfigError("<study>", None, "garments.0.material.springs",
                          "the stability sweep sets spring stiffness: the first garment "
                          "needs an explicit springs material")


def stability_study(path: str | Path = STABILITY_CONFIG, overrides: Sequence[str] = (),
                    integrators: Sequence[str] | None = None,
                    stiffness: Sequence[float] = STIFFNESS, steps: Sequence[float] = STEPS,
                    extreme_steps: Sequence[float] = EXTREME_STEPS,
                    extreme_stiffness: float = EXTREME_STIFFNESS, horizon: float = 0.5,
                    cases: Sequence[str] | None = None, thresholds: Thresholds = Thresholds(),
                    seed: int = 0, on_row: Callable[[StabilityRow], None] | None = None
                    ) -> list[StabilityRow]:
    """Classify every integrator over ``stiffness`` × ``steps`` and over the extreme cases
    (at ``extreme_stiffness`` and ``extreme_steps``), each run over ``horizon`` s of sim time.

    The shot's integrator options (strain limit included) and monitor are used as a
    production shot would use them. ``cases`` selects extreme cases by name (default all,
    ``()`` none).
    """
    base = load_config(path, overrides)
    _material_overrides(base)
    names = list(integrators) if integrators else list(INTEGRATORS)
    rows: list[StabilityRow] = []

    def emit(row):
        rows.append(row)
        if on_row is not None:
            on_row(row)

    for k in stiffness:
        cfg = load_config(path, [*overrides, *_spring_overrides(k)])
        model = build_scene(cfg, str(path)).model
        for name in names:
            for h in steps:
                emit(_stability_run("sweep", model, cfg, name, k, h, horizon, None, None,
                                    thresholds))
    chosen = extreme_cases(base)
    if cases is not None:
        chosen = tuple(c for c in chosen if c.name in cases)
    with tempfile.TemporaryDirectory(prefix="muslin_study_") as tmp:
        for case in chosen:
            extra = case.mesh_file(Path(tmp)) if case.mesh_file is not None else ()
            rng = np.random.default_rng(seed)
            try:
                cfg = load_config(path, [*overrides, *_spring_overrides(extreme_stiffness),
                                         *case.overrides, *extra])
                model = build_scene(cfg, str(path)).model
                x0 = v0 = None
                if case.prepare is not None:
                    model, x0, v0 = case.prepare(model, cfg, rng)
            except ConfigError as exc:
                message = _rejection(exc.errors[0].key_path, exc.errors[0].message)
            except ValueError as exc:
                message = _rejection("", str(exc))
            else:
                message = None
            if message is not None:
                message = message.replace(f"{tmp}/", "")   # the temporary folder is noise
                for name in names:
                    emit(StabilityRow(case.name, name, extreme_stiffness, math.nan,
                                      f"{REJECTED}: {message}", message, 0.0, 0, None,
                                      math.nan, math.nan))
                continue
            for name in names:
                for h in extreme_steps:
                    emit(_stability_run(case.name, model, cfg, name, extreme_stiffness, h,
                                        horizon, x0, v0, thresholds))
    return rows


def _rejection(where: str, message: str) -> str:
    text = " ".join(message.split())
    return f"{where}: {text}" if where else text


def _stability_run(case, model, cfg, name, k, h, horizon, x0, v0, thresholds) -> StabilityRow:
    n_steps = max(1, int(round(horizon / h)))
    max_speed = cfg.monitor.max_speed if cfg.monitor is not None else 100.0
    monitor = StabilityMonitor(model, thresholds.blowup_strain, max_speed)
    try:
        run = run_integrator(model, name, integrator_options(cfg), h, n_steps, monitor,
                             x0, v0, energy=True)
    except (RuntimeError, ArithmeticError, np.linalg.LinAlgError, ValueError) as exc:
        # a solver that fails outright (singular matrix, ...) is reported, not a crash
        message = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
        return StabilityRow(case, name, k, h, FAILED, message, 0.0, 0, None, math.nan,
                            math.nan)
    status, detail = classify(run, thresholds)
    ratio = (run.energy_excess / run.energy_scale
             if math.isfinite(run.energy_excess) and run.energy_scale > 0 else math.nan)
    return StabilityRow(case, name, k, h, status, detail, run.wall, run.steps,
                        run.diverged_step, run.max_strain if run.diverged is None else math.nan,
                        ratio)


def quick_settings() -> dict:
    """The small sweep of ``--quick`` (tests, smoke runs): two stiffnesses, two steps, a
    0.1 s horizon."""
    return dict(stiffness=(1e1, 1e7), steps=(1 / 24, 1 / 1000), extreme_steps=(1 / 100,),
                horizon=0.1)


__all__ = ["AccuracyRow", "AccuracyStudy", "StabilityRow", "Thresholds", "accuracy_study",
           "classify", "finest_slopes", "fit_order", "observed_orders", "reference_solution",
           "run_integrator", "stability_study", "study_config", "with_rest", "work_precision"]
