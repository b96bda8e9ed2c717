"""Extended position-based dynamics (XPBD) with small steps: the springs as compliant distance
constraints, everything else explicit.

Macklin, Müller, Chentanez (2016), "XPBD: Position-Based Simulation of Compliant Constrained
Dynamics"; Macklin, Storey, Lu, Terdiman, Chentanez, Jeschke, Müller (2019), "Small Steps in
Physics Simulation" (one constraint pass a substep, many substeps); Kim, Chentanez, Müller
(2012), "Long Range Attachments - A Method to Simulate Inextensible Clothing in Computer
Games" (the tethers).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from solvers import kernels
from solvers.attachments import AttachmentSpring
from solvers.fem import Membrane
from solvers.forces import AirDrag, Gravity, SpringSet
from solvers.model import State
from solvers.tethers import SoftPins, Stitches

from .base import Integrator
from .explicit import constant_accelerations, spring_arrays
from .options import STRAIN_LIMIT, Option, declare

_NO_TETHERS = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))


def tethers_asked(opts) -> bool:
    """Whether xpbd's options (``tethers``, ``strain_limit``) ask for tethers: they are on and
    the strain limit, their slack, is above 0. They are built where the pins also keep their
    distances (``Pins.rigid``)."""
    return bool(opts["tethers"]) and float(opts["strain_limit"]) > 0


def pin_tethers(model, slack: float):
    """``(vertex, pin, longest)``: each free vertex that a path of springs joins to a pin, the
    nearest pin along the springs' rest lengths (Dijkstra from the pins), and ``(1 + slack)``
    times that path's rest length. Empty without pins or springs."""
    pins = model.pins.indices
    if not len(pins) or not model.springs:
        return _NO_TETHERS
    ei, ej, l0, _, _ = spring_arrays(model)
    n = model.n
    # one edge per vertex pair, the shortest of its springs (a bend spring can join the same
    # pair as a structural one; a sparse matrix would add their lengths)
    lo, hi = np.minimum(ei, ej), np.maximum(ei, ej)
    order = np.lexsort((l0, hi, lo))
    key = lo[order] * n + hi[order]
    first = order[np.concatenate([[True], key[1:] != key[:-1]])] if len(key) else order
    ei, ej, l0 = lo[first], hi[first], l0[first]
    graph = coo_matrix((np.concatenate([l0, l0]), (np.concatenate([ei, ej]),
                                                    np.concatenate([ej, ei]))),
                       shape=(n, n)).tocsr()
    dist, _, source = dijkstra(graph, indices=pins, min_only=True, return_predecessors=True)
    keep = np.flatnonzero(model.free & np.isfinite(dist) & (source >= 0))
    return (keep.astype(np.int64), source[keep].astype(np.int64),
            (1.0 + slack) * dist[keep])


def two_halves(rest: np.ndarray, ei: np.ndarray, ej: np.ndarray) -> np.ndarray:
    """Each spring's part of the parallel sweep: 0 or 1 where both its ends lie in that half
    of the rest mesh (split at the median along its longest extent), 2 between the halves."""
    n = len(rest)
    side = np.zeros(n, np.int64)
    if n:
        axis = int(np.argmax(np.ptp(rest, axis=0)))
        side[np.argsort(rest[:, axis], kind="stable")[n // 2:]] = 1
    return np.where(side[ei] == side[ej], side[ei], 2)


def _cuts(parts: np.ndarray) -> np.ndarray:
    """``(0, c1, c2, m)``: where each part's run starts and ends in ``parts`` (sorted)."""
    return np.concatenate([[0], np.cumsum(np.bincount(parts, minlength=3))]).astype(np.int64)


def _anchor_constraint(term):
    """``(indices, k, c, target(t))`` of a zero-length spring set to targets."""
    if isinstance(term, AttachmentSpring):
        return term.indices, term.k, np.zeros_like(term.k), term.anchors
    return term.idx, term.ks, term.kd, term._target


class XPBD(Integrator):
    """XPBD: each step kicks the velocities by the explicit forces (every term but the spring
    sets: gravity, drag, wind, contact, bending hinges), predicts ``x̃ = x + h v``, makes
    ``iterations`` Gauss–Seidel passes over the springs as distance constraints of compliance
    ``1/k_s`` with the damping of ``k_d`` (Macklin et al. 2016, eq. 26, with β = k_d), and sets
    ``v = (x - x_prev) / h``.

    A spring's multiplier starts at zero each step and each pass adds

        Δλ = -(k_s h² C + k_d h Ċh + λ) / ((k_s h² + k_d h)(w_a + w_b) + 1),

    ``C = |x_a - x_b| - l0``, ``Ċh = (Δx_a - Δx_b)·n`` and ``w`` the inverse masses (0 at the
    pins: they are out of the solve), moving the ends by ``±w Δλ n``. One spring alone is
    solved exactly in one pass (backward Euler on it); on a sheet a pass is a nonlinear
    Gauss–Seidel sweep of backward Euler's equations for the springs (many passes converge to
    them), so the springs never limit the step, and the method is first order: it converges
    to the spring-damper equations as the step shrinks (``tests/test_integrators.py``). Its error
    against the true motion at a given cost is the bench's (README, Accuracy): it falls at
    the right speed with far fewer steps than the explicit stability limit, where large
    implicit steps fall in slow motion.

    One pass leaves the sweep's residual, which reads as softer cloth where the weight hangs
    (at the pins); two hard limits end each pass: the strain limit on the structural springs
    and the tethers (``pin_tethers``: each free vertex at most ``1 + strain_limit`` times its
    rest path from its nearest pin), which do nothing to a motion that stays within them.

    Zero-length springs (weighted attachments, soft pins, sewing stitches) are compliant
    constraints too, after the springs (``_zero_length``). Membranes (the continuum model)
    would be explicit here and are refused; bending hinges, wind and contact are explicit
    (their own step limits apply). A frame of many steps is
    one compiled call on sheets of spring sets, gravity and air drag with fixed pins;
    otherwise each step evaluates the explicit forces in numpy. The sweep takes the springs
    of two halves of the mesh (``two_halves``) on two threads, then those between them.

    ``iterations`` (count, default 1): constraint passes a step. Counter ``n_iterations``.
    """

    name, order = "xpbd", 1
    options = declare(
        Option("iterations", int, "count", 1,
               "Gauss-Seidel passes over the spring constraints a step (small steps with one "
               "pass are what XPBD is fast at).", minimum=1),
        STRAIN_LIMIT.with_default(0.1, (
            "Each pass ends by moving the structural springs longer than (1 + this) times "
            "their rest length back to it, as hard constraints (so the limit holds as far as "
            "the passes converge); 0 = off.")),
        Option("tethers", bool, "", True,
               "Long-range attachments (Kim et al. 2012): each pass ends by moving every free "
               "vertex farther from its nearest pin than (1 + strain_limit) times its shortest "
               "rest path along the springs back to that distance, so that a few passes "
               "cannot let the cloth overstretch at the pins; off with false or strain_limit "
               "0, and in shots whose pins may move apart (pin groups with different "
               "motions, or bound to a deforming body): the tethers would fight them."))

    def __init__(self, model, monitor=None, **options):
        super().__init__(model, monitor, **options)
        refused = [t.name for t in model.terms if isinstance(t, Membrane)]
        if refused:
            raise ValueError(f"xpbd: builds its constraints from spring sets; the membrane "
                             f"term(s) {', '.join(refused)} would be explicit (use a spring "
                             f"garment, or backward_euler / projective for the continuum "
                             f"model)")
        springs = model.springs
        arrays = spring_arrays(model)
        # the sweep's order: the springs of two vertex-disjoint halves of the mesh (swept
        # side by side), then those between them
        part = two_halves(model.mesh.rest, arrays[0], arrays[1])
        order = np.argsort(part, kind="stable")
        self._cuts = _cuts(part[order])
        self._ei, self._ej, self._l0, self._ks, self._kd = (np.ascontiguousarray(a[order])
                                                            for a in arrays)
        self._w = np.where(model.free, 1.0 / model.mass, 0.0)
        zero_length = (AttachmentSpring, SoftPins, Stitches)
        self._others = tuple(t for t in model.terms
                             if not isinstance(t, (SpringSet, *zero_length)))
        self._anchored = tuple(_anchor_constraint(t) for t in model.terms
                               if isinstance(t, (AttachmentSpring, SoftPins)))
        self._stitches = tuple(t for t in model.terms if isinstance(t, Stitches))
        # the anchored vertices' stiffness and damping to their targets (N/m, N·s/m)
        self._held = (np.zeros(model.n), np.zeros(model.n))
        for idx, k, c, _ in self._anchored:
            np.add.at(self._held[0], idx, k)
            np.add.at(self._held[1], idx, c)
        self._coefficients = (None, None, None, None)
        self._lam = np.zeros(len(self._ei))
        # the strain limit's springs (model.strain_terms' spring sets) and their longest
        limit = float(self.opts["strain_limit"])
        flagged = {id(t) for t in model.strain_terms if isinstance(t, SpringSet)}
        starts = np.cumsum([0] + [len(t.l0) for t in springs])
        limited = np.concatenate(
            [np.arange(starts[k], starts[k + 1]) for k, t in enumerate(springs)
             if id(t) in flagged and limit > 0] or [np.zeros(0, np.int64)]).astype(np.int64)
        position = np.empty_like(order)
        position[order] = np.arange(len(order))
        limited = np.sort(position[limited])    # in the sweep's order, so by part
        self._limited = limited
        self._lcuts = _cuts(part[order][limited])
        self._lmax = (1.0 + limit) * self._l0[self._limited]
        # pin groups that move apart would fight the tethers (the cloth between them has to
        # stretch; measured: pins pulled to 3x tore the sheet, strain 11.6): tethers only
        # where every pin keeps its rest distance to the others (none moves, or one rigid group)
        tethered = tethers_asked(self.opts) and model.pins.rigid
        self._tethers = pin_tethers(model, limit) if tethered else _NO_TETHERS
        self.n_iterations = 0
        # the whole-frame kernel: spring sets, gravity and air drag, fixed pins, nothing else
        self._frame = (kernels.HAVE_NUMBA and not model.projections and not model.pins.moving
                       and not self._plastic
                       and all(type(t) in (SpringSet, Gravity, AirDrag) for t in model.terms))
        # its explicit accelerations, the same every frame
        self._constant = constant_accelerations(model) if self._frame else None

    def _sweep_weights(self, h):
        """The inverse masses the springs' sweep moves the vertices by: ``w / (1 + w (k h² +
        c h))`` where zero-length springs (``k``, ``c``) hold a vertex to a target, the
        inverse of ``m + k h² + c h`` (its row of backward Euler's matrix, in position
        units): a vertex held stiffly is heavy to its springs, as a pin (w = 0) is. Without
        it a stiff weighted attachment, corrected only after the sweep, let the cloth fall
        away from it (strain over 100 % by frame 6)."""
        k, c = self._held
        return self._w / (1.0 + self._w * (k * h * h + c * h))

    def _spring_coefficients(self, h):
        """``(ka, kb, kc)`` of every spring at step ``h``: ``k_s h² / D``, ``k_d h / D`` and ``1 /
        D``, ``D = (k_s h² + k_d h)(w_a + w_b) + 1`` with the sweep's inverse masses
        (``_sweep_weights``; all 0 between two pinned vertices)."""
        if self._coefficients[0] != h:
            w = self._sweep_weights(h)
            ws = w[self._ei] + w[self._ej]
            a, b = self._ks * h * h, self._kd * h
            moving = ws > 0
            inv_d = np.where(moving, 1.0 / ((a + b) * ws + 1.0), 0.0)
            self._coefficients = (h, a * inv_d, b * inv_d, inv_d)
        return self._coefficients[1:]

    def _explicit_acceleration(self, x, v, t):
        self.n_force_evals += 1
        f = np.zeros_like(x)
        for term in self._others:
            f += term.forces(x, v, t)
        a = f / self.model.mass[:, None]
        a[~self.model.free] = 0.0
        return a

    def _step_impl(self, s, h):
        v = s.v + h * self._explicit_acceleration(s.x, s.v, s.t)
        x = s.x + h * v
        t = s.t + h
        self.model.pins.apply(x, v, t)   # pinned rows: where the pins are at t + h
        iterations = int(self.opts["iterations"])
        kernels.xpbd_project(x, s.x, self._ei, self._ej, self._l0,
                             *self._spring_coefficients(h), self._sweep_weights(h),
                             self._lam, iterations,
                             self._limited, self._lmax, *self._tethers, self._cuts,
                             self._lcuts)
        self._zero_length(s.x, x, s.t, h)
        self.n_iterations += iterations
        return State(x, (x - s.x) / h, t)

    def _zero_length(self, xp, x, t0, h) -> None:
        """The zero-length springs (weighted attachments, soft pins, stitches) as compliant
        constraints after the springs' passes: each moves its ends by ``w Δλ`` with ``Δλ =
        -(k h² C + c h Ċh) / ((k h² + c h) Σw + 1)``, ``C`` the end's offset from its target
        (the anchor at t + h, or the other end), ``Ċh`` that offset's change over the step:
        backward Euler on each alone, so their stiffness never limits the step (explicit,
        k = 1000 N/m on a 0.1 g vertex needed 32 steps a frame). A stitch pulled past its
        ``max_force`` F pulls with F (its damper implicit: an open seam closes at about F / c,
        as under backward Euler); stitches sharing a vertex are summed (Jacobi)."""
        t1 = t0 + h
        for idx, k, c, target in self._anchored:
            w = self._w[idx]
            a0, a1 = target(t0), target(t1)
            C = x[idx] - a1
            rate = (x[idx] - xp[idx]) - (a1 - a0)
            A, B = k * h * h, c * h
            dl = -(A[:, None] * C + B[:, None] * rate) / ((A + B) * w + 1.0)[:, None]
            x[idx] += w[:, None] * dl
        for st in self._stitches:
            i, j = st._i, st._j
            wi, wj = self._w[i], self._w[j]
            C = x[i] - x[j]
            rate = (x[i] - xp[i]) - (x[j] - xp[j])
            A, B, W = st.ks * h * h, st.kd * h, wi + wj
            dl = -(A[:, None] * C + B[:, None] * rate) / ((A + B) * W + 1.0)[:, None]
            # where the linear spring's solution would end pulling with more than F, the pull
            # is the constant F along the stitch (the damper still implicit): Δλ = -(F h² n +
            # c h Ċh) / (c h Σw + 1)
            r = np.linalg.norm(C, axis=1)
            over = st.ks * np.linalg.norm(C + W[:, None] * dl, axis=1) > st.fmax
            if over.any():
                pull = (st.fmax * h * h / np.where(r > 0, r, 1.0))[over, None] * C[over]
                dl[over] = -(pull + B[over, None] * rate[over]) / (B * W + 1.0)[over, None]
            np.add.at(x, i, wi[:, None] * dl)
            np.add.at(x, j, -wj[:, None] * dl)

    def advance(self, state, h, n):
        """``n`` steps in one compiled call on the models the class names; None otherwise."""
        if not self._frame or n < 1:
            return None
        base, drag = self._constant
        x, v = state.x.copy(), state.v.copy()
        v[~self.model.free] = 0.0
        iterations = int(self.opts["iterations"])
        kernels.xpbd_steps(x, v, np.empty_like(x), int(n), float(h), self._ei, self._ej,
                           self._l0, *self._spring_coefficients(float(h)), self._w, self._lam,
                           base, drag, iterations, self._limited, self._lmax,
                           *self._tethers, self._cuts, self._lcuts)
        new = State(x, v, state.t + n * h)
        self.model.pins.apply(new.x, new.v, new.t)
        self.n_steps += n
        self.n_force_evals += n
        self.n_iterations += n * iterations
        if self.monitor is not None:
            self.monitor.check(new, self.n_steps - 1, h, self)
        return new

    def suggest_step(self, h):
        return h / 4.0, ("raise substeps: the springs are unconditionally stable under xpbd, "
                         "its explicit terms (contact, wind, bending hinges) are not")

    def counters(self):
        return {**super().counters(), "n_iterations": int(self.n_iterations)}

    def get_state(self, state):
        return {**super().get_state(state), "n_iterations": int(self.n_iterations)}

    def set_state(self, saved, state):
        super().set_state(saved, state)
        self.n_iterations = int(saved["n_iterations"])
