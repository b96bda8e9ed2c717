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

from solvers.integrators import Integrator
from solvers.model import State
from solvers.monitor import DivergenceError


@dataclass
class FrameWork:
    """What the steps of one frame cost.

    iterations : solver iterations summed over the frame's substeps (``last_iterations``).
    residual : the largest solver residual of the substeps (``last_residual``).
    seconds : s inside ``Integrator.step`` for this frame.
    """

    iterations: int = 0
    residual: float = 0.0
    seconds: float = 0.0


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


def step_frames(integ: Integrator, state: State, h: float, frames: Iterable[int],
                substeps: int = 1, frame_time: Callable[[int], float] | None = None,
                on_frame: Callable[[int, State, FrameWork], bool | None] | None = None
                ) -> Stepped:
    """Step ``integ`` from ``state`` by ``h`` s, ``substeps`` times for each frame number in
    ``frames``.

    Parameters
    ----------
    integ : the integrator; its ``last_iterations`` and ``last_residual`` are read after
        every step.
    state : the state at the start (the frame before the first of ``frames``).
    h : s, the substep.
    frames : the frame numbers to reach, in order; they label the frames for ``on_frame``
        and ``frame_time`` and do not enter the arithmetic otherwise.
    substeps : steps per frame.
    frame_time : s, the exact time of a frame number. After a frame's substeps the state is
        rebuilt with that time, since ``substeps`` additions of ``h`` drift from it in
        floating point. None keeps the time the steps reach (and the state object the
        integrator returned).
    on_frame : called as ``on_frame(frame, state, work)`` after each frame; a true return
        value ends the run after that frame.

    Returns
    -------
    Stepped. A DivergenceError from a step ends the run and is returned (``divergence``),
    not raised; any other exception propagates.
    """
    seconds = 0.0
    done = 0
    for frame in frames:
        work = FrameWork()
        new = state
        for sub in range(substeps):
            t0 = time.perf_counter()
            try:
                new = integ.step(new, h)
            except DivergenceError as exc:
                exc.frame, exc.substep = frame, sub
                return Stepped(state, done, seconds + work.seconds + time.perf_counter() - t0,
                               exc)
            work.seconds += time.perf_counter() - t0
            work.iterations += integ.last_iterations
            work.residual = max(work.residual, integ.last_residual)
        seconds += work.seconds
        if frame_time is not None:
            new = type(new)(new.x, new.v, frame_time(frame))
        state = new
        done += 1
        if on_frame is not None and on_frame(frame, state, work):
            return Stepped(state, done, seconds, stopped=True)
    return Stepped(state, done, seconds)


__all__ = ["FrameWork", "Stepped", "step_frames"]
