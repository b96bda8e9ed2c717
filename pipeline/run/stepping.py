"""The stepping loop every run goes through: one integrator from a state over frames ×
substeps.

Beyond ``Integrator.step`` a run of frames needs exact frame times, the frame and substep of
a divergence, the solver work of each frame and the time spent in the steps themselves (not
in what the caller does with the frames); ``step_frames`` does these once for the shot
runner, the bench and the studies.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from solvers.integrators import Integrator
from solvers.integrators.adaptive import SubstepController
from solvers.model import State
from solvers.monitor import DivergenceError


@dataclass
class FrameWork:
    """What the steps of one frame cost.

    iterations : solver iterations summed over the frame's substeps (``last_iterations``).
    residual : the largest solver residual of the substeps (``last_residual``).
    seconds : s inside ``Integrator.step`` for this frame (rejected attempts included).
    substeps : the steps the frame took (its last attempt's, with a controller).
    error_estimate : m, the summed local error estimates of the frame's steps (NaN for an
        integrator without an estimate).
    attempts : how many times the frame was taken (more than 1 where a controller redid it).
    """

    iterations: int = 0
    residual: float = 0.0
    seconds: float = 0.0
    substeps: int = 0
    error_estimate: float = float("nan")
    attempts: int = 1


@dataclass
class Stepped:
    """The outcome of ``step_frames``.

    state : the state after the last completed frame (the initial state if none completed).
    frames : frames completed (each with all its substeps and its ``on_frame`` call).
    seconds : s inside ``Integrator.step`` over the run, a step that raised included.
    divergence : the DivergenceError that ended the run, with ``frame`` and ``substep`` set
        on it, or None.
    stopped : whether ``on_frame`` ended the run.
    """

    state: State
    frames: int
    seconds: float
    divergence: DivergenceError | None = None
    stopped: bool = False


def _frame(integ: Integrator, state: State, h: float, n: int, work: FrameWork) -> State:
    """``n`` steps of ``h`` from ``state`` (``Integrator.advance`` where the method has it),
    adding their cost to ``work``; a DivergenceError propagates with ``substep`` set."""
    t0 = time.perf_counter()
    try:
        fast = integ.advance(state, h, n)
    except DivergenceError as exc:
        exc.substep = n - 1
        work.seconds += time.perf_counter() - t0
        raise
    if fast is not None:
        work.seconds += time.perf_counter() - t0
        work.iterations += n * integ.last_iterations
        work.residual = max(work.residual, integ.last_residual)
        work.error_estimate = integ.frame_error
        work.substeps = n
        return fast
    work.seconds += time.perf_counter() - t0
    error = 0.0
    new = state
    for sub in range(n):
        t0 = time.perf_counter()
        try:
            new = integ.step(new, h)
        except DivergenceError as exc:
            exc.substep = sub
            work.seconds += time.perf_counter() - t0
            raise
        work.seconds += time.perf_counter() - t0
        work.iterations += integ.last_iterations
        work.residual = max(work.residual, integ.last_residual)
        error += integ.error_estimate
    work.error_estimate = error
    work.substeps = n
    return new


def step_frames(integ: Integrator, state: State, h: float, frames: Iterable[int],
                substeps: int = 1, frame_time: Callable[[int], float] | None = None,
                on_frame: Callable[[int, State, FrameWork], bool | None] | None = None,
                controller: SubstepController | None = None) -> Stepped:
    """Step ``integ`` from ``state`` by ``h`` s, ``substeps`` times for each frame number in
    ``frames``.

    Parameters
    ----------
    integ : the integrator; its ``last_iterations``, ``last_residual`` and
        ``error_estimate`` are read after every step.
    state : the state at the start (the frame before the first of ``frames``).
    h : s, the substep (with a controller, a frame lasts ``h * substeps``).
    frames : the frame numbers to reach, in order; they label the frames for ``on_frame``
        and ``frame_time`` and do not enter the arithmetic otherwise.
    substeps : steps per frame.
    frame_time : s, the exact time of a frame number. After a frame's substeps the state is
        rebuilt with that time, since ``substeps`` additions of ``h`` drift from it in
        floating point. None keeps the time the steps reach (and the state object the
        integrator returned).
    on_frame : called as ``on_frame(frame, state, work)`` after each frame; a true return
        value ends the run after that frame.
    controller : a ``SubstepController`` that chooses each frame's substeps (``substeps: auto``):
        a frame it rejects, or one that diverges while it can still add substeps, is redone
        from the frame's start. With step doubling the frame is taken at half the substeps
        first, then at all of them (kept), both from the frame's start.

    Returns
    -------
    Stepped. A DivergenceError from a step ends the run and is returned (``divergence``),
    not raised; any other exception propagates.
    """
    seconds = 0.0
    done = 0
    frame_dt = h * substeps
    # the terms whose state the steps change (plastic rest shapes): a frame the controller
    # takes more than once (a rejected attempt, step doubling's coarse pass) starts each time
    # from the state they had at the frame's start, so only the kept steps creep
    plastic = [t for t in integ.model.terms if t.plastic] if controller is not None else []
    for frame in frames:
        work = FrameWork()
        attempts = 0
        start = [t.get_state() for t in plastic]

        def rewind():
            for term, saved in zip(plastic, start, strict=True):
                term.set_state(saved)

        while True:
            attempts += 1
            if attempts > 1:
                rewind()
            n = controller.propose(state) if controller is not None else substeps
            step = frame_dt / n if controller is not None else h
            try:
                if controller is not None and controller.doubling:
                    coarse = _frame(integ, state, 2.0 * step, n // 2, work)
                    rewind()
                    new = _frame(integ, state, step, n, work)
                    d = new.x - coarse.x
                    work.error_estimate = float(np.sqrt(np.mean(np.einsum("ij,ij->i", d, d)))
                                                / (2.0 ** integ.order - 1.0))
                else:
                    new = _frame(integ, state, step, n, work)
            except DivergenceError as exc:
                # a divergence with a cause other than the step (pins pulled apart) is
                # not redone with more substeps: no step helps
                if (controller is not None and exc.cause is None
                        and not controller.diverged(frame, n, str(exc.kind))):
                    continue
                exc.frame = frame
                return Stepped(state, done, seconds + work.seconds, exc)
            if controller is None or controller.judge(frame, n, work.error_estimate):
                break
        work.attempts = attempts
        seconds += work.seconds
        if frame_time is not None:
            new = type(new)(new.x, new.v, frame_time(frame))
        state = new
        done += 1
        if on_frame is not None and on_frame(frame, state, work):
            return Stepped(state, done, seconds, stopped=True)
    return Stepped(state, done, seconds)


__all__ = ["FrameWork", "Stepped", "step_frames"]
