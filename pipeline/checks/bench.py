"""Benchmark of the integrators and linear solvers on the reference sheet.

The sheet: 1 m × 1 m grid in the xy plane at z = 1 m, vertices 0 and nx-1 (the corners of
the y_min edge) pinned, structural / shear / bend springs of 1000 / 1000 / 100 N/m with
0.001 N·s/m damping, 0.1 kg in all (lumped from an area density of 0.1 kg/m²), gravity,
one step per frame at dt = 1/24 s. Built directly from ``solvers`` objects, no config.

For every integrator (implicit ones once per available linear solver) it reports ms per
frame, for ``backward_euler`` the split of a step into assembly (Jacobians, system matrix
and its free block) and linear solve, and the RMS deviation (m) from ``implicit_euler_newton``
converged to ``REFERENCE_TOLERANCE`` at the same step: of the final frame and the largest
over the shot, with its frame. The second matters because the
sheet is still swinging at the end: a method can land near the reference's last frame after
a very different fall (projective at 10 iterations falls in slow motion, see README). Explicit
methods diverge at this step; a StabilityMonitor is attached to every run and a divergence is
reported as "diverged" with its frame.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np

from pipeline.checks.truth import rms
from pipeline.io.atomic import atomic_path
from pipeline.run.stepping import Stepped, step_frames
from solvers.forces import Gravity, SpringSet
from solvers.integrators import INTEGRATORS, make_integrator
from solvers.linear import LINEAR_SOLVERS, pardiso_available
from solvers.mesh import grid, grid_springs, lumped_masses
from solvers.model import ClothModel, PinGroup, Pins
from solvers.monitor import StabilityMonitor

DT = 1.0 / 24.0                      # s
STIFFNESS = {"structural": 1000.0, "shear": 1000.0, "bend": 100.0}   # N/m
DAMPING = 0.001                      # N·s/m
DENSITY = 0.1                        # kg/m² (0.1 kg for the 1 m² sheet)
GRAVITY = (0.0, 0.0, -9.81)          # m/s²
# Newton on the definite Jacobian converges linearly (17 / 29 / 50 iterations a step at 1e-5 /
# 1e-6 / 1e-7 on the 33² sheet). Measured there over the full 120 frames, the final frame at
# 1e-5 sits 0.35 mm from the 1e-7 one (1e-6: 0.21 mm), far below the deviations the methods
# under test show; at 65², 1e-6 took 21 min on a loaded machine, so 1e-5 it is.
REFERENCE_TOLERANCE = 1e-5
REFERENCE_MAX_ITERATIONS = 100

last_warm_up_seconds = 0.0   # of the last run_bench: kernel compile or cache load, libraries

COLUMNS = ("size", "n_vertices", "integrator", "linear_solver", "options", "status", "frames",
           "ms_per_frame", "assembly_ms", "solve_ms", "rms_deviation_m", "max_rms_deviation_m",
           "worst_frame", "max_strain",
           "n_factorizations", "note")


def reference_sheet(resolution: int, stiffness: float | None = None) -> ClothModel:
    """The benchmark sheet at ``resolution × resolution`` vertices; ``stiffness`` (N/m) sets
    the structural and shear springs (bend at a tenth of it), default ``STIFFNESS``."""
    nx = int(resolution)
    scale = 1.0 if stiffness is None else float(stiffness) / STIFFNESS["structural"]
    mesh = grid((1.0, 1.0), (nx, nx), origin=(0.0, 0.0, 1.0), plane="xy")
    mass = lumped_masses(mesh, DENSITY)
    springs = grid_springs(nx, nx)
    terms = [SpringSet.at_rest(name, springs[name], mesh.rest, k * scale, DAMPING,
                               limit_strain=name == "structural")
             for name, k in STIFFNESS.items()]
    terms.append(Gravity(mass, GRAVITY))
    pins = Pins(mesh.rest, [PinGroup(np.array([0, nx - 1]))])
    return ClothModel(mesh, mass, tuple(terms), pins)


def available_linear_solvers() -> list[str]:
    return [name for name in LINEAR_SOLVERS if name != "pardiso" or pardiso_available()]


class _Timer:
    """Wraps methods of one object (instance attributes, the class is untouched) and sums
    their wall time."""

    def __init__(self, obj, names):
        self.total = 0.0
        for name in names:
            fn = getattr(obj, name)
            setattr(obj, name, self._wrap(fn))

    def _wrap(self, fn):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.total += time.perf_counter() - t0
        return timed


def _simulate(model, integ, frames, record=None) -> Stepped:
    """Run ``frames`` steps of ``DT`` from the sheet's initial state (``Stepped.seconds``:
    the time in the steps only). ``record``, a list, gets the positions of every frame from
    the initial one."""
    state = model.initial_state()
    if record is None:
        return step_frames(integ, state, DT, range(1, frames + 1))
    record.append(state.x.copy())
    return step_frames(integ, state, DT, range(1, frames + 1),
                       on_frame=lambda _frame, s, _work: record.append(s.x.copy()))


def reference_trajectory(resolution: int, frames: int, cache_dir: Path | None = None):
    """Positions (frames + 1, n, 3) of converged implicit Euler (Newton) at every frame from
    the initial one, cached as .npy in ``cache_dir`` (written atomically)."""
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"trajectory_{resolution}_{frames}_{REFERENCE_TOLERANCE:g}.npy"
        if path.is_file():
            return np.load(path)
    model = reference_sheet(resolution)
    integ = make_integrator("implicit_euler_newton", model, linear_solver="auto",
                            newton_tolerance=REFERENCE_TOLERANCE,
                            max_newton_iterations=REFERENCE_MAX_ITERATIONS, strain_limit=0.0)
    record: list[np.ndarray] = []
    run = _simulate(model, integ, frames, record)
    if run.divergence is not None:
        raise run.divergence
    traj = np.array(record)
    if path is not None:
        with atomic_path(path) as tmp:
            np.save(tmp, traj)
    return traj


def reference_positions(resolution: int, frames: int, cache_dir: Path | None = None):
    """Final positions (n, 3) of the reference trajectory."""
    return reference_trajectory(resolution, frames, cache_dir)[-1]


def rms_deviations(positions, reference) -> np.ndarray:
    """RMS over the vertices of the distance (m) between two stacks of frames (k, n, 3)."""
    return rms(np.asarray(positions) - np.asarray(reference))


def _runs(integrators, linear_solvers, projective_iterations=(10,), newton_iterations=()):
    """(integrator, linear solver or None, extra options) of every run. ``newton_iterations``:
    ``implicit_euler_newton`` runs with exactly that many Newton iterations a step (tolerance
    0) instead of one run at its default tolerance."""
    for name in integrators:
        cls = INTEGRATORS[name]
        if name == "implicit_euler_newton" and newton_iterations:
            for ls in linear_solvers:
                for k in newton_iterations:
                    yield name, ls, {"max_newton_iterations": int(k), "newton_tolerance": 0.0}
        elif "linear_solver" in cls.options:
            for ls in linear_solvers:
                yield name, ls, {}
        elif name == "projective":
            for k in projective_iterations:
                yield name, None, {"iterations": int(k)}
        else:
            yield name, None, {}


def _options(ls, extra, strain_limit):
    """The options of one run: ``extra`` and, for the methods that solve linear systems
    (``ls`` not None: the linearized and Newton implicit ones), the linear solver and
    ``strain_limit``. Projective keeps its declared default (no limiter), as in a shot."""
    opts = dict(extra)
    if ls is not None:
        opts.update(linear_solver=ls, strain_limit=strain_limit)
    return opts


def _warm_up(integrators, linear_solvers):
    """Two steps of each run on a 5 × 5 sheet, so that loading compiled kernels (numba's
    on-disk cache; compiling on a fresh install) and solver libraries is not timed. Returns
    the seconds it took."""
    t0 = time.perf_counter()
    model = reference_sheet(5)
    for name, ls, opts in _runs(integrators, linear_solvers):
        if ls is not None:
            opts = {**opts, "linear_solver": ls}
        integ = make_integrator(name, model, **opts)
        _simulate(model, integ, 2)
    return time.perf_counter() - t0


def kernel_report() -> str:
    """How the compiled kernels were obtained in this process: loaded from numba's on-disk
    cache, or compiled (first run of a fresh install, or after a source change)."""
    from solvers import kernels

    status = kernels.kernel_status()
    if status["off"]:
        return f"compiled kernels: off ({status['off']})"
    parts = [f"loaded from the disk cache: {', '.join(status['loaded']) or '-'}"]
    if status["compiled"]:
        parts.append(f"compiled now (cached for next time): {', '.join(status['compiled'])}")
    return "compiled kernels " + "; ".join(parts)


def run_bench(sizes=(33, 65, 129), integrators=None, linear_solvers=None, frames=120,
              out_csv: Path | None = None, reference: bool = True,
              cache_dir: Path | None = None, progress=None,
              strain_limit: float = 0.1, projective_iterations=(10,),
              newton_iterations=()) -> list[dict]:
    """Benchmark rows (one dict per size × integrator × linear solver, keys ``COLUMNS``).

    ``integrators`` default to all registered, ``linear_solvers`` to all available.
    ``reference=False`` skips the Newton reference (its rows get no RMS deviation): at 129²
    it takes minutes. ``cache_dir`` keeps references between runs. ``progress`` is called
    with each row as it is done. ``strain_limit`` is passed to the implicit integrators that
    solve linear systems (``_options``), as a shot config does by default (0.1): without it the
    first linearized steps from the flat sheet overstretch the springs at 65² and beyond and
    the monitor stops the run; projective runs without a limiter, its default.
    ``projective_iterations``: one ``projective`` run per iteration count (its work–precision
    trade-off). ``newton_iterations``: one ``implicit_euler_newton`` run per count of Newton
    iterations a step (how converged a step must be to track the reference).
    """
    integrators = list(integrators or INTEGRATORS)
    unknown = [n for n in integrators if n not in INTEGRATORS]
    if unknown:
        raise ValueError(f"unknown integrator(s) {unknown}; expected some of {sorted(INTEGRATORS)}")
    linear_solvers = list(linear_solvers or available_linear_solvers())
    global last_warm_up_seconds
    last_warm_up_seconds = _warm_up(integrators, linear_solvers)
    rows = []
    for size in sizes:
        ref = reference_trajectory(size, frames, cache_dir) if reference else None
        for name, ls, extra in _runs(integrators, linear_solvers, projective_iterations,
                                     newton_iterations):
            model = reference_sheet(size)
            integ = make_integrator(name, model, StabilityMonitor(model),
                                    **_options(ls, extra, strain_limit))
            asm = solve = None
            if name == "backward_euler":
                asm = _Timer(integ.assembler, ("jacobians", "system", "reduced"))
                solve = _Timer(integ.solver, ("solve",))
            record: list[np.ndarray] | None = [] if ref is not None else None
            run = _simulate(model, integ, frames, record)
            state, wall, done, exc = run.state, run.seconds, run.frames, run.divergence
            counters = integ.counters()
            row = dict.fromkeys(COLUMNS, "")
            row.update(size=size, n_vertices=model.n, integrator=name,
                       linear_solver=ls or "", frames=done,
                       options=" ".join(f"{k}={v}" for k, v in extra.items()
                                        if k != "newton_tolerance"),
                       n_factorizations=counters.get("n_factorizations", ""))
            # timings cover the steps completed, so a run that diverges late still shows
            # its cost (the diverging step itself is included in the wall time)
            steps = done + (exc is not None)
            if steps:
                row["ms_per_frame"] = 1e3 * wall / steps
                if asm is not None:
                    row.update(assembly_ms=1e3 * asm.total / steps,
                               solve_ms=1e3 * solve.total / steps)
            if exc is not None:
                row.update(status="diverged",
                           note=f"frame {done + 1}: {exc.kind}, strain {exc.max_strain:.3g}")
            else:
                row.update(status="ok", max_strain=model.max_strain(state.x))
                if ref is not None:
                    dev = rms_deviations(record, ref)
                    worst = int(np.argmax(dev))
                    row.update(rms_deviation_m=float(dev[-1]),
                               max_rms_deviation_m=float(dev[worst]), worst_frame=worst,
                               deviations=dev)
                # a fixed count of Newton iterations (tolerance 0) never "converges"
                unconverged = counters["n_unconverged"]
                if unconverged and extra.get("newton_tolerance") != 0.0:
                    row["note"] = f"{unconverged} unconverged steps"
            rows.append(row)
            if progress is not None:
                progress(row)
    if out_csv is not None:
        write_csv(rows, out_csv)
        write_deviation_csv(rows, Path(out_csv).with_name(Path(out_csv).stem + "_deviation.csv"))
    return rows


def write_csv(rows, path: Path, columns=COLUMNS) -> None:
    """Bench rows as CSV (``columns`` of each row), written atomically."""
    with atomic_path(Path(path)) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def run_label(row) -> str:
    """``size integrator [linear solver] [options]`` of a bench row."""
    return " ".join(str(p) for p in (row["size"], row["integrator"], row["linear_solver"],
                                     row["options"]) if p != "")


def write_deviation_csv(rows, path: Path) -> None:
    """The RMS deviation (m) from the reference at every frame, one column per run that has
    one (rows from ``run_bench`` with a reference). When none has, an older file is removed
    rather than left to be mistaken for this run's."""
    runs = [r for r in rows if r.get("deviations") is not None]
    if not runs:
        Path(path).unlink(missing_ok=True)
        return
    frames = max(len(r["deviations"]) for r in runs)
    with atomic_path(Path(path)) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame"] + [run_label(r) for r in runs])
        for f in range(frames):
            w.writerow([f] + [repr(float(r["deviations"][f])) if f < len(r["deviations"])
                              else "" for r in runs])


def _fmt(key, value):
    if value == "" or value is None:
        return "-" if key in ("assembly_ms", "solve_ms", "rms_deviation_m",
                              "max_rms_deviation_m") else ""
    if key in ("ms_per_frame", "assembly_ms", "solve_ms"):
        return f"{value:.1f}"
    if key in ("rms_deviation_m", "max_rms_deviation_m"):
        return f"{value * 1e3:.2f} mm"
    if key == "max_strain":
        return f"{value:.4f}"
    return str(value)


def format_table(rows) -> str:
    """A plain-text table of bench rows."""
    keys = ("size", "integrator", "linear_solver", "options", "status", "ms_per_frame",
            "assembly_ms", "solve_ms", "rms_deviation_m", "max_rms_deviation_m", "worst_frame",
            "max_strain", "note")
    heads = ("size", "integrator", "solver", "options", "status", "ms/frame", "asm ms/step",
             "solve ms/step", "RMS dev", "worst RMS dev", "at frame", "max strain", "note")
    return text_table(rows, keys, heads, _fmt)


def text_table(rows, keys, heads, fmt) -> str:
    """Rows (dicts) as aligned plain text: a header of ``heads``, a rule, then ``fmt(key,
    value)`` of each row's ``keys``."""
    cells = [tuple(heads)] + [tuple(fmt(k, r.get(k, "")) for k in keys) for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(keys))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def main(sizes=(33, 65), frames=120, out_dir: Path = Path("outputs/bench"), integrators=None,
         linear_solvers=None, reference: bool = True, projective_iterations=(10,),
         newton_iterations=()) -> list[dict]:
    """Run the bench, print the table, write ``<out_dir>/bench.csv`` (references are cached
    in ``out_dir`` too). For the CLI's ``muslin bench``."""
    out_dir = Path(out_dir)
    rows = run_bench(sizes, integrators, linear_solvers, frames, out_dir / "bench.csv",
                     reference=reference, cache_dir=out_dir,
                     projective_iterations=projective_iterations,
                     newton_iterations=newton_iterations)
    print(f"reference sheet, dt = 1/24 s, {frames} frames; RMS deviation from "
          f"implicit_euler_newton at newton_tolerance {REFERENCE_TOLERANCE:g}: of the last "
          f"frame, and the worst over the shot with its frame")
    print(format_table(rows))
    print(f"warm-up (untimed above): {last_warm_up_seconds:.2f} s; {kernel_report()}")
    print(f"wrote {out_dir / 'bench.csv'}" + (
        f" and {out_dir / 'bench_deviation.csv'} (RMS deviation at every frame)"
        if any(r.get("deviations") is not None for r in rows) else ""))
    return rows
