"""Work–precision bench: every integrator's ms per frame against its error from the true
motion, on the reference sheet, with Blender side by side where it is installed.

Error is the worst-frame RMS distance (m, over the vertices) from ``pipeline.checks.truth``
over the predictable window; an error below the truth's own (``Truth.resolution``) is noted
as unresolved, and the comparisons count it at that resolution ("at least" so much lower).
The bench's truths stop one frame after their window, so ``final_error_m`` (the last frame's
error where a truth runs to the end and comes to rest) stays empty here. Cost is the wall time
in the steps per frame, in this process's threads (``muslin --threads N bench``).
For each size the ladders are: the implicit methods at 1…16 substeps, projective at 10 and 40
iterations, the explicit ones at multiples of their stability limit, ``substeps: auto`` at a
ladder of tolerances (the integrator ``auto`` picks), and Blender's qualities 1…200 against
its own quality-400 bake when ``MUSLIN_BLENDER_PYTHON`` names a Python with ``bpy``.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.checks.bench import (
    DAMPING,
    DENSITY,
    GRAVITY,
    STIFFNESS,
    reference_sheet,
    text_table,
    write_csv,
)
from pipeline.checks.truth import Truth, rms, stability_substeps, true_motion
from pipeline.io.atomic import atomic_path
from pipeline.run.stepping import step_frames
from solvers.integrators import AUTO, INTEGRATORS, choose_integrator, make_integrator
from solvers.integrators.adaptive import SubstepController
from solvers.monitor import StabilityMonitor

FPS = 24.0
TOLERANCES = (0.03, 0.01, 0.005, 0.001)          # m, the substeps: auto runs
IMPLICIT_SUBSTEPS = (1, 2, 4, 8, 16)
PROJECTIVE = ((10, 1), (10, 2), (10, 4), (10, 8), (40, 1), (40, 4))   # (iterations, substeps)
# xpbd's ladder (substeps a frame): its springs never limit the step
XPBD_SUBSTEPS = (5, 10, 20, 40, 80, 160, 320)
EXPLICIT_MULTIPLES = (1, 2)                     # of the stability limit's substeps
# the explicit methods without a compiled path (numpy steps) only up to this size
NUMPY_EXPLICIT_MAX_SIZE = 65
COMPILED_EXPLICIT = ("leapfrog", "verlet")
BLENDER_QUALITIES = (1, 2, 5, 10, 20, 50, 100, 200)
BLENDER_REFERENCE = 400
BLENDER_ENV = "MUSLIN_BLENDER_PYTHON"
# Blender's angular bending stiffness that matches the bend springs' energy at 0.1 rad
BLENDER_BENDING = 0.00217

COLUMNS = ("size", "stiffness_n_m", "method", "integrator", "substeps", "options", "tolerance_m",
           "status", "ms_per_frame", "error_m", "worst_frame", "final_error_m", "window",
           "resolution_m", "note")


def _runs(size: int, stiffness: float = STIFFNESS["structural"]):
    """(method label, integrator name, substeps or "auto", options, tolerance) of every
    Muslin run at ``size`` and ``stiffness``."""
    model = reference_sheet(size, stiffness)
    limit = stability_substeps(model, FPS)
    for name in ("backward_euler", "bdf2"):
        for n in IMPLICIT_SUBSTEPS:
            yield name, name, n, {}, None
    for iterations, n in PROJECTIVE:
        yield f"projective {iterations} it.", "projective", n, {"iterations": iterations}, None
    for n in XPBD_SUBSTEPS:   # one constraint pass a step: its cost is the steps'
        yield "xpbd", "xpbd", n, {}, None
    for name in ("leapfrog", "verlet", "rk4", "symplectic_euler"):
        if name not in COMPILED_EXPLICIT and size > NUMPY_EXPLICIT_MAX_SIZE:
            continue
        floor = math.ceil(limit * 2.0 / INTEGRATORS[name].stability_extent)
        for k in EXPLICIT_MULTIPLES:
            yield name, name, floor * k, {}, None
    for tol in TOLERANCES:
        yield "auto", AUTO, "auto", {}, tol


def _bake(model, name, substeps, options, tolerance, frames):
    """Positions (frames + 1, n, 3), seconds in the steps, the integrator, and the divergence
    (or None) of one run."""
    if name == AUTO:
        name, _ = choose_integrator(model, 1.0 / FPS, tolerance)
    integ = make_integrator(name, model, StabilityMonitor(model), **options)
    controller = None
    if substeps == "auto":
        controller = SubstepController(integ, 1.0 / FPS, tolerance)
        h, n = 1.0 / FPS, 1
    else:
        h, n = 1.0 / (FPS * substeps), int(substeps)
    record = [model.initial_state().x.copy()]
    used = []

    def keep(_frame, state, work):
        record.append(state.x.copy())
        used.append(work.substeps)

    run = step_frames(integ, model.initial_state(), h, range(1, frames + 1), n,
                      on_frame=keep, controller=controller)
    return np.array(record), run, integ, used


def _warm_up():
    """Compile or load the kernels and libraries every run uses, untimed."""
    model = reference_sheet(5)
    for _label, name, substeps, options, tol in _runs(5):
        _bake(model, name, substeps if substeps == "auto" else 2, options, tol, 1)


def muslin_rows(size: int, truth: Truth, progress=None,
                stiffness: float = STIFFNESS["structural"]) -> list[dict]:
    """The bench rows of every Muslin run at ``size`` and ``stiffness`` against ``truth``."""
    rows = []
    for run in _runs(size, stiffness):
        rows.append(_row(size, stiffness, truth, *run))
        if progress is not None:
            progress(rows[-1])
    return rows


def _row(size, stiffness, truth, label, name, substeps, options, tol, note="") -> dict:
    """The bench row of one Muslin run (``_runs``' tuple) against ``truth``."""
    frames = truth.window
    model = reference_sheet(size, stiffness)
    positions, run, integ, used = _bake(model, name, substeps, options, tol, frames)
    row = dict.fromkeys(COLUMNS, "")
    row.update(size=size, stiffness_n_m=stiffness, method=label, integrator=integ.name,
               window=frames, resolution_m=truth.resolution,
               substeps=substeps if substeps != "auto" else
               f"auto {min(used, default=0)}-{max(used, default=0)}",
               options=" ".join(f"{k}={v}" for k, v in options.items()),
               tolerance_m="" if tol is None else tol)
    steps = run.frames + (run.divergence is not None)
    if steps:
        row["ms_per_frame"] = 1e3 * run.seconds / steps
    notes = [note] if note else []
    if run.divergence is not None:
        exc = run.divergence
        row.update(status="diverged", note="; ".join(notes + [f"frame {exc.frame}: {exc.kind}"]))
        return row
    err = truth.errors(positions)
    row.update(status="ok", error_m=err["worst"], worst_frame=err["worst_frame"],
               final_error_m="" if err["final"] is None else err["final"])
    if err["worst"] < truth.resolution:
        notes.append(f"below the truth's resolution ({1e3 * truth.resolution:.3g} mm)")
    if tol is not None and err["worst"] > tol:
        notes.append("tolerance not met")
    row["note"] = "; ".join(notes)
    return row


def budget_row(size: int, truth: Truth, mine, blender,
               stiffness: float = STIFFNESS["structural"]) -> dict | None:
    """xpbd at as many substeps as Blender quality 5's cost allows (its one free parameter,
    set from the cost per step of its ladder row nearest that cost in this run), so that
    "at Blender q5's cost" is measured at that cost rather than at the ladder row below it;
    None without a q5 row or an xpbd row to price a step by. Its measured cost may still
    exceed the budget (timings vary), and then the comparison leaves it out."""
    q5 = next((r for r in blender if r["substeps"] == 5 and r["ms_per_frame"] != ""), None)
    ladder = [r for r in mine if r["method"] == "xpbd" and r["status"] == "ok"
              and r["ms_per_frame"] != "" and r["substeps"] in XPBD_SUBSTEPS]
    if q5 is None or not ladder:
        return None
    budget = float(q5["ms_per_frame"])
    near = min(ladder, key=lambda r: abs(math.log(r["ms_per_frame"] / budget)))
    n = int(budget * near["substeps"] / near["ms_per_frame"])
    if n < 1 or n in XPBD_SUBSTEPS:
        return None
    return _row(size, stiffness, truth, "xpbd", "xpbd", n, {}, None,
                note=f"substeps priced at Blender q5's {budget:.0f} ms")


def blender_python() -> tuple[str | None, str]:
    """The Python with Blender's ``bpy`` that ``MUSLIN_BLENDER_PYTHON`` names and a word on
    it, or (None, why not): it is run once (``import bpy``) before any bake, so a wrong
    path does not surface after the first size's runs."""
    path = os.environ.get(BLENDER_ENV, "").strip()
    if not path:
        return None, f"{BLENDER_ENV} is not set"
    try:
        done = subprocess.run([path, "-c", "import bpy; print(bpy.app.version_string)"],
                              capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.SubprocessError) as exc:
        return None, f"{BLENDER_ENV}={path} cannot be run: {exc}"
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return None, f"{BLENDER_ENV}={path} cannot import bpy: {last}"
    return path, f"bpy {done.stdout.strip()}"


def blender_bake(python: str, size: int, frames: int, qualities,
                 stiffness: float = STIFFNESS["structural"]) -> dict:
    """Blender's bakes of the sheet at ``size`` and ``stiffness`` over frames 0..frames
    (Blender's 1..F+1) at each quality: ``{"positions": (q, frames + 1, n, 3), "seconds":
    (q,)}``. Blender's angular bending stiffness scales with the bend springs'."""
    scale = stiffness / STIFFNESS["structural"]
    spec = {"resolution": size, "frames": frames + 1, "qualities": list(qualities),
            "mass_kg": DENSITY * 1.0, "stiffness": float(stiffness),
            "damping": DAMPING, "bending_stiffness": BLENDER_BENDING * scale, "fps": FPS,
            "gravity": list(GRAVITY)}
    script = Path(__file__).with_name("blender_sheet.py")
    with tempfile.TemporaryDirectory() as tmp:
        spec_path, out = Path(tmp) / "spec.json", Path(tmp) / "out.npz"
        spec_path.write_text(json.dumps(spec))
        done = subprocess.run([python, str(script), str(spec_path), str(out)],
                              capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"Blender bake failed ({python}): {done.stderr[-2000:]}")
        with np.load(out) as z:
            return {"positions": z["positions"], "seconds": z["seconds"]}


def blender_rows(python: str, size: int, truth: Truth,
                 stiffness: float = STIFFNESS["structural"]) -> list[dict]:
    """Blender's rows at ``size`` and ``stiffness``: each quality against Blender's own
    quality-400 bake over the truth's window; the note of the reference row gives its
    distance from the truth."""
    frames = truth.window
    qualities = (*BLENDER_QUALITIES, BLENDER_REFERENCE)
    baked = blender_bake(python, size, frames, qualities, stiffness)
    ref = baked["positions"][-1]
    rows = []
    for q, positions, seconds in zip(qualities, baked["positions"], baked["seconds"]):
        row = dict.fromkeys(COLUMNS, "")
        row.update(size=size, stiffness_n_m=stiffness, method="blender",
                   integrator="blender 5.0", substeps=q,
                   status="ok", ms_per_frame=1e3 * seconds / frames, window=frames)
        per_frame = rms(positions[1:] - ref[1:])
        if q == BLENDER_REFERENCE:
            own = rms(positions[1:] - truth.positions[1:frames + 1])
            row.update(note=f"reference; {1e3 * own.max():.1f} mm from Muslin's truth")
        else:
            row.update(error_m=float(per_frame.max()),
                       worst_frame=int(np.argmax(per_frame)) + 1)
        rows.append(row)
    return rows


def _front(rows):
    """(ms, error) of the rows with both, by cost."""
    pts = [(r["ms_per_frame"], r["error_m"]) for r in rows
           if r["ms_per_frame"] != "" and r["error_m"] != "" and r["error_m"] > 0]
    return sorted(pts)


def time_at_error(rows, target: float) -> float | None:
    """ms per frame at which a method's rows (by increasing cost) first reach ``target`` m,
    interpolated in log-log from the row before (which does not); None if none reaches it."""
    pts = _front(rows)
    for k, (t1, e1) in enumerate(pts):
        if e1 <= target:
            if k == 0:
                return t1
            t0, e0 = pts[k - 1]
            w = math.log(e0 / target) / math.log(e0 / e1)
            return math.exp(math.log(t0) + w * math.log(t1 / t0))
    return None


def ratios(rows) -> list[str]:
    """The comparisons with Blender, per size, in words (the issue's targets)."""
    lines = []
    for size, k in sorted({(r["size"], r["stiffness_n_m"]) for r in rows}):
        here = [r for r in rows if r["size"] == size and r["stiffness_n_m"] == k]
        mine = [r for r in here if r["method"] != "blender"]
        blender = [r for r in here if r["method"] == "blender" and r["error_m"] != ""]
        if not blender:
            continue
        b10 = time_at_error(blender, 0.01)
        q5 = next((r for r in blender if r["substeps"] == 5), None)
        lines.append(f"{size}², {k:g} N/m: Blender reaches 10 mm at "
                     + (f"{b10:.0f} ms/frame" if b10 else "no quality reached 10 mm"))
        for tol in (0.01, 0.001):
            auto = next((r for r in mine if r["method"] == "auto" and r["tolerance_m"] == tol
                         and r["status"] == "ok"), None)
            if auto and b10:
                lines.append(f"  auto at {tol * 1e3:g} mm: {auto['error_m'] * 1e3:.2f} mm in "
                             f"{auto['ms_per_frame']:.0f} ms/frame = "
                             f"{auto['ms_per_frame'] / b10:.3f} x Blender's 10-mm time")
        measured = [r for r in mine if r["status"] == "ok" and r["error_m"] != ""]
        if q5 is not None:
            cheap = [r for r in measured if r["ms_per_frame"] <= q5["ms_per_frame"]]
            if cheap:
                best = min(cheap, key=lambda r: r["error_m"])
                # an error under the truth's resolution counts at that resolution
                floor = max(best["error_m"], best["resolution_m"] or 0.0)
                if floor > 0:
                    times = (f"at least {q5['error_m'] / floor:.1f} x lower error (below the "
                             f"truth's resolution, {floor * 1e3:.2g} mm)"
                             if floor > best["error_m"] else
                             f"{q5['error_m'] / floor:.1f} x lower error")
                else:
                    times = "no error measurable against the truth"
                lines.append(f"  at Blender q5's cost ({q5['ms_per_frame']:.0f} ms): "
                             f"{best['method']} x{best['substeps']} {best['error_m'] * 1e3:.3g}"
                             f" mm, {times} than q5's {q5['error_m'] * 1e3:.0f} mm")
            good = [r for r in measured if r["error_m"] <= q5["error_m"]]
            if good:
                fast = min(good, key=lambda r: r["ms_per_frame"])
                lines.append(f"  at Blender q5's error ({q5['error_m'] * 1e3:.0f} mm): "
                             f"{fast['method']} x{fast['substeps']} in "
                             f"{fast['ms_per_frame']:.1f} ms, "
                             f"{q5['ms_per_frame'] / fast['ms_per_frame']:.1f} x less time")
    return lines


def plot(rows, path: Path) -> None:
    """A log-log figure per size: error against ms per frame, one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sheets = sorted({(r["size"], r["stiffness_n_m"]) for r in rows})
    fig, axes = plt.subplots(1, len(sheets), figsize=(5.5 * len(sheets), 4.5), squeeze=False)
    for ax, (size, k) in zip(axes[0], sheets):
        here = [r for r in rows if r["size"] == size and r["stiffness_n_m"] == k]
        for method in dict.fromkeys(r["method"] for r in here):
            pts = _front([r for r in here if r["method"] == method])
            if pts:
                t, e = zip(*pts)
                style = "k--o" if method == "blender" else "-o"
                ax.loglog(t, np.array(e) * 1e3, style, label=method, ms=4)
        ax.axhline(10, color="grey", lw=0.5)
        ax.set_title(f"{size}² sheet, {k:g} N/m, window of {here[0]['window']} frames")
        ax.set_xlabel("ms per frame")
        ax.set_ylabel("worst-frame RMS error from the true motion, mm")
        ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def format_table(rows) -> str:
    keys = ("size", "stiffness_n_m", "method", "substeps", "options", "tolerance_m", "status",
            "ms_per_frame", "error_m", "worst_frame", "final_error_m", "note")
    heads = ("size", "N/m", "method", "substeps", "options", "tol", "status", "ms/frame", "error",
             "at frame", "final", "note")

    def fmt(key, v):
        if v == "" or v is None:
            return "-" if key in ("error_m", "ms_per_frame", "final_error_m") else ""
        if key == "ms_per_frame":
            return f"{v:.1f}"
        if key in ("error_m", "final_error_m", "tolerance_m"):
            return f"{v * 1e3:.3g} mm"
        return str(v)

    return text_table(rows, keys, heads, fmt)


def main(sizes=(33, 65, 129), out_dir: Path = Path("outputs/bench"), blender: bool = True,
         echo=print, stiffnesses=(STIFFNESS["structural"],)) -> list[dict]:
    """Run the work–precision bench at every size × stiffness (N/m, structural and shear;
    bend at a tenth), print its table and the comparisons with Blender, write
    ``work_precision.csv`` and ``work_precision.png`` in ``out_dir`` (the truths are cached
    there)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    python, why = blender_python() if blender else (None, "--no-blender")
    if python is not None:
        echo(f"Blender: {why}")
    else:
        hint = f"; set {BLENDER_ENV} to a Python with bpy==5.0.1" if blender else ""
        echo(f"Blender: not run ({why}{hint})")
    t0 = time.perf_counter()
    _warm_up()
    echo(f"warm-up {time.perf_counter() - t0:.1f} s (untimed)")
    rows = []
    for k in stiffnesses:
        k = float(k)
        for size in sizes:
            tag = "" if k == STIFFNESS["structural"] else f"_k{k!r}"
            truth = true_motion(reference_sheet(size, k), FPS, 120,
                                cache=out_dir / f"truth_{size}{tag}.npz")
            echo(f"{size}², {k:g} N/m: truth = verlet at {truth.substeps} substeps a frame "
                 f"(halving changes a window frame by at most "
                 f"{1e3 * truth.halving[:truth.window + 1].max():.3f} mm); predictable window "
                 f"frames 1-{truth.window}, its resolution {1e3 * truth.resolution:.3g} mm "
                 f"({'cached, ' if truth.cached else ''}{truth.seconds:.0f} s)")
            ours = muslin_rows(size, truth, progress=lambda r: print(
                f"  {r['method']} x{r['substeps']}: {r['status']}", file=sys.stderr),
                stiffness=k)
            rows += ours
            if python is not None:
                try:
                    theirs = blender_rows(python, size, truth, k)
                except (RuntimeError, OSError, KeyError, ValueError) as exc:
                    # the Muslin rows of this and the other sizes still count
                    echo(f"{size}², {k:g} N/m: Blender's bake failed, no Blender rows: {exc}")
                else:
                    extra = budget_row(size, truth, ours, theirs, k)
                    rows += theirs + ([extra] if extra is not None else [])
    echo(format_table(rows))
    for line in ratios(rows):
        echo(line)
    write_csv(rows, out_dir / "work_precision.csv", COLUMNS)
    plot(rows, out_dir / "work_precision.png")
    echo(f"wrote {out_dir / 'work_precision.csv'} and {out_dir / 'work_precision.png'}")
    return rows
