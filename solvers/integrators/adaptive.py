"""Substeps chosen frame by frame from an integrator's embedded error estimate, so that a bake
meets a tolerance at the least cost (``substeps: auto``), as ``scipy.integrate.solve_ivp``
chooses its steps from rtol/atol.

The tolerance is in metres, RMS over the vertices, and budgets the local error per unit of
simulated time: the steps of a frame of ``Δt`` seconds may add at most ``tolerance · Δt /
HORIZON`` of estimated local error (the sum of the steps' ``error_estimate``), so that over
``HORIZON`` seconds of motion the local errors add up to the tolerance. Errors a motion
amplifies afterwards (a sheet that buckles, chaotic folding) are beyond any step controller;
the bench measures the true error against the tolerance asked (README, Accuracy).

The estimate is the one the integrator embeds in its steps (Verlet: ``h²/6 |a' - a|``), or,
for first-order implicit methods, step doubling: the frame is taken at n/2 and at n substeps
from the same start, and ``|x_n - x_{n/2}| / (2^p - 1)`` (Richardson) estimates the error of
the kept n-substep result. (An embedded estimate of backward Euler's position error misses
the numerical damping of its velocities, which is what makes large implicit steps fall in
slow motion.) A frame whose estimate exceeds twice its budget is redone with more substeps
(the rejected work counts); a frame that diverges is redone with twice the substeps.
Explicit methods never take fewer substeps than their stability limit at the fastest mode
(power iteration, see ``solvers.monitor.fastest_frequency``), shrunk by that mode's damping
(``mode_damping``, ``damped_extent``), with a margin; a frame that diverges at that floor
raises it for the frames after. The controller's state is saved in checkpoints
(``get_state``), so a resumed bake takes the uninterrupted one's substeps.
"""

from __future__ import annotations

import math

import numpy as np

from solvers.forces import check_state_keys
from solvers.model import State
from solvers.monitor import damped_extent, fastest_frequency, mode_damping

from .base import Integrator

HORIZON = 3.0                 # s of motion over which the local errors add to the tolerance
DEFAULT_TOLERANCE = 0.01      # m, RMS over the vertices
STABILITY_MARGIN = 0.9        # explicit steps at most this fraction of the stability limit
SAFETY = 1.2                  # substeps chosen this much above the predicted need
MAX_GROWTH = 5.0              # a redone frame takes at most this many times the substeps
                              # (scipy's MIN_FACTOR 0.2: an estimate of an unstable frame is
                              # no measure of the step it needs)
MAX_SUBSTEPS = 1 << 20        # per frame, explicit methods (their stability limit sets it)
MAX_IMPLICIT_SUBSTEPS = 4096  # per frame, implicit methods (each step is a sparse solve)


class SubstepController:
    """The substeps of each frame for ``integ``.

    Parameters
    ----------
    integ : an integrator with ``has_error_estimate``.
    frame_dt : s, the length of a frame.
    tolerance : m, RMS over the vertices (see the module).
    max_substeps : the most substeps a frame may take (default ``MAX_IMPLICIT_SUBSTEPS`` for
        implicit methods, ``MAX_SUBSTEPS`` for explicit ones); a frame that needs more is
        taken at this many and reported in ``warnings``.

    Attributes
    ----------
    warnings : (frame, message) of every frame whose tolerance was not met.
    rejected : frames redone (estimate over budget, or a divergence).
    """

    def __init__(self, integ: Integrator, frame_dt: float, tolerance: float = DEFAULT_TOLERANCE,
                 max_substeps: int | None = None):
        if integ.error_control is None:
            raise ValueError(f"{integ.name} has no error estimate; substeps: auto needs one of "
                             f"the integrators that have one")
        # step doubling: the frame at n/2 and at n substeps, n even
        self.doubling = integ.error_control == "doubling"
        if not tolerance > 0:
            raise ValueError(f"error tolerance must be > 0 m, got {tolerance!r}")
        self.integ = integ
        self.frame_dt = float(frame_dt)
        self.tolerance = float(tolerance)
        self.budget = self.tolerance * self.frame_dt / HORIZON
        if max_substeps is None:
            max_substeps = MAX_IMPLICIT_SUBSTEPS if integ.implicit else MAX_SUBSTEPS
        self.max_substeps = int(max_substeps)
        # the exponent of the frame's estimate in the substep
        self.order = max(int(integ.estimate_order or integ.order), 1)
        self.n: int | None = None   # substeps of the next frame, once there is an estimate
        self.floor = 1
        # the floor's factor, above 1 once a frame diverged at or above the floor
        self.floor_scale = 1.0
        self._mode = None
        self.warnings: list[tuple[int, str]] = []
        self.rejected = 0

    STATE_KEYS = ("n", "floor_scale", "mode", "rejected", "warning_frames", "warning_texts")

    def get_state(self) -> dict[str, np.ndarray]:
        """What the controller carries from frame to frame (the next frame's substeps, the
        floor's factor, the fastest mode's shape, the rejected frames and the warnings), as
        arrays, for a checkpoint: a resumed bake takes the substeps the uninterrupted one
        would."""
        return {"n": np.int64(-1 if self.n is None else self.n),
                "floor_scale": np.float64(self.floor_scale),
                "mode": np.zeros((0, 3)) if self._mode is None else np.array(self._mode),
                "rejected": np.int64(self.rejected),
                "warning_frames": np.array([f for f, _ in self.warnings], np.int64),
                "warning_texts": np.array([t for _, t in self.warnings], dtype=str)}

    def set_state(self, saved) -> None:
        """Restore what ``get_state`` returned (a ValueError naming wrong keys)."""
        check_state_keys(self, saved)
        n = int(saved["n"])
        self.n = None if n < 0 else n
        self.floor_scale = float(saved["floor_scale"])
        mode = np.asarray(saved["mode"], np.float64)
        self._mode = mode.copy() if mode.size else None
        self.rejected = int(saved["rejected"])
        frames = np.atleast_1d(saved["warning_frames"])
        texts = np.atleast_1d(saved["warning_texts"])
        self.warnings = [(int(f), str(t)) for f, t in zip(frames, texts, strict=True)]

    def stability_floor(self, state: State) -> int:
        """The fewest substeps an explicit method can take this frame (1 for implicit ones):
        ``Δt ω_max / (margin · extent · (√(1 + ζ²) - ζ))``, ω_max re-estimated from the last
        mode shape and ζ that mode's damping ratio (dampers shrink the stable step: at 5 % of
        critical damping a floor without them diverged every frame), raised by
        ``floor_scale`` after a frame diverged at or above it."""
        extent = self.integ.stability_extent
        if self.integ.implicit or extent is None:
            return 1
        model = self.integ.model
        omega, self._mode = fastest_frequency(model, state.x, state.t, start=self._mode)
        zeta = mode_damping(model, state.x, state.v, state.t, self._mode, omega)
        limit = self.frame_dt * omega / (STABILITY_MARGIN * extent * damped_extent(zeta))
        return max(1, math.ceil(self.floor_scale * limit))

    def propose(self, state: State) -> int:
        """The substeps to try for the frame starting at ``state``."""
        self.floor = min(self.stability_floor(state), self.max_substeps)
        if self.n is None:
            # no estimate yet: the stability floor, or a few steps for an implicit method
            self.n = max(self.floor, 1 if self.floor > 1 else 4)
        n = int(min(max(self.n, self.floor), self.max_substeps))
        return n + n % 2 if self.doubling else n

    def judge(self, frame: int, n: int, error: float) -> bool:
        """Whether a frame taken in ``n`` substeps with summed estimate ``error`` (m) is kept;
        sets the substeps of the next attempt or frame."""
        if not np.isfinite(error):
            self.rejected += 1
            self.n = min(2 * n, self.max_substeps)
            return n >= self.max_substeps
        ratio = error / self.budget
        need = n * (max(ratio, 1e-12) ** (1.0 / self.order)) * SAFETY
        if ratio > 2.0 and n < self.max_substeps:
            self.rejected += 1
            self.n = min(max(math.ceil(min(need, MAX_GROWTH * n)), n + 1), self.max_substeps)
            return False
        if ratio > 1.0 and n >= self.max_substeps:
            self.warnings.append((frame, f"frame {frame}: error estimate {error:.3g} m exceeds "
                                         f"its budget {self.budget:.3g} m at the substep cap "
                                         f"({self.max_substeps}); the tolerance "
                                         f"{self.tolerance:g} m is not met"))
        # grow as needed, shrink at most by half a frame
        self.n = int(min(max(math.ceil(need), n // 2, 1), self.max_substeps))
        return True

    def diverged(self, frame: int, n: int, reason: str) -> bool:
        """A frame in ``n`` substeps diverged: retry with twice as many (False), or, at the cap,
        give up (True: the caller reports the divergence)."""
        if n >= self.max_substeps:
            return True
        self.rejected += 1
        if self.floor > 1 and n >= self.floor:
            # the estimated limit was not stable here: later frames start where this one is
            # redone, not back at the count that diverged
            self.floor_scale *= 2.0 * n / self.floor
        self.n = min(2 * n, self.max_substeps)
        self.warnings.append((frame, f"frame {frame}: {reason} at {n} substeps; redone at "
                                     f"{self.n}"))
        return False
