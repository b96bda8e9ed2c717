"""Batch runs: many shots in parallel, on a local process pool or a Dask cluster.

Each shot runs in its own worker process through :func:`pipeline.run.runner.run_shot`, with the
BLAS/OpenMP thread pools pinned to one thread (``OMP_NUM_THREADS``, ``MKL_NUM_THREADS``,
``OPENBLAS_NUM_THREADS`` = 1): parallelism comes from running shots side by side, and one thread
per solve also keeps every reduction in a fixed order, so a shot gives the same arrays whichever
worker runs it.

Those variables are read once, when numpy's BLAS library is loaded, so they have to be set
before the worker imports numpy: the local pool sets them in the pool's initializer of freshly
*spawned* processes (a forked child would inherit the parent's already-loaded BLAS), and
``--scheduler local`` passes them to the Dask nannies, which set them before starting each
worker process. On an external cluster the workers are started by someone else; the task sets
the variables too, and the result records (``thread_env``) whether numpy was already loaded
when it did, so an ineffective setting is visible in the batch report.

A shot that fails validation, raises or diverges is recorded as such; the other shots still run.
On SIGINT or SIGTERM (``pipeline.run.interrupt``) the parent cancels the shots not started,
passes the signal to the local pool's workers, which write their running shots' checkpoints
(``pipeline.run.checkpoint``) and start no other, waits for them and raises ``Interrupted``;
on Dask the futures are cancelled and the cluster closed, and running shots keep their last
periodic checkpoint. With ``resume`` a worker skips a finished shot and continues a partial
one from its checkpoint.
This module imports neither numpy nor dask at import time (the spawned workers import it before
anything else), and dask only on the Dask path.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from pipeline.run import interrupt
from pipeline.run.interrupt import CHECKPOINT_EVERY
from pipeline.run.threads import THREAD_ENV, pin_threads, set_thread_env

STATUSES = ("ok", "diverged", "failed", "invalid")
DEFAULT_RETRIES = 1   # Dask only: re-run a shot whose worker died (not one that raised)


@dataclass(frozen=True)
class ShotJob:
    """One shot to run: the config file and overrides (workers re-load and re-validate it, so
    only strings cross process boundaries), the output root, the checkpoint cadence (frames,
    0 for none) and whether to resume."""

    index: int
    config: str
    overrides: tuple[str, ...]
    out: str
    checkpoint_every: int = CHECKPOINT_EVERY
    resume: bool = False


@dataclass
class BatchResult:
    """One shot's outcome. ``status`` is one of :data:`STATUSES`."""

    index: int
    config: str
    shot: str
    status: str
    frames: int = 0
    steps: int = 0
    wall_time: float = 0.0          # s, the shot's own time (build + simulate + export)
    max_strain: float = 0.0         # dimensionless
    message: str = ""
    outputs: list[str] = field(default_factory=list)
    report: str = ""
    worker: str = ""
    thread_env: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)   # the shot's report's

    @property
    def frames_per_second(self) -> float:
        return self.steps / self.wall_time if self.wall_time > 0 else 0.0

    def to_json(self) -> dict:
        return {**asdict(self), "frames_per_second": self.frames_per_second}


# --------------------------------------------------------------------------- collecting
def collect_configs(paths: Iterable[str | Path]) -> list[str]:
    """Every ``*.yaml`` in each given directory (sorted by name), and each given file, in the
    order given; duplicates (same resolved file) are kept once."""
    out: list[str] = []
    seen: set[Path] = set()
    for p in paths:
        p = Path(p)
        files = sorted(p.glob("*.yaml")) if p.is_dir() else [p]
        for f in files:
            key = f.resolve()
            if key not in seen:
                seen.add(key)
                out.append(str(f))
    return out


# --------------------------------------------------------------------------- worker side
_WORKER_ENV: dict = {}


def _pool_initializer() -> None:
    """ProcessPoolExecutor initializer: runs in each spawned worker before any task. A
    signal interrupts a running shot (``run_job``) and stops the worker taking another."""
    _WORKER_ENV.update(pin_threads())
    interrupt.install(defer=True)


def _finished(cfg, shot_dir: Path) -> dict | None:
    """The report of a shot that finished ok with this config and whose outputs all exist,
    else None."""
    from pipeline.config import config_hash

    try:
        report = json.loads((shot_dir / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if report.get("status") != "ok" or report.get("config_hash") != config_hash(cfg):
        return None
    # the outputs are the shot folder's files: the paths in the report are as the first run
    # named them, relative to its working folder (another folder's run, or a worker's, would
    # not find them there)
    written = report.get("written", [])
    return report if written and all((shot_dir / Path(p).name).is_file()
                                     for p in written) else None


def run_job(job: ShotJob) -> BatchResult:
    """Run one shot in this (worker) process. Never raises for a bad shot: validation errors,
    divergence and exceptions all become a :class:`BatchResult`."""
    env = dict(_WORKER_ENV) or pin_threads()
    worker = f"{os.uname().nodename}:{os.getpid()}"
    base = dict(index=job.index, config=job.config, worker=worker, thread_env=env)

    from pipeline.config import ConfigError, config_hash, load_config
    from pipeline.run import checkpoint
    from pipeline.run.runner import run_shot

    t0 = time.perf_counter()
    try:
        cfg = load_config(job.config, job.overrides)
    except ConfigError as exc:
        return BatchResult(shot=_shot_name(job.config), status="invalid", message=str(exc),
                           **base)
    shot_dir = Path(job.out) / cfg.shot
    resume = None
    if job.resume:
        done = _finished(cfg, shot_dir)
        if done is not None:
            return BatchResult(shot=cfg.shot, status="ok", frames=done["frames_baked"],
                               max_strain=done["max_strain"], message="finished already",
                               outputs=list(done["written"]),
                               report=str(shot_dir / "report.json"),
                               warnings=list(done.get("warnings", [])), **base)
        try:
            resume = checkpoint.load(shot_dir, config_hash(cfg), job.config)
        except checkpoint.CheckpointError as exc:
            return BatchResult(shot=cfg.shot, status="invalid", message=str(exc), **base)
    try:
        with interrupt.interruptible():
            res = run_shot(cfg, Path(job.out), source=job.config,
                           checkpoint_every=job.checkpoint_every, resume=resume)
    except (ConfigError, checkpoint.CheckpointError) as exc:  # a mesh the scene builder
        # cannot use; a checkpoint whose saved parts are not this scene's
        return BatchResult(shot=cfg.shot, status="invalid", message=str(exc),
                           wall_time=time.perf_counter() - t0, **base)
    except Exception as exc:        # recorded, not swallowed: status failed + the message
        report = Path(job.out) / cfg.shot / "report.json"
        return BatchResult(shot=cfg.shot, status="failed",
                           message=f"{type(exc).__name__}: {exc}",
                           wall_time=time.perf_counter() - t0,
                           report=str(report) if report.is_file() else "", **base)
    return BatchResult(shot=res.shot, status=res.status, frames=res.frames, steps=res.steps,
                       wall_time=res.wall_time, max_strain=res.max_strain, message=res.message,
                       outputs=list(res.outputs), report=res.report,
                       warnings=list(res.warnings), **base)


def _shot_name(config: str) -> str:
    """Best-effort shot name of a config that failed validation: its ``shot:`` key if that
    much parses, else the file's stem."""
    import yaml

    try:
        data = yaml.safe_load(Path(config).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):   # reported by load_config already
        data = None
    if isinstance(data, dict) and isinstance(data.get("shot"), str):
        return data["shot"]
    return Path(config).stem


# --------------------------------------------------------------------------- parent side
def _validate(jobs: Sequence[ShotJob]) -> tuple[list[ShotJob], list[BatchResult]]:
    """Validate every config up front: invalid ones (and a second config reusing a shot name,
    which would overwrite the first one's outputs) become results, the rest run."""
    from pipeline.config import ConfigError, load_config

    runnable: list[ShotJob] = []
    invalid: list[BatchResult] = []
    owner: dict[str, str] = {}
    for job in jobs:
        try:
            cfg = load_config(job.config, job.overrides)
        except ConfigError as exc:
            invalid.append(BatchResult(job.index, job.config, _shot_name(job.config),
                                       "invalid", message=str(exc)))
            continue
        if cfg.shot in owner:
            invalid.append(BatchResult(job.index, job.config, cfg.shot, "invalid",
                                       message=f"shot name '{cfg.shot}' is also used by "
                                               f"{owner[cfg.shot]}"))
            continue
        owner[cfg.shot] = job.config
        runnable.append(job)
    return runnable, invalid


def _crashed(job: ShotJob, exc: BaseException) -> BatchResult:
    """A shot whose worker process died or could not run it at all."""
    return BatchResult(job.index, job.config, _shot_name(job.config), "failed",
                       message=f"worker error: {type(exc).__name__}: {exc}")


def _run_local(jobs: Sequence[ShotJob], n_jobs: int,
               on_done: Callable[[BatchResult], None]) -> list[BatchResult]:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    results = []
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(1, min(n_jobs, len(jobs))), mp_context=ctx,
                             initializer=_pool_initializer) as pool:
        futures = {pool.submit(run_job, job): job for job in jobs}
        try:
            for fut in as_completed(futures):
                try:
                    res = fut.result()
                except Exception as exc:   # BrokenProcessPool etc.: this shot failed, go on
                    res = _crashed(futures[fut], exc)
                results.append(res)
                on_done(res)
        except interrupt.Interrupted as exc:
            for fut in futures:
                fut.cancel()
            for worker in multiprocessing.active_children():   # the pool's processes
                with contextlib.suppress(ProcessLookupError):
                    os.kill(worker.pid, exc.signum)
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return results


class SchedulerError(RuntimeError):
    """``--scheduler`` names no Dask scheduler that can be reached (nothing ran)."""


# seconds a Dask scheduler address may take to answer (distributed waits 30 s by default,
# and forever for a server that answers but is not a scheduler)
SCHEDULER_TIMEOUT = 10


def _run_dask(jobs: Sequence[ShotJob], n_jobs: int, scheduler: str, retries: int,
              on_done: Callable[[BatchResult], None]) -> list[BatchResult]:
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler == "local":
        # The nannies set `env` before spawning each worker process, i.e. before numpy loads.
        cluster = LocalCluster(n_workers=max(1, n_jobs), threads_per_worker=1, processes=True,
                               env=dict(THREAD_ENV), dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT)
        except Exception as exc:   # unreachable, not an address, or not a Dask scheduler
            # (a web server answered with garbage that distributed tried to allocate 3 EiB
            # for); KeyboardInterrupt is not an Exception and stays an interrupt
            raise SchedulerError(f"cannot connect to the Dask scheduler {scheduler!r} "
                                 f"({type(exc).__name__}: {exc}); give tcp://host:port of a "
                                 f"running scheduler, or 'local'") from exc
    results = []
    try:
        keys = [f"muslin-{job.index}-{Path(job.config).stem}" for job in jobs]
        futures = client.map(run_job, list(jobs), key=keys, retries=retries, pure=False)
        by_key = {f.key: job for f, job in zip(futures, jobs, strict=True)}
        try:
            for fut in as_completed(futures):
                try:
                    res = fut.result()
                except Exception as exc:   # KilledWorker after the retries, lost worker, ...
                    res = _crashed(by_key[fut.key], exc)
                results.append(res)
                on_done(res)
        except interrupt.Interrupted:
            client.cancel(futures)
            raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return results


def run_batch(configs: Sequence[str], out: Path, *, jobs: int | None = None,
              scheduler: str | None = None, overrides: Sequence[str] = (),
              retries: int = DEFAULT_RETRIES,
              on_done: Callable[[BatchResult], None] | None = None,
              checkpoint_every: int = CHECKPOINT_EVERY, resume: bool = False) -> dict:
    """Validate and run every config; write ``<out>/batch_report.json``; return the report.

    Parameters
    ----------
    configs : sequence of str
        Config files (see :func:`collect_configs` for directories).
    out : Path
        Output root; each shot writes ``<out>/<shot>/``.
    jobs : int, optional
        Parallel workers (default ``os.cpu_count()``).
    scheduler : str, optional
        None: a local spawn process pool. ``"local"``: a Dask ``LocalCluster`` of ``jobs``
        single-threaded worker processes. Otherwise a Dask scheduler address
        (``tcp://host:port``); the workers must be able to import muslin and write to ``out``.
    overrides : sequence of str
        ``--set`` overrides applied to every config.
    retries : int
        Dask only: how often to re-run a shot whose worker was lost.
    on_done : callable, optional
        Called with each :class:`BatchResult` as it completes (invalid ones first).
    checkpoint_every : int
        Frames between each shot's checkpoints (0: none).
    resume : bool
        Skip finished shots (report ok for the same config hash, every output present) and
        continue partial ones from their checkpoints.
    """
    from pipeline.io.atomic import write_text_atomic

    out = Path(out)
    n_jobs = jobs or os.cpu_count() or 1
    on_done = on_done or (lambda r: None)
    t0 = time.perf_counter()
    all_jobs = [ShotJob(i, c, tuple(overrides), str(out), checkpoint_every, resume)
                for i, c in enumerate(configs)]
    runnable, results = _validate(all_jobs)
    for r in results:
        on_done(r)
    if runnable:
        if scheduler is None:
            results += _run_local(runnable, n_jobs, on_done)
        else:
            results += _run_dask(runnable, n_jobs, scheduler, retries, on_done)
    results.sort(key=lambda r: r.index)
    counts = {s: sum(r.status == s for r in results) for s in STATUSES}
    report = {
        "scheduler": scheduler or "process_pool", "jobs": n_jobs, "out": str(out),
        "overrides": list(overrides), "wall_time": time.perf_counter() - t0,
        "counts": counts, "ok": counts["ok"] == len(results),
        "threads_pinned": all(r.thread_env.get("effective", False) for r in results
                              if r.thread_env),
        "shots": [r.to_json() for r in results],
    }
    write_text_atomic(out / "batch_report.json", json.dumps(report, indent=1))
    report["results"] = results
    return report


def summary_table(results: Sequence[BatchResult]) -> str:
    """Plain-text table: shot, status, frames, wall time, frames/s, max strain, message."""
    head = ("shot", "status", "frames", "wall s", "frames/s", "max strain", "message")
    rows = [(r.shot, r.status, str(r.frames), f"{r.wall_time:.2f}",
             f"{r.frames_per_second:.1f}", f"{r.max_strain:.3g}",
             r.message.splitlines()[0] if r.message else "") for r in results]
    widths = [max(len(x) for x in col) for col in zip(head, *rows, strict=False)]
    widths[-1] = 0   # the message is not padded
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()
             for row in (head, *rows)]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


__all__ = ["THREAD_ENV", "BatchResult", "SchedulerError", "ShotJob", "collect_configs",
           "run_batch", "run_job", "pin_threads", "set_thread_env", "summary_table"]
