"""The ``muslin`` command line."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from pipeline import __version__
from pipeline.run import interrupt

EXIT_FAILED = 1     # a shot diverged or failed
EXIT_INVALID = 2    # bad input (config errors), as click does for bad usage
# SIGINT exits 130 and SIGTERM 143 (128 + the signal, pipeline.run.interrupt)


def _load(config: str, overrides: tuple[str, ...]):
    from pipeline.config import ConfigError, load_config

    try:
        return load_config(config, overrides)
    except ConfigError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_INVALID)


def _interrupted(exc: interrupt.Interrupted, where: str) -> None:
    click.echo(f"{exc}: {where}", err=True)
    sys.exit(exc.exit_code)


set_option = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                          help="Override a config key, e.g. garments.0.grid.resolution=[65,65]"
                               " (repeatable).")
def _folder(ctx, param, value):
    if value is not None and not str(value).strip():
        raise click.BadParameter("empty; name a folder (the default is outputs)")
    return value


out_option = click.option("--out", "out", type=click.Path(file_okay=False), default="outputs",
                          show_default=True, callback=_folder,
                          help="Output folder; each shot writes <out>/<shot>/.")
resume_option = click.option(
    "--resume", is_flag=True,
    help="Continue each shot from its checkpoint (<out>/<shot>/checkpoint/); a shot without "
         "one starts from its first frame.")


checkpoint_option = click.option(
    "--checkpoint-every", "checkpoint_every", type=click.IntRange(0),
    default=interrupt.CHECKPOINT_EVERY, show_default=True, metavar="FRAMES",
    help="Write a checkpoint every FRAMES frames and on SIGINT/SIGTERM; 0: no checkpoints.")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="muslin")
@click.option("--threads", type=click.IntRange(1), default=None, envvar="MUSLIN_THREADS",
              help="Threads for the sparse solver (MKL PARDISO), OpenMP and numba in this "
                   "process; numpy's BLAS always gets one. Default 1: bit-reproducible bakes "
                   "that leave the other cores to other shots. Batch workers and golden "
                   "checks always use one.")
def main(threads):
    """Muslin: offline batch cloth simulation. YAML shots in; USD, PC2, Rerun and NPZ out."""
    from pipeline.run.threads import configure

    configure(threads)


@main.command()
@click.argument("configs", nargs=-1, required=True, type=click.Path(dir_okay=False))
@out_option
@set_option
@resume_option
@checkpoint_option
@click.option("--quiet", "-q", is_flag=True, help="No progress bar or summary.")
def run(configs, out, overrides, resume, checkpoint_every, quiet):
    """Simulate each CONFIG in turn and write its outputs under OUT/<shot>/.

    Exits 2 on an invalid config or a checkpoint of another config (before anything is
    simulated), 1 if a shot diverged, 130 on SIGINT and 143 on SIGTERM (after writing the
    running shot's checkpoint).
    """
    interrupt.install()
    folders: list[Path] = []
    try:
        _run(configs, out, overrides, resume, checkpoint_every, quiet, folders)
    except interrupt.Interrupted as exc:
        saved = [f for f in folders if (f / "checkpoint" / "state.npz").is_file()]
        _interrupted(exc, "no checkpoint (--checkpoint-every 0)" if not checkpoint_every else
                     f"checkpoints under {out}; continue with --resume" if saved else
                     "no checkpoint to resume from; run the shots not finished again")


def _run(configs, out, overrides, resume, checkpoint_every, quiet, folders=None):
    from pipeline import api
    from pipeline.config import ConfigError
    from pipeline.run import checkpoint

    # every shot loaded and its scene built first: a config or mesh problem in any shot
    # stops the run before the first one is simulated; a file named twice bakes once
    named = {}
    for c in configs:
        named.setdefault(Path(c).resolve(), c)
    configs = list(named.values())
    shots = []
    for path in configs:
        try:
            shots.append(api.load_shot(path, overrides))
            try:   # options and scene support, as validate does
                shots[-1].scene.make_integrator()
            except ConfigError:
                raise
            except Exception:   # noqa: BLE001 - the bake reports it as that shot's failure
                pass
        except ConfigError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(EXIT_INVALID)
    seen = {}
    for path, shot in zip(configs, shots, strict=True):
        if shot.name in seen:
            click.echo(f"error: {path}: shot {shot.name!r} is also the shot of {seen[shot.name]}"
                       f"; both would write {Path(out) / shot.name} (give each its own shot "
                       f"name)", err=True)
            sys.exit(EXIT_INVALID)
        seen[shot.name] = path
    for shot in shots:   # a folder that cannot be made is found before any bake
        folder = Path(out) / shot.name
        if folders is not None:
            folders.append(folder)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            click.echo(f"error: {shot.name}: cannot create the output folder {folder}: "
                       f"{exc.strerror or exc}", err=True)
            sys.exit(EXIT_INVALID)
    checkpoints = [None] * len(shots)
    if resume:   # every checkpoint is checked before any shot runs
        for k, shot in enumerate(shots):
            try:
                checkpoints[k] = api.find_checkpoint(shot, out)
            except checkpoint.CheckpointError as exc:
                click.echo(f"error: {exc}", err=True)
                sys.exit(EXIT_INVALID)
            if not quiet:
                ck = checkpoints[k]
                click.echo(f"{shot.name}: no checkpoint, starting from frame "
                           f"{shot.config.frames.start}" if ck is None else
                           f"{shot.name}: resuming after frame {ck.frame}", err=True)
    for shot in shots:   # what the scenes say, before hours of baking (the report has it too)
        for warning in shot.scene.warnings:
            click.echo(f"warning: {shot.name}: {warning}", err=True)
    progress = not quiet and sys.stderr.isatty()
    failed = False
    for shot, ck in zip(shots, checkpoints, strict=True):
        try:
            rep = api.run_shot(shot, out, progress=progress, checkpoint_every=checkpoint_every,
                               resume=ck)
        except ConfigError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(EXIT_INVALID)
        except Exception as exc:   # noqa: BLE001 - one shot's failure is reported, the
            # others still bake (its report.json says failed, with the error)
            failed = True
            report = Path(out) / shot.name / "report.json"
            try:   # the runner's report of the failure, where it got that far
                said = json.loads(report.read_text())["status"] == "failed"
            except (OSError, ValueError, KeyError):
                said = False
            click.echo(f"error: {shot.name} failed: {type(exc).__name__}: {exc}"
                       + (f" (report: {report})" if said else ""), err=True)
            continue
        for warning in rep["warnings"]:
            if warning not in shot.scene.warnings:
                click.echo(f"warning: {shot.name}: {warning}", err=True)
        if rep["status"] != "ok":
            failed = True
            click.echo(f"error: {shot.name} {rep['status']}: {rep['message']}", err=True)
        elif not quiet:
            click.echo(_summary(shot, rep, Path(out) / shot.name))
    sys.exit(EXIT_FAILED if failed else 0)


def _summary(shot, rep: dict, folder: Path) -> str:
    """``flag: 96 frames (95 simulated, 380 solver steps) in 4.20 s (22.6 frames/s), max strain
    0.1 -> outputs/flag`` (frames as users count them; frames simulated by this run; the
    integrator's steps, substeps included). After a resume the run simulated only the frames
    after its checkpoint, while the solver's counters cover the whole bake, and the line says
    so: ``(3 simulated by this run, resumed after frame 4; 24 solver steps in the bake)``."""
    if rep["resumed_from"] is None:
        counts = f"{rep['frames_stepped']} simulated, {rep['work']['n_steps']:,} solver steps"
    else:
        counts = (f"{rep['frames_stepped']} simulated by this run, resumed after frame "
                  f"{rep['resumed_from']}; {rep['work']['n_steps']:,} solver steps in the bake")
    return (f"{shot.name}: {rep['frames_baked']} frames ({counts}) in "
            f"{rep['timings']['total']:.2f} s ({rep['frames_per_second']:.1f} frames/s), max "
            f"strain {rep['max_strain']:.3g} -> {folder}")


@main.command()
@click.argument("configs", nargs=-1, required=True, type=click.Path(dir_okay=False))
@set_option
def validate(configs, overrides):
    """Check each CONFIG without simulating; exit 2 on the first invalid one."""
    from pipeline.config import ConfigError
    from pipeline.scene.build import build_scene

    for path in configs:
        cfg = _load(path, overrides)
        try:
            scene = build_scene(cfg, path)
            scene.make_integrator()           # integrator options and scene support
        except ConfigError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(EXIT_INVALID)
        click.echo(f"{path}: ok ({cfg.shot}: {scene.model.n} vertices, "
                   f"terms {', '.join(scene.term_names)}, {cfg.integrator.name})")
        for warning in scene.warnings:
            click.echo(f"warning: {cfg.shot}: {warning}", err=True)


@main.command()
@click.argument("a", type=click.Path(exists=True))
@click.argument("b", type=click.Path(exists=True))
@click.option("--out", "out", type=click.Path(dir_okay=False), default=None,
              help="The recording to write (default: <a>_vs_<b>.rrd in the current folder).")
@click.option("--scale", type=click.FloatRange(min=0, min_open=True), default=None,
              metavar="M", help="Distance in m drawn fully red (default: the largest).")
def review(a, b, out, scale):
    """Two bakes side by side with their difference, in one Rerun recording.

    A and B are shot output folders (outputs/<shot>/) or .rrd / .npz files."""
    from pipeline.checks.review import ReviewError, load_bake, write_review

    try:
        bake_a, bake_b = load_bake(Path(a)), load_bake(Path(b))
        dest = Path(out) if out else Path(f"{bake_a.label}_vs_{bake_b.label}.rrd")
        rev = write_review(dest, bake_a, bake_b, scale)
    except ReviewError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_INVALID)
    frames = f"frames {rev.frames[0]}-{rev.frames[-1]} ({len(rev.frames)})"
    if rev.comparable:
        k = int(rev.max_difference.argmax())
        click.echo(f"{bake_a.label} vs {bake_b.label}: {frames}, largest difference "
                   f"{rev.max_difference[k]:.3g} m at frame {rev.frames[k]}")
    else:
        click.echo(f"{bake_a.label} vs {bake_b.label}: {frames}, side by side only "
                   f"({rev.reason})")
    click.echo(f"review: {dest}  (open with: rerun {dest})")


@main.command()
def schema():
    """Print the JSON Schema of shot configs (for editors)."""
    from pipeline.config import config_schema

    click.echo(json.dumps(config_schema(), indent=2))


def _counts(ctx, param, text):
    """A comma-separated list of positive integers (None stays None)."""
    if text is None:
        return None
    try:
        values = [int(part) for part in text.split(",")]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise click.BadParameter(f"expected comma-separated positive integers, got {text!r}")
    return values


def _floats(text):
    """A comma-separated list of positive numbers."""
    try:
        values = [float(part) for part in text.split(",")]
    except ValueError:
        values = []
    if not values or min(values) <= 0:
        raise click.BadParameter(f"expected comma-separated positive numbers, got {text!r}")
    return values


def _grid_sizes(ctx, param, text):
    """Grid resolutions: comma-separated integers of at least 2 (vertices a side)."""
    values = _counts(ctx, param, text)
    if min(values) < 2:
        raise click.BadParameter(f"a grid needs at least 2 vertices a side, got {text!r}")
    return values


@main.command()
@click.option("--sizes", default="33,65,129", show_default=True, callback=_grid_sizes,
              help="Grid resolutions (vertices a side, at least 2), comma separated.")
@click.option("--frames", default=120, show_default=True, type=click.IntRange(1),
              help="Frames (--solver-error).")
@click.option("--integrators", default=None,
              help="Comma-separated integrator names (--solver-error).")
@click.option("--solvers", "linear_solvers", default=None,
              help="Comma-separated linear solvers (direct, cg, pardiso); default all available.")
@click.option("--no-reference", is_flag=True,
              help="Skip the converged implicit-Euler reference (no RMS deviation columns).")
@click.option("--out", "out", type=click.Path(file_okay=False), default="outputs/bench",
              show_default=True)
@click.option("--projective-iterations", default="10", show_default=True, callback=_counts,
              help="Comma-separated iteration counts: one projective run each.")
@click.option("--newton-iterations", default=None, callback=_counts,
              help="Comma-separated counts: implicit_euler_newton runs with exactly that many "
                   "Newton iterations a step (default: one run at its tolerance).")
@click.option("--solver-error", is_flag=True,
              help="Instead of the work-precision table: each method at one step a frame "
                   "against converged implicit Euler at the same step (how well a step's "
                   "equations are solved, not how close the bake is to the true motion); "
                   "the options above apply to it.")
@click.option("--no-blender", is_flag=True,
              help="Do not bake in Blender even where MUSLIN_BLENDER_PYTHON is set.")
@click.option("--stiffness", "stiffnesses", default="1000", show_default=True,
              callback=lambda _ctx, _param, text: _floats(text),
              help="Comma-separated structural/shear stiffnesses (N/m, bend at a tenth): one "
                   "work-precision sheet each (1e4: a stiffer cotton).")
def bench(sizes, frames, integrators, linear_solvers, no_reference, out, projective_iterations,
          newton_iterations, solver_error, no_blender, stiffnesses):
    """Benchmark the reference sheet (1 m, two corners pinned, k = 1000/1000/100 N/m, 0.1 kg).

    By default the work-precision table: every integrator × substeps (× iterations) and
    substeps: auto at several tolerances, ms per frame against the worst-frame RMS error from
    the true motion over its predictable window, with Blender at qualities 1-200 where
    MUSLIN_BLENDER_PYTHON names a Python with bpy; writes OUT/work_precision.csv and .png.
    Time it with the threads you bake with: muslin --threads 2 bench."""
    if not solver_error:
        from pipeline.checks.work_precision import main as work_precision

        ctx = click.get_current_context()
        ignored = [f"--{name.replace('_', '-')}" for name in
                   ("frames", "integrators", "linear_solvers", "no_reference",
                    "projective_iterations", "newton_iterations")
                   if ctx.get_parameter_source(name) == click.core.ParameterSource.COMMANDLINE]
        if ignored:   # the work-precision table runs its own fixed set
            raise click.UsageError(
                f"{', '.join(ignored).replace('--linear-solvers', '--solvers')} only "
                "with --solver-error (the work-precision table runs every integrator, "
                "substeps and tolerance of its own; --sizes and --stiffness choose the sheets)")

        work_precision(sizes, Path(out), blender=not no_blender, echo=click.echo,
                       stiffnesses=stiffnesses)
        return
    from pipeline.checks.bench import available_linear_solvers
    from pipeline.checks.bench import main as bench_main

    def names(text):
        return text.split(",") if text else None

    from solvers.integrators import INTEGRATORS

    _known(names(integrators), sorted(INTEGRATORS), "--integrators", "integrator")
    _known(names(linear_solvers), available_linear_solvers(), "--solvers", "linear solver")
    bench_main(sizes, frames, Path(out), names(integrators), names(linear_solvers),
               reference=not no_reference, projective_iterations=projective_iterations,
               newton_iterations=newton_iterations or ())


@main.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("--jobs", "-j", type=click.IntRange(1), default=None,
              help="Parallel shots (default: the number of CPUs).")
@click.option("--scheduler", default=None, metavar="ADDRESS|local",
              help="Run on a Dask cluster: a scheduler address (tcp://host:port) or 'local' "
                   "for a LocalCluster of --jobs worker processes. Default: a local process "
                   "pool.")
@out_option
@set_option
@click.option("--resume", is_flag=True,
              help="Skip finished shots (report ok for the same config, outputs present) and "
                   "continue the others from their checkpoints.")
@checkpoint_option
@click.option("--quiet", "-q", is_flag=True, help="No per-shot lines or summary table.")
def batch(paths, jobs, scheduler, out, overrides, resume, checkpoint_every, quiet):
    """Run every shot in PATHS (config files, or folders whose *.yaml are taken in name order)
    in parallel and write OUT/batch_report.json.

    A shot that is invalid, fails or diverges does not stop the others. Exits 1 if any did,
    130 on SIGINT and 143 on SIGTERM (the workers write their shots' checkpoints and stop;
    no batch report is written).
    """
    interrupt.install()
    try:
        _batch(paths, jobs, scheduler, out, overrides, resume, checkpoint_every, quiet)
    except interrupt.Interrupted as exc:
        _interrupted(exc, f"checkpoints under {out}; continue with --resume"
                     if checkpoint_every else "no checkpoints (--checkpoint-every 0)")


def _batch(paths, jobs, scheduler, out, overrides, resume, checkpoint_every, quiet):
    from pipeline.run.batch import SchedulerError, collect_configs, run_batch, summary_table

    configs = collect_configs(paths)
    if not configs:
        click.echo("error: no *.yaml configs found", err=True)
        sys.exit(EXIT_INVALID)
    try:   # before any shot runs: its report goes there
        Path(out).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        click.echo(f"error: cannot create the output folder {out}: {exc.strerror or exc}",
                   err=True)
        sys.exit(EXIT_INVALID)

    def on_done(res):
        if not quiet:
            click.echo(f"{res.shot}: {res.status} ({res.frames} frames, {res.wall_time:.1f} s)",
                       err=True)
        for warning in res.warnings:   # as each shot ends (the workers build the scenes)
            click.echo(f"warning: {res.shot}: {warning}", err=True)

    try:
        report = run_batch(configs, Path(out), jobs=jobs, scheduler=scheduler,
                           overrides=overrides, on_done=on_done, resume=resume,
                           checkpoint_every=checkpoint_every)
    except SchedulerError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_INVALID)
    if not quiet:
        click.echo(summary_table(report["results"]))
        click.echo(f"report: {Path(out) / 'batch_report.json'}")
    if not report["threads_pinned"]:
        click.echo("warning: some workers had loaded numpy before OMP/MKL/OPENBLAS_NUM_THREADS=1 "
                   "was set; start them with those variables set (see thread_env in the "
                   "report)", err=True)
    sys.exit(0 if report["ok"] else EXIT_FAILED)


project_option = click.option(
    "--project", "project", type=click.Path(file_okay=False, exists=True), default=".",
    show_default=True,
    help="The project folder whose configs/, configs/studies/ and tests/golden/ are used by "
         "default (never the installed package's location).")


def _known(names, known, option: str, what: str) -> None:
    """Exit 2 (a usage error) where ``names`` holds one not in ``known``."""
    unknown = [n for n in names or () if n not in known]
    if unknown:
        click.echo(f"error: {option}: unknown {what}(s) {', '.join(unknown)}; expected some "
                   f"of {', '.join(known)}", err=True)
        sys.exit(EXIT_INVALID)


def _nothing_to_check(message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(EXIT_INVALID)


@main.group()
def golden():
    """Golden frames: record reference positions, check re-simulations against them."""


@golden.command("record")
@click.argument("configs", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--frames", "frames", default=None, metavar="LIST",
              help="Comma-separated frame numbers (default: start, middle and end frame).")
@click.option("--tolerance", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Absolute tolerance in m stored in the golden (default 1e-6).")
@click.option("--reason", default="",
              help="Why the shot needs a tolerance above the default (required with one).")
@click.option("--golden-dir", type=click.Path(file_okay=False), default=None,
              help="Where goldens live (default: PROJECT/tests/golden).")
@project_option
def golden_record(configs, frames, tolerance, reason, golden_dir, project):
    """Simulate each CONFIG and store its golden frames as <golden-dir>/<shot>.npz."""
    from pipeline.checks import golden as g
    from pipeline.config import ConfigError

    frame_list = None
    if frames:
        try:
            frame_list = [int(f) for f in frames.split(",") if f.strip()]
        except ValueError:
            raise click.BadParameter(f"not a comma-separated list of integers: {frames}",
                                     param_hint="--frames") from None
        if not frame_list:
            raise click.BadParameter(f"no frame in {frames!r}", param_hint="--frames")
    try:   # usage errors, before any bake: record's own checks
        g.check_tolerance(tolerance or g.DEFAULT_TOLERANCE, reason)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    gdir = Path(golden_dir) if golden_dir else Path(project) / g.GOLDEN_SUBDIR
    failed = False
    cfgs = [_load(path, ()) for path in configs]
    seen: dict[str, str] = {}
    for path, cfg in zip(configs, cfgs, strict=True):
        if cfg.shot in seen and Path(seen[cfg.shot]).resolve() != Path(path).resolve():
            click.echo(f"error: {path}: shot {cfg.shot!r} is also the shot of "
                       f"{seen[cfg.shot]}; both would be recorded as "
                       f"{g.golden_path(cfg.shot, gdir)} (give each its own shot name)",
                       err=True)
            sys.exit(EXIT_INVALID)
        seen.setdefault(cfg.shot, path)
        try:
            g.check_frames(cfg, frame_list or [])
        except ValueError as exc:
            raise click.BadParameter(f"{path}: {exc}", param_hint="--frames") from None
    for path, cfg in zip(configs, cfgs, strict=True):
        try:
            gold = g.record(cfg, path, frame_list, tolerance or g.DEFAULT_TOLERANCE, reason)
        except ConfigError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(EXIT_INVALID)
        except Exception as exc:   # diverged, bad --frames, or a shot that cannot be built:
            click.echo(f"error: {cfg.shot}: {type(exc).__name__}: {exc}", err=True)
            failed = True          # reported, and the other configs are still recorded
            continue
        dest = g.save(gold, gdir)
        click.echo(f"{cfg.shot}: frames {', '.join(map(str, gold.frames))} -> {dest}")
    sys.exit(EXIT_FAILED if failed else 0)


@golden.command("check")
@click.argument("configs", nargs=-1, type=click.Path(dir_okay=False))
@set_option
@click.option("--review", is_flag=True,
              help="Also write OUT/<shot>_golden_review.rrd: golden and new meshes side by "
                   "side.")
@click.option("--out", "out", type=click.Path(file_okay=False), default="outputs",
              show_default=True, help="Folder for --review recordings.")
@click.option("--golden-dir", type=click.Path(file_okay=False), default=None,
              help="Where goldens live (default: PROJECT/tests/golden).")
@project_option
def golden_check(configs, overrides, review, out, golden_dir, project):
    """Re-simulate each CONFIG (default: every PROJECT/configs/*.yaml) in memory and compare
    with its golden. Exits 1 on any mismatch or missing golden, 2 if there is nothing to
    check."""
    from pipeline.checks import golden as g
    from pipeline.config import ConfigError

    gdir = Path(golden_dir) if golden_dir else Path(project) / g.GOLDEN_SUBDIR
    config_dir = Path(project) / g.CONFIG_SUBDIR
    paths = list(configs) or [str(p) for p in sorted(config_dir.glob("*.yaml"))]
    if not paths:
        _nothing_to_check(f"nothing to check: no CONFIG given and no {config_dir}/*.yaml "
                          "(run from the project folder or give --project)")
    failed = False
    for path in paths:
        cfg = _load(path, overrides)
        try:
            res = g.check(cfg, path, gdir)
        except ConfigError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(EXIT_INVALID)
        except Exception as exc:   # a shot that cannot even be built is a failed check
            click.echo(f"{cfg.shot}: ERROR {type(exc).__name__}: {exc}", err=True)
            failed = True
            continue
        click.echo(res.summary(), err=not res.ok)
        failed |= not res.ok
        if review and res.golden is not None and res.new is not None:
            from pipeline.checks.golden_review import write_review

            dest = write_review(Path(out) / f"{cfg.shot}_golden_review.rrd", res)
            click.echo(f"  review: {dest}")
    sys.exit(EXIT_FAILED if failed else 0)


@main.group()
def study():
    """Integrator studies: work–precision against a SciPy reference, and stability sweeps."""


def _study_default(project: str, relative: Path) -> str:
    path = Path(project) / relative
    if not path.is_file():
        _nothing_to_check(f"no CONFIG given and no {path} (run from the project folder or "
                          "give --project)")
    return str(path)


def _int_list(text: str, option: str) -> list[int]:
    try:
        values = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise click.BadParameter(f"not a comma-separated list of integers: {text}",
                                 param_hint=option) from None
    if not values or min(values) < 1:
        raise click.BadParameter("give positive integers", param_hint=option)
    return values


@study.command("accuracy")
@click.argument("config", required=False, type=click.Path(dir_okay=False))
@click.option("--integrators", default=None, help="Comma-separated names (default: all).")
@click.option("--substeps", default="1,2,4,8,16,32,64", show_default=True,
              help="Substeps per frame, comma separated.")
@click.option("--repeat", default=3, show_default=True, type=click.IntRange(1),
              help="Timed runs per point (the median is kept).")
@click.option("--frames", default=None, type=click.IntRange(1),
              help="Horizon in frames after the start frame (default: the shot's range).")
@click.option("--out", "out", type=click.Path(file_okay=False), default="outputs/study",
              show_default=True)
@set_option
@project_option
def study_accuracy(config, integrators, substeps, repeat, frames, out, overrides, project):
    """Work–precision of every integrator on CONFIG (default
    PROJECT/configs/studies/accuracy.yaml): error against solve_ivp and wall time at each
    step; writes accuracy.csv/.md/.png."""
    from pipeline.checks.accuracy import ACCURACY_CONFIG, accuracy_study, study_config
    from pipeline.checks.study_report import write_accuracy
    from pipeline.config import ConfigError

    path = config or _study_default(project, ACCURACY_CONFIG)
    subs = _int_list(substeps, "--substeps")
    try:
        cfg = study_config(path, overrides, frames)
        names = integrators.split(",") if integrators else None
        from solvers.integrators import INTEGRATORS

        _known(names, sorted(INTEGRATORS), "--integrators", "integrator")
        res = accuracy_study(cfg, names, subs, repeat, source=path,
                             on_row=lambda r: click.echo(
                                 f"{r.integrator} x{r.substeps}: "
                                 + (f"{r.rms_error:.3e} m" if r.ok else "diverged")
                                 + f", {r.wall:.3f} s", err=True))
    except ConfigError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_INVALID)
    except ValueError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_INVALID)
    for p in write_accuracy(res, Path(out)):
        click.echo(str(p))


@study.command("stability")
@click.argument("config", required=False, type=click.Path(dir_okay=False))
@click.option("--integrators", default=None, help="Comma-separated names (default: all).")
@click.option("--quick", is_flag=True, help="A small sweep (two stiffnesses, two steps, 0.1 s).")
@click.option("--out", "out", type=click.Path(file_okay=False), default="outputs/study",
              show_default=True)
@set_option
@project_option
def study_stability(config, integrators, quick, out, overrides, project):
    """Classify every integrator over spring stiffness × step and extreme inputs on CONFIG
    (default PROJECT/configs/studies/stability.yaml); writes stability.csv/.md and a heatmap
    PNG per integrator."""
    from pipeline.checks.stability import STABILITY_CONFIG, quick_settings, stability_study
    from pipeline.checks.study_report import write_stability
    from pipeline.config import ConfigError

    path = config or _study_default(project, STABILITY_CONFIG)
    names = integrators.split(",") if integrators else None
    from solvers.integrators import INTEGRATORS

    _known(names, sorted(INTEGRATORS), "--integrators", "integrator")
    try:
        rows = stability_study(path, overrides, names, **(quick_settings() if quick else {}),
                               on_row=lambda r: click.echo(
                                   f"{r.case} {r.integrator} k={r.stiffness:g} "
                                   f"dt={r.dt:.4g}: {r.status} ({r.wall:.2f} s)", err=True))
    except ConfigError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_INVALID)
    for p in write_stability(rows, Path(out), Path(path).stem):
        click.echo(str(p))


if __name__ == "__main__":
    main()
