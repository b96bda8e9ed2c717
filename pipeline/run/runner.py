"""The shot runner: frames × substeps, per-frame statistics, exporters, and the shot report.

Every output file is written under a temporary name and renamed only when the shot
completes, so an interrupted, failed or diverged run never leaves a partial cache under a
final name. The report (``<out>/<shot>/report.json``) is written in every case but an
interrupt. An interrupt (KeyboardInterrupt, ``pipeline.run.interrupt.Interrupted``) and every
``checkpoint_every`` frames write a checkpoint (``pipeline.run.checkpoint``) from which
``run_shot(..., resume=...)`` continues the shot to the outputs of an uninterrupted bake; a
shot that finishes (ok or diverged) removes it.
"""

from __future__ import annotations

import contextlib
import json
import numbers
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.config import ShotConfig, config_hash, dump_config
from pipeline.exporters import make_exporter
from pipeline.exporters.base import FrameData
from pipeline.io.atomic import inside, write_text_atomic
from pipeline.run import checkpoint, interrupt, threads
from pipeline.run.checkpoint import Checkpoint, Recorder
from pipeline.run.stepping import FrameWork, step_frames
from pipeline.scene.build import Scene, build_scene, inside_advice
from solvers import kernels
from solvers.integrators import AUTO
from solvers.integrators.adaptive import SubstepController
from solvers.model import State
from solvers.monitor import DivergenceError


@dataclass
class ShotResult:
    """What a shot run produced. ``status`` is ``ok``, ``diverged`` or ``failed``.

    ``frames`` counts frames as users do (frames 1–120 are 120 frames, the start frame, the
    rest state, included); ``steps`` the frame steps simulated by this run (119 for 1–120,
    fewer for a shot resumed from a checkpoint), each of ``substeps`` solver steps.
    """

    shot: str
    status: str
    frames: int = 0
    wall_time: float = 0.0
    max_strain: float = 0.0
    message: str = ""
    outputs: list[str] = field(default_factory=list)
    report: str = ""
    warnings: list[str] = field(default_factory=list)
    steps: int = 0
    resumed_from: int | None = None    # the checkpoint's frame, for a resumed shot

    @property
    def frames_per_second(self) -> float:
        """Frame steps simulated per second of the whole run."""
        return self.steps / self.wall_time if self.wall_time > 0 else 0.0


# distributions whose presence changes what runs (solver, kernels) or what can be written;
# looked up in the installed metadata, so none of them is imported for it
OPTIONAL = ("numba", "pypardiso", "mkl", "usd-core", "rerun-sdk", "matplotlib", "imageio",
            "imageio-ffmpeg", "dask", "distributed")


def versions() -> dict[str, str | None]:
    """Versions of Python, the platform, the core numerics and the optional libraries
    (None where one is not installed)."""
    import importlib.metadata as md

    import scipy

    out: dict[str, str | None] = {
        "muslin": __version__, "python": platform.python_version(),
        "numpy": np.__version__, "scipy": scipy.__version__,
        "platform": platform.platform()}
    for dist in OPTIONAL:
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            out[dist] = None
    return out


def solver_report(cfg: ShotConfig, integ) -> tuple[dict, list[str]]:
    """What linear solver the shot asked for and which one ran, and a warning where ``auto``
    fell back to SuperLU because PARDISO could not load."""
    from solvers.linear import pardiso_unavailable

    requested = getattr(cfg.integrator, "linear_solver", None)
    solver = getattr(integ, "solver", None)
    used = solver.name if solver is not None else None
    info = {"requested": requested, "used": used}
    warnings = []
    if requested == "auto" and used == "direct":
        info["fallback_reason"] = pardiso_unavailable()
        warnings.append(f"MKL PARDISO could not be loaded ({info['fallback_reason']}): the "
                        "implicit solves use SciPy's SuperLU, several times slower per step")
    return info, warnings


# per-frame statistics that are not series to plot: wall times differ between two bakes of
# the same config, and exporters' outputs must not
NOT_SERIES = ("frame", "wall_time")


def series(stats: dict) -> dict[str, float]:
    """The per-frame statistics handed to exporters as series (``FrameData.scalars``): every
    numeric entry but ``NOT_SERIES``, so a statistic added to a frame's record is plotted
    without exporter code."""
    return {k: float(v) for k, v in stats.items()
            if k not in NOT_SERIES and isinstance(v, numbers.Real) and not isinstance(v, bool)}


def _frame_stats(scene: Scene, state, work: FrameWork | None = None):
    """A frame's entry of ``per_frame``: energies, strain, and what its steps cost (zeros and
    no estimate for the start frame)."""
    m = scene.model
    work = work if work is not None else FrameWork(substeps=0)
    error = work.error_estimate
    return {
        "kinetic_energy": m.kinetic_energy(state.v),
        "potential_energy": m.potential_energy(state.x, state.t),
        "max_strain": m.max_strain(state.x),
        "solver_iterations": int(work.iterations),
        "solver_residual": float(work.residual),
        "wall_time": work.seconds,
        "substeps": int(work.substeps),
        # m, summed local error estimates of the frame's steps (null where there is none)
        "error_estimate": float(error) if np.isfinite(error) else None,
    }


def simulate(scene: Scene, on_frame=None, progress: bool = False, integ=None,
             start: tuple[int, State] | None = None,
             controller: SubstepController | None = None):
    """Run the shot's frames; call ``on_frame(frame, state, stats)`` for each, the start frame
    (the initial state) included. Returns the integrator (for its work counters); ``integ``
    is one made by ``scene.make_integrator()`` already, else one is made here. A frame's
    ``wall_time`` is the time (s) spent in its steps.

    ``start``: ``(frame, state)`` to continue from a finished frame (a checkpoint's, with
    ``integ`` restored to it) instead of the initial state; ``on_frame`` is called for the
    frames after it only.

    ``controller``: the substep controller of a ``substeps: auto`` shot, made by
    ``scene.make_controller(integ)`` if not given.

    Raises DivergenceError with ``frame`` and ``substep`` set on the exception.
    """
    cfg = scene.config
    model = scene.model
    if integ is None:
        integ = scene.make_integrator()
    if controller is None:
        controller = scene.make_controller(integ)
    end = cfg.frames.end
    if start is None:
        first, state = cfg.frames.start, model.initial_state(t=0.0)
        if on_frame is not None:
            on_frame(first, state, _frame_stats(scene, state))
    else:
        first, state = start
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=end - cfg.frames.start, initial=first - cfg.frames.start,
                   desc=cfg.shot, unit="frame", file=sys.stderr, leave=False)

    def frame_done(frame, state, work):
        if on_frame is not None:
            on_frame(frame, state, _frame_stats(scene, state, work))
        if bar is not None:
            bar.update(1)

    try:
        run = step_frames(integ, state, scene.dt, range(first + 1, end + 1),
                          cfg.fixed_substeps, scene.time_of, frame_done, controller)
    finally:
        if bar is not None:
            bar.close()
    if run.divergence is not None:
        if start is None:
            raise _started_inside(scene, run.divergence)
        raise run.divergence
    return integ


def _remove_stale(out_dir: Path, shot: str, written) -> None:
    """Remove the shot's caches in ``out_dir`` that this bake did not write (``cache_names``):
    those of an earlier bake, of another config or other outputs, which a reader of the
    folder would take for this one's (a bake that diverged or failed writes none). An
    interrupted bake keeps them, beside the report they belong to, until it is resumed."""
    from pipeline.exporters import cache_names

    keep = {Path(p).name for p in written}
    for name in cache_names(shot):
        if name not in keep:
            try:
                (out_dir / name).unlink(missing_ok=True)
            except NotADirectoryError:   # no folder, no caches (the error is reported)
                return
        # a killed process's temporary files of this cache (a Dask worker that its nanny
        # ended on an interrupt): ``pipeline.io.atomic.temp_path`` names them by its pid
        stem, suffix = Path(name).stem, Path(name).suffix
        for tmp in out_dir.glob(f".{stem}.*.tmp{suffix}"):
            pid = tmp.name[len(stem) + 2:-len(".tmp" + suffix)]
            if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
                tmp.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this machine."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:      # another user's: alive
        return True
    return True


def _started_inside(scene: Scene, exc: DivergenceError) -> DivergenceError:
    """``exc``, or, where the bake diverged in its very first step, cloth starts inside a
    collider, and pushing it out onto the surface alone strains it by at least half the
    monitor's limit, the same divergence blaming that instead of the step: the first step
    pushes those vertices out at any step (``inside_advice``), so a shorter one cannot
    help. (A vertex 0.1 mm inside does not take the blame for a step that was too long.)"""
    first = scene.config.frames.start + 1
    monitor = scene.config.monitor
    limit = 1.0 if monitor is None else monitor.max_strain
    if (not scene.starts_inside or exc.frame != first or exc.substep != 0
            or scene.start_push_strain < 0.5 * limit):
        return exc
    blamed = DivergenceError(exc.step, exc.time, exc.kind, exc.reason, exc.max_strain, exc.dt,
                             None, "; ".join(inside_advice(*e) for e in scene.starts_inside),
                             "starts_inside")
    blamed.frame, blamed.substep = exc.frame, exc.substep
    return blamed


def run_shot(cfg: ShotConfig, out_root: Path, source: str = "<config>",
             progress: bool = False, scene: Scene | None = None,
             checkpoint_every: int = checkpoint.DEFAULT_EVERY,
             resume: Checkpoint | None = None) -> ShotResult:
    """Simulate one shot and write its outputs and report under ``out_root/<shot>/``.

    ``scene`` is ``build_scene(cfg, source)`` if the caller built it already (then the
    report's ``timings.build`` counts only the integrator's setup); else it is built here.
    ``checkpoint_every``: frames between checkpoints (0: no checkpoint, not even on an
    interrupt). ``resume``: the shot's checkpoint (``checkpoint.load``, which checks its
    config hash) to continue from: its frames are replayed into the exporters and the
    report, then the simulation continues from its state.
    """
    out_dir = inside(out_root, Path(out_root) / cfg.shot)
    t_start = time.perf_counter()
    if scene is None:
        scene = build_scene(cfg, source)
    integ = scene.make_integrator()   # a ConfigError here, before anything is written
    controller = scene.make_controller(integ)
    if resume is not None:            # a CheckpointError here, likewise
        checkpoint.check_parts(resume, scene.model.stateful, controller is not None)
    t_built = time.perf_counter()
    exporters = [make_exporter(kind, out_dir) for kind in cfg.outputs]
    spent = dict.fromkeys(cfg.outputs, 0.0)   # s in each exporter: begin, frames, close
    per_frame: list[dict] = []
    report = {
        "shot": cfg.shot, "config": source, "config_hash": config_hash(cfg),
        "integrator": cfg.integrator.model_dump(), "force_terms": scene.term_names,
        "vertices": scene.model.n, "pinned": len(scene.model.pins),
        "frames": {"start": cfg.frames.start, "end": cfg.frames.end}, "fps": cfg.fps,
        "substeps": cfg.substeps, "dt": scene.dt, "outputs": list(cfg.outputs),
        "versions": versions(),
    }
    report["linear_solver"], solver_warnings = solver_report(cfg, integ)
    if controller is not None:
        report["error_control"] = {"tolerance": controller.tolerance, "integrator": integ.name}
        if cfg.integrator.name == AUTO:
            report["error_control"]["chosen_because"] = scene.chosen_integrator[1]
    info = scene.shot_info()
    wind = scene.wind
    recorder = Recorder(out_dir, report["config_hash"], integ, scene.model.stateful,
                        checkpoint_every, resume, controller) if checkpoint_every else None

    def export(frame, x, t, stats):
        per_frame.append({"frame": frame, **stats})
        data = FrameData(frame=frame, positions=scene.split(x),
                         kinetic_energy=stats["kinetic_energy"],
                         potential_energy=stats["potential_energy"],
                         max_strain=stats["max_strain"],
                         solver_iterations=stats["solver_iterations"],
                         # in the cache axes, as the positions (a rotation: vectors too)
                         wind=None if wind is None else scene._to_cache(
                             np.asarray(wind.velocity(t), np.float64)),
                         scalars=series(stats))
        for kind, e in zip(cfg.outputs, exporters):
            t0 = time.perf_counter()
            e.write_frame(data)
            spent[kind] += time.perf_counter() - t0

    def on_frame(frame, state, stats):
        interrupt.poll()      # a signal whose exception an import swallowed stops it here
        export(frame, state.x, state.t, stats)
        if recorder is not None:
            recorder.frame_done(frame, state, stats)

    # from closing the exporters on, a signal waits for the shot to be written: their
    # renames, the report and the checkpoint's removal are one step (an interrupt between
    # two renames left new caches beside the last bake's others and its report)
    with contextlib.ExitStack() as finishing:
        status, message = "ok", ""
        written: list[str] = []
        start = None
        try:
            for kind, e in zip(cfg.outputs, exporters):
                t0 = time.perf_counter()
                e.begin(info)
                spent[kind] += time.perf_counter() - t0
            if resume is not None:
                for rec in resume.frames():
                    export(rec.frame, rec.x, rec.t, rec.stats)
                start = (resume.frame, State(resume.x.copy(), resume.v.copy(), resume.t))
                integ.set_state(resume.integrator, start[1])
                for term, saved in zip(scene.model.stateful, resume.terms, strict=True):
                    term.set_state(saved)
                if controller is not None:
                    controller.set_state(resume.controller)
            integ = simulate(scene, on_frame, progress, integ, start, controller)
            t_sim = time.perf_counter()
            finishing.enter_context(interrupt.deferred())
            for kind, e in zip(cfg.outputs, exporters):
                t0 = time.perf_counter()
                written += [str(p) for p in e.close()]
                spent[kind] += time.perf_counter() - t0
        except DivergenceError as exc:
            for e in exporters:
                e.abort()
            t_sim = time.perf_counter()
            status = "diverged"
            message = f"frame {exc.frame}, substep {exc.substep}: {exc}"
            report["divergence"] = {
                "frame": exc.frame, "substep": exc.substep, "step": exc.step, "time": exc.time,
                "kind": exc.kind, "reason": exc.reason,
                "max_strain": None if not np.isfinite(exc.max_strain) else exc.max_strain,
                "dt": exc.dt, "suggested_dt": exc.suggested_dt, "advice": exc.advice,
                "cause": exc.cause}
        except BaseException as exc:
            for e in exporters:
                e.abort()
            if isinstance(exc, KeyboardInterrupt) and recorder is not None:
                recorder.write()
            if isinstance(exc, Exception):
                report.update(status="failed", error=f"{type(exc).__name__}: {exc}",
                              per_frame=per_frame)
                _remove_stale(out_dir, cfg.shot, [])
                write_text_atomic(out_dir / "report.json", json.dumps(report, indent=1))
            raise
        t_end = time.perf_counter()
        n_frames = max(len(per_frame) - 1, 0)   # frame steps: the start frame is not simulated
        stepped = n_frames - (0 if resume is None else resume.frame - cfg.frames.start)
        sim_time = t_sim - t_built
        max_strain = max((f["max_strain"] for f in per_frame), default=0.0)
        report.update(
            status=status, message=message,
            timings={"build": t_built - t_start, "simulate": sim_time, "export": t_end - t_sim,
                     "exporters": spent,
                     "total": t_end - t_start},
            frames_baked=len(per_frame), frames_simulated=n_frames, frames_stepped=stepped,
            frames_per_second=stepped / sim_time if sim_time > 0 else 0.0,
            resumed_from=None if resume is None else resume.frame,
            max_strain=max_strain,
            work={**integ.counters(), **scene.model.counters()},
            threads=threads.describe(), kernels=kernels.kernel_status(),
            written=written, per_frame=per_frame)
        warnings = list(scene.warnings) + list(solver_warnings)
        if controller is not None:
            errors = [f["error_estimate"] for f in per_frame[1:] if f["error_estimate"] is not None]
            report["error_control"].update(
                rejected_frames=controller.rejected,
                max_error_estimate=max(errors, default=None),
                substeps={"min": min((f["substeps"] for f in per_frame[1:]), default=0),
                          "max": max((f["substeps"] for f in per_frame[1:]), default=0)})
            warnings += [text for _frame, text in controller.warnings]
        unconverged = report["work"]["n_unconverged"]
        if unconverged:
            warnings.append(f"{unconverged} of {report['work']['n_steps']} steps did not "
                            "reach the solver tolerance (see per_frame solver_residual)")
        report["warnings"] = warnings
        report_path = out_dir / "report.json"
        _remove_stale(out_dir, cfg.shot, written)
        write_text_atomic(report_path, json.dumps(report, indent=1))
        checkpoint.remove(out_dir)
        return ShotResult(cfg.shot, status, len(per_frame), t_end - t_start, max_strain, message,
                          written, str(report_path), warnings, steps=stepped,
                          resumed_from=report["resumed_from"])


__all__ = ["ShotResult", "run_shot", "simulate", "versions", "dump_config"]
