"""Projective dynamics for mass-spring cloth: implicit Euler as minimization of the
incremental potential, with a constant matrix factored once per shot.

Liu, Bargteil, O'Brien, Kavan (2013), "Fast Simulation of Mass-Spring Systems"; Bouaziz,
Martin, Liu, Kavan, Pauly (2014), "Projective Dynamics"; acceleration by L-BFGS with the
projective matrix as initial Hessian after Liu, Bouaziz, Kavan (2017), "Quasi-Newton Methods
for Real-Time Simulation of Hyperelastic Materials", or Chebyshev after Wang (2015), "A
Chebyshev Semi-Iterative Approach for Accelerating Projective and Position-based Dynamics".
"""

from __future__ import annotations

from collections import deque

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import kernels
from .forces import AirDrag, SpringSet
from .integrators import INTEGRATORS, Integrator
from .model import State

_ACCELERATIONS = ("lbfgs", "chebyshev", "none")


class Projective(Integrator):
    """Implicit Euler for springs by projective dynamics.

    One step minimizes over the free positions ``x`` the incremental potential (J)

    ``Φ(x) = 1/(2h²) (x - y)ᵀ M (x - y) + 1/(2h) (x - xₙ)ᵀ B (x - xₙ)
    + Σ_s [½ k_s (|e_s| - l0_s)² + ½ (k_d,s / h) ((e_s - eₙ,s)·n_s)²]``

    with ``e_s = x_i - x_j``, ``eₙ,s`` the spring at the start of the step, ``n_s = eₙ,s/|eₙ,s|``,
    ``B`` the lumped air-drag coefficients and the inertial target
    ``y = xₙ + h vₙ + h² M⁻¹ f_ext``. Stationarity is backward Euler,
    ``M (v' - vₙ) = h [f_s(x') + f_ext - B v' - f_damp(v')]`` with ``v' = (x' - xₙ)/h``.

    Every spring term is the squared distance of ``e_s`` to a set (Liu et al. 2013): the
    sphere of radius ``l0`` (elastic) and, for the dashpot, the plane through ``eₙ,s``
    orthogonal to ``n_s``; the local step projects onto them, the global step solves

    ``A x = M y + h B xₙ + Σ_s A_s (h² k_s p_s + h k_d,s q_s)``,
    ``A = M + h B + h k_d-Laplacian + h² k_s-Laplacian``

    for the three coordinate columns at once. ``A`` does not depend on the state: it is
    factored once per shot and refactored only when ``h`` changes (``n_factorizations``).
    ``A x - (right-hand side)`` is ``h² ∇Φ``, so the same two pieces also drive L-BFGS.

    Modelling choices, which differ from ``implicit_euler_newton``:

    - the dashpot direction ``n_s`` is lagged at the start of the step (Newton takes it at
      the end), which keeps the damping term quadratic and the matrix constant;
    - gravity, wind and any other term are external forces evaluated once per step at
      ``(xₙ, vₙ, tₙ + h)`` and folded into ``y``: wind is explicit in position and velocity;
    - pins are eliminated: their columns go to the right-hand side with the prescribed
      positions at ``tₙ + h``, and they are set exactly.

    Options
    -------
    iterations : iterations per step (count); each costs one local step and one solve with
        the prefactored matrix (L-BFGS: plus a line-search evaluation where the full step
        does not lower Φ).
    tolerance : stop early once an iteration lowers Φ by less than ``tolerance`` times the
        step's total decrease so far (dimensionless; 0 runs all iterations).
    acceleration : "lbfgs" (quasi-Newton, the default), "chebyshev" (Wang 2015, spectral
        radius estimated from the contraction of the first plain iterations, restarted where
        Φ rises) or "none" (plain local/global alternation, Φ decreases at every iteration).
    compiled : None, True or False: the numba local step (None: where available).

    Work counters: ``n_steps``, ``n_force_evals``, ``n_iterations`` (total),
    ``n_linear_solves`` (solves with the factorization), ``n_factorizations``, ``n_restarts``
    (Chebyshev restarts, L-BFGS steps that needed backtracking); ``last_iterations`` is the
    last step's iteration count, ``last_residual`` its last relative decrease of Φ and
    ``last_potentials`` its Φ (J) at every iterate.
    """

    name, order = "projective", 1
    implicit = True
    options = {"iterations": 10, "tolerance": 0.0, "acceleration": "lbfgs", "compiled": None}

    # plain iterations before Chebyshev starts; its contraction estimate is taken over them
    chebyshev_delay = 3
    # L-BFGS history length (pairs) and Armijo constant
    lbfgs_history = 5
    _armijo = 1e-4

    def __init__(self, model, monitor=None, **options):
        super().__init__(model, monitor, **options)
        if self.opts["acceleration"] not in _ACCELERATIONS:
            raise ValueError(f"projective: acceleration must be one of {_ACCELERATIONS}, "
                             f"got {self.opts['acceleration']!r}")
        if int(self.opts["iterations"]) < 1:
            raise ValueError("projective: iterations must be at least 1")
        self.compiled = kernels.use_compiled(self.opts["compiled"])
        n = model.n
        odd = [t.name for t in model.terms if isinstance(t, SpringSet) and type(t) is not SpringSet]
        if odd:
            raise TypeError(f"projective: spring subclasses {odd} are not supported")
        springs = [t for t in model.terms if type(t) is SpringSet]
        self._drag = [t for t in model.terms if isinstance(t, AirDrag)]
        self._external = [t for t in model.terms if not isinstance(t, (SpringSet, AirDrag))]

        def cat(arrs, dtype):
            return np.ascontiguousarray(np.concatenate(arrs) if arrs else np.zeros(0), dtype)

        self._i = cat([s.edges[:, 0] for s in springs], np.int64)
        self._j = cat([s.edges[:, 1] for s in springs], np.int64)
        self._l0 = cat([s.l0 for s in springs], np.float64)
        self._ks = cat([s.ks for s in springs], np.float64)
        self._kd = cat([s.kd for s in springs], np.float64)
        k = len(self._i)
        cols = np.arange(k)
        self._C = sp.csr_matrix(
            (np.concatenate([np.ones(k), -np.ones(k)]),
             (np.concatenate([self._i, self._j]), np.concatenate([cols, cols]))), shape=(n, k))
        self._Lk = (self._C @ sp.diags(self._ks) @ self._C.T).tocsr()
        self._Ld = (self._C @ sp.diags(self._kd) @ self._C.T).tocsr()
        self._drag_c = sum((t.c for t in self._drag), np.zeros(n))
        self._free = np.flatnonzero(model.free)
        self._pinned = model.pins.indices
        self._h = None
        self._lu = None
        self.n_factorizations = 0
        self.n_iterations = 0
        self.n_linear_solves = 0
        self.n_restarts = 0
        self.last_potentials: list[float] = []

    # -- the constant matrix ------------------------------------------------------------
    def system_matrix(self, h: float) -> sp.csr_matrix:
        """``A = M + h B + h L_d + h² L_k`` over all vertices (n × n, one coordinate)."""
        M = sp.diags(self.model.mass + h * self._drag_c)
        return (M + h * self._Ld + (h * h) * self._Lk).tocsr()

    def _factor(self, h: float) -> None:
        """Factor ``A`` with the pins eliminated. The pinned rows and columns are replaced by
        the identity (their couplings move to the right-hand side, ``_A_FP``), so the solve
        works on whole (n, 3) arrays: the free-free block is ``A_FF`` and a pinned row just
        returns its prescribed position, without gathering and scattering the free rows."""
        A = self.system_matrix(h).tocsr()
        pinned = np.zeros(self.model.n, bool)
        pinned[self._pinned] = True
        keep = sp.diags((~pinned).astype(np.float64))
        self._A_FP = (keep @ A[:, self._pinned]).tocsr()
        self._A_FP.eliminate_zeros()
        self._A = (keep @ A @ keep + sp.diags(pinned.astype(np.float64))).tocsr()
        # SPD: symmetric-mode SuperLU (minimum degree on Aᵀ + A, diagonal pivots); measured
        # faster to solve with than PARDISO for three right-hand sides
        self._lu = spla.splu(self._A.tocsc(), permc_spec="MMD_AT_PLUS_A",
                             diag_pivot_thresh=0.0, options={"SymmetricMode": True}) \
            if len(self._free) else None
        self._w = (h * h) * self._ks
        self._wd = h * self._kd
        self._kdh = self._kd / h
        self._h = h
        self.n_factorizations += 1

    # -- local step -------------------------------------------------------------------
    def _local(self, x, x0, rhs) -> float:
        """Add ``Σ_s A_s (h² k_s p_s + h k_d q_s)`` to ``rhs`` (n, 3); return the springs'
        share of Φ at ``x`` (J)."""
        if self.compiled:
            return kernels.spring_projection_rhs(x, x0, self._i, self._j, self._l0, self._ks,
                                                 self._kdh, self._w, self._wd, rhs)
        e = x[self._i] - x[self._j]
        length = np.sqrt(np.einsum("ij,ij->i", e, e))
        c = np.divide(self._w * self._l0, length, out=np.zeros_like(length), where=length > 0)
        p = c[:, None] * e
        a = x0[self._i] - x0[self._j]
        la = np.sqrt(np.einsum("ij,ij->i", a, a))
        n0 = np.divide(a, la[:, None], out=np.zeros_like(a), where=la[:, None] > 0)
        rate = np.einsum("ij,ij->i", e - a, n0)
        p += self._wd[:, None] * (e - rate[:, None] * n0)
        rhs += self._C @ p
        return 0.5 * float(np.sum(self._ks * (length - self._l0) ** 2)
                           + np.sum(self._kdh * rate**2))

    def _evaluate(self, x, x0, y, base):
        """Φ(x) (J) and the right-hand side ``b(x)`` (n, 3) of the global step; pinned rows of
        ``b`` hold the prescribed positions (those of ``base``). Pinned vertices add a
        constant to Φ."""
        h = self._h
        b = np.zeros_like(x)
        phi = self._local(x, x0, b)
        b += base
        if len(self._pinned):
            b[self._pinned] = base[self._pinned]
        dx = x - y
        phi += 0.5 / (h * h) * float(np.einsum("i,ij,ij->", self.model.mass, dx, dx))
        if self._drag:
            dd = x - x0
            phi += 0.5 / h * float(np.einsum("i,ij,ij->", self._drag_c, dd, dd))
        return phi, b

    def inertial_target(self, s: State, h: float) -> np.ndarray:
        """``y = xₙ + h vₙ + h² M⁻¹ f_ext`` (n, 3), f_ext at ``(xₙ, vₙ, tₙ + h)``."""
        f = np.zeros_like(s.x)
        for term in self._external:
            f += term.forces(s.x, s.v, s.t + h)
        self.n_force_evals += 1
        return s.x + h * s.v + (h * h) * f / self.model.mass[:, None]

    def incremental_potential(self, x, s: State, h: float) -> float:
        """Φ(x) in J of a step of ``h`` from state ``s`` (pinned rows of ``x`` as given)."""
        if self._h != h:
            self._factor(h)
        y = self.inertial_target(s, h)
        x0 = np.ascontiguousarray(s.x, dtype=np.float64)
        return self._evaluate(np.ascontiguousarray(x, dtype=np.float64), x0, y,
                              np.zeros_like(x0))[0]

    # -- the step ---------------------------------------------------------------------
    def _step_impl(self, s, h):
        if self._h != h:
            self._factor(h)
        model = self.model
        x0 = np.ascontiguousarray(s.x, dtype=np.float64)
        t_new = s.t + h
        y = self.inertial_target(s, h)
        pinned = self._pinned
        x = y.copy()
        if len(pinned):
            x[pinned] = model.pins.positions(t_new)
        if self._lu is None:
            return State(x, (x - x0) / h, t_new)
        # the state-independent part of the right-hand side, pinned columns moved over
        base = model.mass[:, None] * y
        if self._drag:
            base += h * self._drag_c[:, None] * x0
        if len(pinned):
            base -= self._A_FP @ x[pinned]
            base[pinned] = x[pinned]
        method = {"lbfgs": self._lbfgs, "chebyshev": self._chebyshev, "none": self._plain}[
            self.opts["acceleration"]]
        phis, rel, done = method(x, x0, y, base)
        self.n_iterations += done
        self.last_iterations = done
        self.last_residual = float(rel)
        self.last_potentials = phis
        return State(x, (x - x0) / h, t_new)

    def _stop(self, phis) -> tuple[bool, float]:
        """Relative decrease of the last iteration, and whether it is below tolerance."""
        if len(phis) < 2:
            return False, 0.0
        total = phis[0] - phis[-1]
        rel = (phis[-2] - phis[-1]) / total if total > 0 else 0.0
        tol = float(self.opts["tolerance"])
        return tol > 0 and rel <= tol, rel

    def _plain(self, x, x0, y, base):
        """Local/global alternation (Liu et al. 2013): block coordinate descent, so Φ never
        rises. ``x`` (n, 3) is updated in place."""
        phis, rel, done = [], 0.0, 0
        for _ in range(int(self.opts["iterations"])):
            phi, b = self._evaluate(x, x0, y, base)
            phis.append(phi)
            stop, rel = self._stop(phis)
            if stop:
                break
            x[:] = self._lu.solve(b)
            self.n_linear_solves += 1
            done += 1
        return phis, rel, done

    def _chebyshev(self, x, x0, y, base):
        """Wang (2015): ``x_{k+1} = ω_{k+1} (x̂_{k+1} - x_{k-1}) + x_{k-1}`` after
        ``chebyshev_delay`` plain iterations, ``ω`` from the spectral radius ρ estimated as the
        contraction ``|x̂_{k+1} - x_k| / |x_k - x_{k-1}|`` of the last plain iteration. Where Φ
        rises the iterate is discarded and plain iterations restart (ρ lowered by 10 %)."""
        phis, rel, done = [], 0.0, 0
        x_prev = x.copy()
        step_prev, rho, omega, plain = 0.0, 0.0, 1.0, 0
        for _ in range(int(self.opts["iterations"])):
            phi, b = self._evaluate(x, x0, y, base)
            if phis and phi > phis[-1] and omega != 1.0:
                self.n_restarts += 1
                x[:] = x_prev
                phi, b = self._evaluate(x, x0, y, base)
                phis.pop()
                plain, omega, step_prev, rho = 0, 1.0, 0.0, 0.9 * rho
            phis.append(phi)
            stop, rel = self._stop(phis)
            if stop:
                break
            x_cur = x.copy()
            x_hat = self._lu.solve(b)
            self.n_linear_solves += 1
            done += 1
            if plain >= self.chebyshev_delay and rho > 0:
                omega = 2.0 / (2.0 - rho * rho) if omega == 1.0 else \
                    4.0 / (4.0 - rho * rho * omega)
                x[:] = omega * (x_hat - x_prev) + x_prev
            else:
                step = float(np.linalg.norm(x_hat - x_cur))
                if step_prev > 0:
                    rho = min(step / step_prev, 0.999)
                step_prev = step
                plain += 1
                x[:] = x_hat
            x_prev = x_cur
        return phis, rel, done

    def _lbfgs(self, x, x0, y, base):
        """L-BFGS on Φ with ``A⁻¹`` (the factorization) as initial inverse Hessian (Liu et al.
        2017); its first iteration is exactly a local/global iteration. The gradient is
        ``h² ∇Φ = A x - b(x)`` (zero on pinned rows). Backtracking (Armijo) keeps Φ
        decreasing; when no decrease is found, the step has converged to round-off and
        iterations stop."""
        h2 = self._h * self._h
        hist: deque = deque(maxlen=self.lbfgs_history)
        phi, b = self._evaluate(x, x0, y, base)
        g = self._A @ x - b
        phis, rel, done = [phi], 0.0, 0
        for _ in range(int(self.opts["iterations"])):
            # two-loop recursion, newest pair first
            q = g.copy()
            alphas = []
            for s_k, y_k, r_k in reversed(hist):
                a = r_k * _dot(s_k, q)
                q -= a * y_k
                alphas.append(a)
            r = self._lu.solve(q)
            self.n_linear_solves += 1
            for (s_k, y_k, r_k), a in zip(hist, reversed(alphas)):
                r += (a - r_k * _dot(y_k, r)) * s_k
            slope = -_dot(g, r) / h2                   # dΦ/dα along -r at α = 0
            if not slope < 0:                          # not a descent direction: reset
                hist.clear()
                r = self._lu.solve(g)
                self.n_linear_solves += 1
                slope = -_dot(g, r) / h2
            x_old = x.copy()
            alpha, accepted = 1.0, False
            for trial in range(8):
                np.subtract(x_old, alpha * r, out=x)
                phi_new, b_new = self._evaluate(x, x0, y, base)
                if phi_new <= phi + self._armijo * alpha * slope:
                    accepted = True
                    break
                alpha *= 0.5
                if trial == 0:
                    self.n_restarts += 1
            done += 1
            if not accepted:                           # round-off level: converged
                x[:] = x_old
                break
            g_new = self._A @ x - b_new
            s_k, y_k = x - x_old, g_new - g
            sy = _dot(s_k, y_k)
            if sy > 0:
                hist.append((s_k, y_k, 1.0 / sy))
            g, phi = g_new, phi_new
            phis.append(phi)
            stop, rel = self._stop(phis)
            if stop:
                break
        return phis, rel, done


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """Inner product of two (n, 3) arrays; einsum, not BLAS, whose threads thrash on shared
    cores (np.vdot measured 2 ms for 12,669 entries under load, einsum 10 µs)."""
    return float(np.einsum("ij,ij->", a, b))


INTEGRATORS[Projective.name] = Projective
