"""Implicit integrators on the assembled sparse system: Baraff–Witkin backward Euler, BDF2
(Choi–Ko) and backward Euler solved to a tolerance by Newton's method."""

from __future__ import annotations

import numpy as np

from solvers.assembly import SystemAssembler
from solvers.linear import LinearSolver, make_linear_solver
from solvers.model import State

from .base import Integrator
from .options import LINEAR_SOLVE, STRAIN_LIMIT, Option, declare
from .strain_limit import model_limiter


class ImplicitIntegrator(Integrator):
    """Shared machinery: an assembler (pattern computed once) and a linear solver, created
    on first use so that a model is only analysed by the methods that need it.

    Options: the linear solver's (``linear_solver``, ``tolerance``, ``max_iterations``) and
    ``strain_limit`` (dimensionless, default 0.1, 0 = off): after each step, project the spring
    sets and membrane triangles of ``ClothModel.strain_terms`` (a triangle by its largest
    principal stretch) onto ``strain <= strain_limit`` (``solvers.integrators.strain_limit``)
    and remove the stretching rate of the elements at the limit from the velocities (which
    never adds energy).
    """

    implicit = True
    options = declare(*LINEAR_SOLVE, STRAIN_LIMIT)

    def __init__(self, model, monitor=None, **options):
        super().__init__(model, monitor, **options)
        self.assembler = SystemAssembler(model)
        self.solver: LinearSolver = make_linear_solver(
            self.opts["linear_solver"], self.opts["tolerance"], self.opts["max_iterations"])
        self.n_linear_solves = 0
        self.linear_iterations = 0
        self.n_newton = 0
        self._warm = None
        self._fdof = self.assembler.free_dof
        self._pdof = ~self._fdof
        self.limiter = model_limiter(model, self.opts["strain_limit"])

    def counters(self) -> dict[str, int]:
        """The base counters with ``n_assemblies`` from the assembler, plus
        ``n_linear_solves``, ``linear_iterations`` (summed over the solves) and ``n_newton``
        (Newton iterations, 0 for the linearized methods)."""
        return {**super().counters(), "n_assemblies": int(self.assembler.n_assemblies),
                "n_linear_solves": int(self.n_linear_solves),
                "linear_iterations": int(self.linear_iterations),
                "n_newton": int(self.n_newton)}

    def get_state(self, state):
        """The base state plus ``n_linear_solves``, ``linear_iterations``, ``n_newton``,
        ``n_assemblies`` and ``warm_start``, the last reduced solution (3 n_free,), from
        which CG starts the next solve (empty before the first solve)."""
        return {**super().get_state(state), "n_linear_solves": int(self.n_linear_solves),
                "linear_iterations": int(self.linear_iterations),
                "n_newton": int(self.n_newton),
                "n_assemblies": int(self.assembler.n_assemblies),
                "warm_start": np.zeros(0) if self._warm is None else self._warm.copy()}

    def set_state(self, saved, state):
        super().set_state(saved, state)
        self.n_linear_solves = int(saved["n_linear_solves"])
        self.linear_iterations = int(saved["linear_iterations"])
        self.n_newton = int(saved["n_newton"])
        self.assembler.n_assemblies = int(saved["n_assemblies"])
        warm = np.asarray(saved["warm_start"], np.float64)
        self._warm = warm.copy() if warm.size else None

    def _pinned_velocity(self, x_base, t_new, scale):
        """Velocities (k, 3) that land the pins exactly on target: ``x_base + scale v``."""
        pins = self.model.pins
        if not len(pins):
            return np.zeros((0, 3))
        return (pins.positions(t_new) - x_base[pins.indices]) / scale

    def _solve(self, A_full_data, rhs, dv_pinned):
        """Solve ``A Δv = rhs`` (full 3n vectors) with the pinned rows of Δv prescribed:
        ``A_FF Δv_F = rhs_F - A_FP Δv_P``. Returns the full Δv (n, 3)."""
        n = self.model.n
        dv = np.zeros(3 * n)
        rhs = rhs.reshape(-1)
        if len(self.model.pins) and np.any(dv_pinned):
            dv[self._pdof] = dv_pinned.reshape(-1)
            rhs = rhs - self.assembler.full(A_full_data) @ dv
        A = self.assembler.reduced(A_full_data)
        x0 = self._warm if self._warm is not None else None
        sol = self.solver.solve(A, rhs[self._fdof], x0, pattern=self.assembler.pattern_id)
        self._warm = sol
        info = self.solver.info
        self.n_linear_solves += 1
        self.linear_iterations += info.iterations
        self.last_residual = info.residual
        if not info.converged:
            self.n_unconverged += 1
        dv[self._fdof] = sol
        return dv.reshape(n, 3)

    def _linearized_step(self, x, v, t, a, b, x_hat_minus_x, v_hat_minus_v, h_pin, x_pin_base,
                         t_new):
        """One linearized implicit solve about ``(x, v, t)``:

        ``(M - a D - b K) Δv = M (v̂ - v) + a [f + K (x̂ - x + a v)]``

        which is Baraff–Witkin's backward Euler for ``a = h``, ``b = h²``, ``x̂ = x``,
        ``v̂ = v``, and Choi–Ko's BDF2 for ``a = 2h/3``, ``b = a²``. Pinned rows of Δv are
        prescribed so the pins land on target (``x_pin_base + h_pin v'``).
        """
        model = self.model
        self.n_force_evals += 1
        f = model.forces(x, v, t)
        K, D = self.assembler.jacobians(x, v, t)
        A = self.assembler.system(K, D, a, b)
        rhs = model.mass[:, None] * v_hat_minus_v + a * f
        # explicit time dependence (contact with moving colliders): f(x, t') ≈ f + ∂f/∂t (t' - t)
        rates = [r for term in model.terms if (r := term.force_rate(x, v, t)) is not None]
        if rates:
            rhs += a * (t_new - t) * sum(rates)
        if K is not None:
            rhs += a * (self.assembler.full(K) @ (x_hat_minus_x + a * v).reshape(-1)).reshape(-1, 3)
        pins = model.pins
        dv_p = self._pinned_velocity(x_pin_base, t_new, h_pin) - v[pins.indices]
        dv = self._solve(A, rhs, dv_p)
        self.last_iterations = self.solver.info.iterations
        return v + dv


class BackwardEuler(ImplicitIntegrator):
    """Baraff–Witkin (1998): one linearized backward-Euler solve per step,
    ``(M - h ∂f/∂v - h² ∂f/∂x) Δv = h (f + h ∂f/∂x v)``, ``x' = x + h (v + Δv)``."""

    name, order = "backward_euler", 1
    error_control = "doubling"

    def _step_impl(self, s, h):
        zero = np.zeros_like(s.x)
        v_new = self._linearized_step(s.x, s.v, s.t, h, h * h, zero, zero, h, s.x, s.t + h)
        return State(s.x + h * v_new, v_new, s.t + h)


class BDF2(ImplicitIntegrator):
    """Second-order backward differentiation: ``x' = x̂ + (2h/3) v'``,
    ``v' = v̂ + (2h/3) a(x', v')`` with ``x̂ = (4x_n - x_{n-1})/3``, ``v̂ = (4v_n - v_{n-1})/3``,
    linearized as Choi & Ko (2002), then corrected by chord-Newton iterations that reuse the
    step's factorization (``corrections``; the linearization uses the definite part of the
    stiffness, so a single solve is first order where springs are compressed). The first
    step, and any step after a change of ``h`` or a state this integrator did not produce, is
    a backward-Euler step. A state that holds the very position and velocity arrays of this
    integrator's last step continues it, whatever its time (the frame loop rebuilds each
    frame's last state with the exact frame time)."""

    name, order = "bdf2", 2
    options = declare(
        *ImplicitIntegrator.options.values(),
        Option("corrections", int, "count", 1,
               "Chord-Newton corrections of each BDF2 step (back-substitutions with the step's "
               "factorization, one force evaluation each); 0 = Choi-Ko's single linearized "
               "solve.", minimum=0))

    def __init__(self, model, monitor=None, **options):
        super().__init__(model, monitor, **options)
        self._prev: State | None = None
        self._last: State | None = None
        self._h = None
        self.n_rejected_corrections = 0

    def _continues(self, s: State) -> bool:
        last = self._last
        return last is not None and (last is s or (s.x is last.x and s.v is last.v))

    def _step_impl(self, s, h):
        if not self._continues(s) or self._h != h or self._prev is None:
            zero = np.zeros_like(s.x)
            v_new = self._linearized_step(s.x, s.v, s.t, h, h * h, zero, zero, h, s.x, s.t + h)
            new = State(s.x + h * v_new, v_new, s.t + h)
        else:
            p = self._prev
            beta = 2.0 / 3.0
            x_hat = (4.0 * s.x - p.x) / 3.0
            v_hat = (4.0 * s.v - p.v) / 3.0
            a = beta * h
            v_new = self._linearized_step(s.x, s.v, s.t, a, a * a, x_hat - s.x, v_hat - s.v,
                                          a, x_hat, s.t + h)
            v_new = self._correct(x_hat, v_hat, a, v_new, s.t + h)
            new = State(x_hat + a * v_new, v_new, s.t + h)
        self._prev, self._h = s, h
        return new

    def _correct(self, x_hat, v_hat, a, v_new, t_new):
        """Chord-Newton on ``g(v') = M (v' - v̂) - a f(x̂ + a v', v')``: ``A δ = -g`` with the
        step's matrix ``A`` (already factorized), pinned rows held. A correction that does not
        lower ``|g|`` (the definite matrix far from the true Jacobian: large steps on stiff,
        compressed cloth) is undone and the corrections stop there."""
        m = self.model
        fdof = self._fdof

        def residual(v):
            self.n_force_evals += 1
            g = m.mass[:, None] * (v - v_hat) - a * m.forces(x_hat + a * v, v, t_new)
            return g.reshape(-1)[fdof]

        if not self.opts["corrections"]:
            return v_new
        g = residual(v_new)
        norm = np.linalg.norm(g)
        for _ in range(self.opts["corrections"]):
            delta = np.zeros(3 * m.n)
            before = self.solver.total_iterations
            delta[fdof] = self.solver.resolve(-g)
            self.n_linear_solves += 1
            self.linear_iterations += self.solver.total_iterations - before
            trial = v_new + delta.reshape(-1, 3)
            g_trial = residual(trial)
            norm_trial = np.linalg.norm(g_trial)
            if not norm_trial < norm:
                self.n_rejected_corrections += 1
                break
            v_new, g, norm = trial, g_trial, norm_trial
        return v_new

    def step(self, state, h):
        new = super().step(state, h)
        self._last = new
        return new

    def counters(self) -> dict[str, int]:
        """The implicit methods' counters plus ``n_rejected_corrections`` (chord corrections
        undone because they raised the residual)."""
        return {**super().counters(), "n_rejected_corrections": int(self.n_rejected_corrections)}

    def get_state(self, state):
        """The implicit methods' state plus the history: ``history`` (1 where ``state`` is
        the one this integrator produced last, so the next step is a BDF2 step; 0 where it
        is a backward-Euler step), the previous step's ``prev_x``, ``prev_v`` (n, 3) and
        ``prev_t`` (empty and NaN before the first step) and the step ``h`` it was taken
        with (NaN before the first step)."""
        p = self._prev
        return {**super().get_state(state),
                "history": int(self._continues(state) and p is not None),
                "prev_x": np.zeros((0, 3)) if p is None else p.x.copy(),
                "prev_v": np.zeros((0, 3)) if p is None else p.v.copy(),
                "prev_t": np.nan if p is None else float(p.t),
                "h": np.nan if self._h is None else float(self._h),
                "n_rejected_corrections": int(self.n_rejected_corrections)}

    def set_state(self, saved, state):
        super().set_state(saved, state)
        px = np.asarray(saved["prev_x"], np.float64)
        self._prev = (State(px.copy(), np.asarray(saved["prev_v"], np.float64).copy(),
                            float(saved["prev_t"])) if px.size else None)
        h = float(saved["h"])
        self._h = None if np.isnan(h) else h
        self.n_rejected_corrections = int(saved["n_rejected_corrections"])
        self._last = state if int(saved["history"]) else None


class ImplicitEulerNewton(ImplicitIntegrator):
    """Backward Euler solved to a tolerance: Newton on
    ``g(v') = M (v' - v) - h f(x + h v', v', t + h) = 0`` with a backtracking line search on
    the incremental potential

    ``Φ(v') = ½ (v' - v)ᵀ M (v' - v) + U(x + h v') + h R(x + h v', v') - h f_w · v'``

    (U the potential energy, R the Rayleigh dissipation of springs and drag, f_w the forces
    with neither, such as wind, lagged at the current iterate). Φ's gradient is g up to the
    dependence of the damping directions on x, so where the Newton direction is not a descent
    direction of Φ the full step is taken. Converged when ``|g_F| <= newton_tolerance · S``,
    ``S = |M (v' - v)|_F + Σ_terms |h f_term|_F`` the size of the terms whose balance g is
    (F the free rows), or when the update is below round-off; with ``newton_tolerance`` 0 it
    runs ``max_newton_iterations`` and that is not counted as unconverged. ``last_residual``
    is the step's final ``|g_F| / S``.
    """

    name, order = "implicit_euler_newton", 1
    error_control = "doubling"
    options = declare(
        *ImplicitIntegrator.options.values(),
        Option("newton_tolerance", float, "dimensionless", 1e-6,
               "Newton stops once the residual norm is below this fraction of the size of "
               "the terms it balances (|M dv| + the sum of |h f| over the force terms); 0 "
               "runs max_newton_iterations (or to round-off).",
               minimum=0.0),
        Option("max_newton_iterations", int, "count", 50, "Newton iteration cap per step.",
               minimum=1))

    def _residual(self, x, v, t, h, v_new):
        """``g(v')`` and its scale ``S`` (see the class)."""
        self.n_force_evals += 1
        x_new = x + h * v_new
        free = self.model.free
        inertia = self.model.mass[:, None] * (v_new - v)
        g = inertia.copy()
        scale = float(np.linalg.norm(inertia[free]))
        for term in self.model.terms:
            hf = h * term.forces(x_new, v_new, t + h)
            g -= hf
            scale += float(np.linalg.norm(hf[free]))
        return g, scale

    def _merit(self, x, v, h, v_new, t_new, f_lag):
        m = self.model
        x_new = x + h * v_new
        dv = v_new - v
        phi = 0.5 * float(np.sum(m.mass * np.einsum("ij,ij->i", dv, dv)))
        phi += m.potential_energy(x_new, t_new)
        phi += h * sum(term.dissipation(x_new, v_new) for term in m.terms)
        if f_lag is not None:
            phi -= h * float(np.sum(f_lag * v_new))
        return phi

    def _lagged(self, x_new, v_new, t_new):
        lag = [term for term in self.model.terms if not term.potential_form]
        if not lag:
            return None
        return sum(term.forces(x_new, v_new, t_new) for term in lag)

    def _step_impl(self, s, h):
        m, x, v, t = self.model, s.x, s.v, s.t
        t_new = t + h
        v_new = v.copy()
        if len(m.pins):
            v_new[m.pins.indices] = self._pinned_velocity(x, t_new, h)
        fdof = self.model.free
        g, g_scale = self._residual(x, v, t, h, v_new)
        g_norm = np.linalg.norm(g[fdof])
        tol = self.opts["newton_tolerance"]
        iters = 0
        # relative to the size of the terms that balance (not to the residual seen so far:
        # one large intermediate residual made any later one pass)
        converged = g_norm == 0.0
        lin_iters = 0
        while not converged and iters < self.opts["max_newton_iterations"]:
            iters += 1
            x_new = x + h * v_new
            K, D = self.assembler.jacobians(x_new, v_new, t_new)
            A = self.assembler.system(K, D, h, h * h)
            delta = self._solve(A, -g, np.zeros((len(m.pins), 3)))
            lin_iters += self.solver.info.iterations
            f_lag = self._lagged(x_new, v_new, t_new)
            phi0 = self._merit(x, v, h, v_new, t_new, f_lag)
            slope = float(np.sum(g * delta))
            alpha = 1.0
            if slope < 0:
                for _ in range(12):
                    trial = self._merit(x, v, h, v_new + alpha * delta, t_new, f_lag)
                    if trial <= phi0 + 1e-4 * alpha * slope:
                        break
                    alpha *= 0.5
                else:
                    alpha = 1.0
            v_new = v_new + alpha * delta
            g, g_scale = self._residual(x, v, t, h, v_new)
            small_update = alpha * np.max(np.abs(delta)) <= 1e-14 * (1.0 + np.max(np.abs(v_new)))
            g_norm = np.linalg.norm(g[fdof])
            converged = g_norm <= tol * g_scale or small_update
        self.n_newton += iters
        if not converged and tol > 0:
            self.n_unconverged += 1
        self.last_iterations = lin_iters
        self.last_residual = float(g_norm / g_scale) if g_scale > 0 else 0.0
        return State(x + h * v_new, v_new, t_new)
