"""The true motion of a model: the equations of motion solved at a step shown converged, and
the frames over which that solution is well defined.

A bake's error is its distance from this motion, not from another method at the same step.
``true_motion`` integrates the model with velocity Verlet (second order, compiled where the
model allows) at twice its stability limit, and again at half that many substeps:
where the two differ by no more than ``CONVERGED`` at a frame, the finer one is the truth
there. Cloth motion can be chaotic (an undamped sheet buckles, and a 1e-6 m change of the
start grows 10⁵-fold), so the truth is only *predictable* over the first frames: the run is
repeated from a start moved by ``PERTURBATION`` at every free vertex, and the window ends
before the first frame where the two runs are more than ``WINDOW_DRIFT`` apart (RMS over the
vertices). Errors are measured over that window; the last frame counts too where the shot
comes to rest (its motion no longer depends on small differences). The truth's own error is
about a third of its halving distance (``Truth.resolution``, Richardson's estimate for a
second-order method): a smaller error against it says only "at least this close".
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.io.atomic import atomic_path
from pipeline.run.stepping import step_frames
from solvers.integrators import make_integrator
from solvers.integrators.adaptive import STABILITY_MARGIN
from solvers.model import ClothModel
from solvers.monitor import fastest_frequency

CONVERGED = 5e-4        # m: halving the step changes no frame of the window by more
WINDOW_DRIFT = 5e-4     # m: a perturbed start drifts less than this inside the window
PERTURBATION = 1e-6     # m, at every free vertex, in a random direction (fixed seed)
REST_SPEED = 1e-3       # m/s: RMS speed under which the last frame is at rest
STEPS_OVER_LIMIT = 2    # the truth's substeps, in multiples of the stability limit's


def rms(a: np.ndarray) -> np.ndarray:
    """RMS over the vertices (axis -2) of vectors (..., n, 3)."""
    return np.sqrt(np.mean(np.sum(np.asarray(a) ** 2, axis=-1), axis=-1))


@dataclass(frozen=True)
class Truth:
    """The true motion over frames 0..F (0 is the start).

    positions : (F + 1, n, 3) m, the finer run.
    substeps : its substeps a frame.
    halving : (F + 1,) m, RMS distance of the finer run from the one at half its substeps.
    drift : (F + 1,) m, RMS distance of the perturbed run from the unperturbed one at the
        same (coarser) substeps.
    window : the last frame index of the predictable window (frames 1..window).
    at_rest : whether the last frame is at rest (then it is compared too).
    seconds : s, the time it took (when it was computed, for a cached truth).
    cached : whether it was read back from a cache file.
    """

    positions: np.ndarray
    substeps: int
    halving: np.ndarray
    drift: np.ndarray
    window: int
    at_rest: bool
    seconds: float
    cached: bool = False

    @property
    def frames(self) -> int:
        return len(self.positions) - 1

    @property
    def resolution(self) -> float:
        """The truth's own error over the window, m: a third of the halving distance (for a
        second-order method the finer run's error is ``(coarse - fine) / (2² - 1)``). Errors
        below it are not resolved."""
        return float(self.halving[:self.window + 1].max()) / 3.0

    def errors(self, positions) -> dict:
        """The error of a bake's frames 0..k (k + 1, n, 3) against the truth: the RMS error
        (m) of every window frame it reached, its worst (``worst``, at ``worst_frame``), and
        the last frame's (``final``, where the shot comes to rest and the bake reached it;
        else None)."""
        positions = np.asarray(positions)
        k = min(len(positions) - 1, self.window)
        per_frame = rms(positions[1:k + 1] - self.positions[1:k + 1])
        worst = int(np.argmax(per_frame)) + 1 if len(per_frame) else 0
        final = None
        if self.at_rest and len(positions) - 1 >= self.frames:
            final = float(rms(positions[self.frames] - self.positions[-1]))
        return {"per_frame": per_frame, "worst": float(per_frame.max()) if k else math.nan,
                "worst_frame": worst, "final": final, "frames": k}


def stability_substeps(model: ClothModel, fps: float) -> int:
    """Verlet's fewest stable substeps a frame at the rest shape's fastest mode, with the
    controller's margin (``solvers.integrators.adaptive.STABILITY_MARGIN``)."""
    omega, _ = fastest_frequency(model, model.mesh.rest)
    return max(1, math.ceil(omega / (fps * 2.0 * STABILITY_MARGIN)))


class _Verlet:
    """Verlet at ``substeps`` a frame from a start, one frame at a time."""

    def __init__(self, model, fps, substeps, x0=None):
        self.integ = make_integrator("verlet", model)
        self.state = model.initial_state(x=x0)
        self.h = 1.0 / (fps * substeps)
        self.substeps = substeps
        self.frames = [self.state.x.copy()]

    def frame(self, number):
        run = step_frames(self.integ, self.state, self.h, [number], self.substeps)
        if run.divergence is not None:
            raise RuntimeError(f"the truth at {self.substeps} substeps a frame diverged: "
                               f"{run.divergence}")
        self.state = run.state
        self.frames.append(self.state.x.copy())


def true_motion(model: ClothModel, fps: float, frames: int, substeps: int | None = None,
                to_end: bool = False, cache: Path | None = None) -> Truth:
    """The truth of ``model`` over ``frames`` frames at ``fps`` (see the module).

    ``substeps``: the finer run's (default ``STEPS_OVER_LIMIT`` times the stability limit);
    the coarser and the perturbed runs take half as many. ``to_end``: run every frame (for a
    shot that may come to rest); otherwise the runs stop one frame after the window.
    ``cache``: an .npz file that keeps the result (written atomically; read back only when
    it was computed for the same model, frames, step and constants, else computed afresh).
    """
    fine = int(substeps or STEPS_OVER_LIMIT * stability_substeps(model, fps))
    fine += fine % 2
    key = _cache_key(model, fps, frames, fine, to_end)
    if cache is not None and Path(cache).is_file():
        with np.load(cache) as z:
            if "key" in z.files and str(z["key"]) == key:
                return Truth(z["positions"], int(z["substeps"]), z["halving"], z["drift"],
                             int(z["window"]), bool(z["at_rest"]), float(z["seconds"]),
                             cached=True)
        # another model, other frames or constants, or an older file: computed afresh
    t0 = time.perf_counter()
    direction = np.random.default_rng(0).standard_normal((model.n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    x0 = model.initial_state().x + PERTURBATION * direction * model.free[:, None]
    runs = [_Verlet(model, fps, n, x) for n, x in ((fine, None), (fine // 2, None),
                                                   (fine // 2, x0))]
    truth, coarse, moved = runs
    for frame in range(1, frames + 1):
        for run in runs:
            run.frame(frame)
        if not to_end and rms(moved.frames[-1] - coarse.frames[-1]) > WINDOW_DRIFT:
            break
    positions = np.array(truth.frames)
    halving = rms(positions - np.array(coarse.frames))
    drift = rms(np.array(moved.frames) - np.array(coarse.frames))
    bad = np.flatnonzero((drift > WINDOW_DRIFT) | (halving > CONVERGED))
    window = int(bad[0]) - 1 if bad.size else len(positions) - 1
    v = truth.state.v
    speed = float(np.sqrt(np.sum(model.mass[:, None] * v * v) / np.sum(model.mass)))
    at_rest = bool(to_end and speed < REST_SPEED)
    out = Truth(positions, fine, halving, drift, max(window, 0), at_rest,
                time.perf_counter() - t0)
    if cache is not None:
        with atomic_path(Path(cache)) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, positions=out.positions, substeps=out.substeps, halving=out.halving,
                     drift=out.drift, window=out.window, at_rest=out.at_rest,
                     seconds=out.seconds, key=key)
    return out


def _cache_key(model: ClothModel, fps: float, frames: int, substeps: int, to_end: bool) -> str:
    """What a cached truth must have been computed for: the model (its rest shape, start,
    masses, pins and its forces at a fixed moving state, so any change of a stiffness, damping,
    gravity or drag shows), the frames, rate and step, and this module's constants."""
    rng = np.random.default_rng(1)
    x = model.mesh.rest + 1e-2 * rng.standard_normal(model.mesh.rest.shape)
    v = rng.standard_normal(x.shape)
    digest = hashlib.sha256()
    for a in (model.mesh.rest, model.initial_state().x, model.mass, model.free,
              model.forces(x, v, 0.5)):
        digest.update(np.ascontiguousarray(a).tobytes())
    digest.update(repr((float(fps), int(frames), int(substeps), bool(to_end), CONVERGED,
                        WINDOW_DRIFT, PERTURBATION, REST_SPEED, STABILITY_MARGIN)).encode())
    return digest.hexdigest()


__all__ = ["CONVERGED", "PERTURBATION", "Truth", "WINDOW_DRIFT", "rms", "stability_substeps",
           "true_motion"]
