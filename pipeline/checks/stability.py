"""Stability sweep of every integrator.

``stability_study`` runs every integrator over spring stiffness × step, plus extreme cases
(hurricane wind, very light and very heavy cloth, degenerate triangles, a crumpled start, a
large initial velocity, pins pulled apart), and classifies each run with ``classify``.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.checks.accuracy import STUDY_SUBDIR
from pipeline.checks.study_runs import Run, integrator_options, run_integrator
from pipeline.config import ConfigError, ShotConfig, load_config
from pipeline.scene.build import build_scene
from solvers.forces import SpringSet
from solvers.integrators import INTEGRATORS
from solvers.mesh import TriMesh
from solvers.model import ClothModel, Pins
from solvers.monitor import StabilityMonitor

STABILITY_CONFIG = STUDY_SUBDIR / "stability.yaml"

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
            term = SpringSet(term.name, term.edges, l0, term.ks, term.kd, term.n,
                             limit_strain=term.limit_strain)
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


def extreme_cases(cfg: ShotConfig, horizon: float = 0.5) -> tuple[Case, ...]:
    """The extreme inputs of the stability study, for a one-garment grid shot run for
    ``horizon`` s (the pins are pulled apart over it)."""
    size = cfg.garments[0].grid.size if cfg.garments[0].grid is not None else (1.0, 1.0)
    w = float(size[0])
    fps, start = cfg.fps, cfg.frames.start
    # pins at the grid's two y_min corners, moved apart along x to 3x the rest distance by
    # the end of the run (at a fixed 0.5 s, --quick's 0.1 s pulled them to 1.2x)
    end_frame = start + horizon * fps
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
                         f"{horizon:g} s"),
    )


def _material_overrides(cfg: ShotConfig) -> None:
    if cfg.garments[0].material.springs is None:
        raise ConfigError("<study>", None, "garments.0.material.springs",
                          "the stability sweep sets spring stiffness: the first garment "
                          "needs an explicit springs material")


def stability_study(path: str | Path, overrides: Sequence[str] = (),
                    integrators: Sequence[str] | None = None,
                    stiffness: Sequence[float] = STIFFNESS, steps: Sequence[float] = STEPS,
                    extreme_steps: Sequence[float] = EXTREME_STEPS,
                    extreme_stiffness: float = EXTREME_STIFFNESS, horizon: float = 0.5,
                    cases: Sequence[str] | None = None, thresholds: Thresholds = Thresholds(),
                    seed: int = 0, on_row: Callable[[StabilityRow], None] | None = None
                    ) -> list[StabilityRow]:
    """Classify every integrator over ``stiffness`` × ``steps`` and over the extreme cases
    (at ``extreme_stiffness`` and ``extreme_steps``), each run over ``horizon`` s of sim time.

    Every method runs with its production options, the defaults a shot naming it gets
    (strain limit included), except where the config's ``integrator`` section sets an option
    (``study_runs.study_options``: ``max_newton_iterations: 8`` in the default config), and
    with the shot's monitor. ``cases`` selects extreme cases by name (default all, ``()``
    none).
    """
    base = load_config(path, overrides)
    _material_overrides(base)
    names = list(integrators) if integrators else list(INTEGRATORS)
    rows: list[StabilityRow] = []

    def emit(row):
        rows.append(row)
        if on_row is not None:
            on_row(row)

    warmed: set[str] = set()
    for k in stiffness:
        cfg = load_config(path, [*overrides, *_spring_overrides(k)])
        model = build_scene(cfg, str(path)).model
        for name in names:
            if name not in warmed:   # compiling and loading, untimed (it was the first cell's)
                warmed.add(name)
                _warm_up(model, cfg, name, steps[0] if steps else 1 / 24)
            for h in steps:
                emit(_stability_run("sweep", model, cfg, name, k, h, horizon, None, None,
                                    thresholds))
    chosen = extreme_cases(base, horizon)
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


def _warm_up(model, cfg, name, h) -> None:
    """Two untimed steps of ``name`` (its kernels compiled and its libraries loaded before
    the first timed run, as ``accuracy.work_precision`` does); a failure is left to the
    timed runs to report."""
    try:
        run_integrator(model, name, integrator_options(cfg, name), h, 2,
                       StabilityMonitor(model, 1e9, 1e9))
    except Exception:   # noqa: BLE001 - the timed run reports it
        pass


def _rejection(where: str, message: str) -> str:
    text = " ".join(message.split())
    return f"{where}: {text}" if where else text


def _stability_run(case, model, cfg, name, k, h, horizon, x0, v0, thresholds) -> StabilityRow:
    n_steps = max(1, int(round(horizon / h)))
    max_speed = cfg.monitor.max_speed if cfg.monitor is not None else 100.0
    monitor = StabilityMonitor(model, thresholds.blowup_strain, max_speed)
    options = integrator_options(cfg, name)
    try:
        run = run_integrator(model, name, options, h, n_steps, monitor, x0, v0, energy=True)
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


__all__ = [
    "StabilityRow",
    "Thresholds",
    "classify",
    "stability_study",
    "with_rest",
]
