"""Every registered integrator against closed forms: free fall, the damped oscillator's
convergence order, energy of the symplectic methods, momentum; the implicit steps against
their defining equations.

Tests are parametrized over ``INTEGRATORS``, so a method added to the registry is tested
without touching this file.
"""

from __future__ import annotations

import numpy as np
import pytest
from models import (
    damped_oscillator,
    dense_terms,
    particles,
    perturbed,
    run,
    sheet,
    spring_mass,
    tight,
)

from solvers.integrators import INTEGRATORS, ImplicitIntegrator, make_integrator, options_for
from solvers.integrators.options import MAX_ITERATIONS, STRAIN_LIMIT, TOLERANCE, defaults
from solvers.model import PinGroup, State
from solvers.monitor import stiffness_bounds

NAMES = sorted(INTEGRATORS)
G3 = np.array([0.5, -1.0, -9.81])  # m/s², not axis-aligned on purpose


# ---------------------------------------------------------------- free fall

def _free_fall_error(name, h, n):
    """Exact position error x_n - (x0 + v0 t + ½ g t²), t = n h, of the methods whose error
    on constant acceleration is known in closed form (None for others)."""
    t = n * h
    return {
        # x_n = x0 + v0 t + g h² n(n-1)/2
        "explicit_euler": -0.5 * G3 * h * t,
        # v first, then x: x_n = x0 + v0 t + g h² n(n+1)/2
        "symplectic_euler": +0.5 * G3 * h * t,
        # gravity only: no Jacobian, A = M, so v' = v + h g, x' = x + h v' (the symplectic
        # Euler recursion); Newton's residual is linear in v' and converges in one iteration
        "backward_euler": +0.5 * G3 * h * t,
        "implicit_euler_newton": +0.5 * G3 * h * t,
        # without springs its minimizer is the inertial target y = x + h v + h² M⁻¹ f_ext and
        # v' = (x' - x)/h: the same recursion again
        "projective": +0.5 * G3 * h * t,
        # kick by the explicit forces, drift, project the (absent) springs, v = Δx/h: the
        # same recursion
        "xpbd": +0.5 * G3 * h * t,
        # exact on quadratics: the Taylor series of x ends at h², and rk4's stages are exact
        "verlet": 0.0 * G3,
        "leapfrog": 0.0 * G3,
        "rk4": 0.0 * G3,
        # exact on quadratics except for its backward-Euler first step (error ½ g h² in x, v
        # exact); the error then obeys e_{k+1} = (4 e_k - e_{k-1})/3: e_n = ¾ g h² (1 - 3⁻ⁿ)
        "bdf2": 0.75 * G3 * h * h * (1.0 - 3.0**-n),
    }.get(name)


def _free_fall(name, h, n):
    model = particles(4, G3)
    rng = np.random.default_rng(3)
    v0 = rng.uniform(-2.0, 2.0, (4, 3))
    s0 = model.initial_state(v=v0)
    integ = make_integrator(name, model, **tight(name))
    s = run(integ, s0, h, n)
    t = n * h
    exact_x = s0.x + v0 * t + 0.5 * G3 * t * t  # x0 + v0 t + ½ g t²
    exact_v = v0 + G3 * t  # v0 + g t
    return s, exact_x, exact_v


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("h, n", [(0.1, 10), (0.025, 40)])
def test_free_fall(name, h, n):
    s, exact_x, exact_v = _free_fall(name, h, n)
    assert s.t == pytest.approx(n * h, abs=1e-12)
    roundoff = 1e-13 * n * (1.0 + np.max(np.abs(exact_x)))  # a few ulps per step
    expected = _free_fall_error(name, h, n)
    if expected is None:  # a method this file does not know yet: its order, at least
        test_free_fall_converges(name)
        return
    np.testing.assert_allclose(s.x - exact_x, np.broadcast_to(expected, s.x.shape),
                               rtol=0, atol=roundoff)
    # every method listed is exact in v on constant acceleration: v_n = v0 + g t
    np.testing.assert_allclose(s.v, exact_v, rtol=0, atol=roundoff)


@pytest.mark.parametrize("name", NAMES)
def test_free_fall_converges(name):
    """Any method, known or not: the free-fall error at t = 1 s is round-off or falls at
    least as fast as h^order over two halvings of h."""
    errs = []
    for n in (10, 20, 40):
        s, exact_x, _ = _free_fall(name, 1.0 / n, n)
        errs.append(np.max(np.abs(s.x - exact_x)))
    if max(errs) < 1e-11:
        return  # exact on constant acceleration
    slope = -np.polyfit(np.log([10, 20, 40]), np.log(errs), 1)[0]
    assert slope > INTEGRATORS[name].order - 0.15, errs


# ------------------------------------------------------- damped oscillator order

M1, K1, C1, L0, U0 = 1.0, 100.0, 2.0, 1.0, 0.1  # kg, N/m, N·s/m, m, m
W0 = np.sqrt(K1 / M1)  # 10 rad/s; γ = c/2m = 1/s, so ζ = 0.1: underdamped
T_END = 1.0  # s, 1.6 periods


def oscillator_error(name, h):
    """|u_h - u| + |u'_h - u'|/ω0 at T_END for ``m u'' = -k u - c u'`` (u = x1 - l0,
    c = k_d because v12·d is the rate of change of the spring length)."""
    model = spring_mass(M1, K1, C1, L0)
    x = model.mesh.rest.copy()
    x[1, 0] += U0
    s = run(make_integrator(name, model, **tight(name)), model.initial_state(x=x), h,
            round(T_END / h))
    u, du = damped_oscillator(T_END, U0, 0.0, M1, K1, C1)
    # the motion stays on the x axis
    assert np.all(s.x[:, 1:] == 0.0) and np.all(s.v[:, 1:] == 0.0)
    return abs(s.x[1, 0] - L0 - u) + abs(s.v[1, 0] - du) / W0


@pytest.mark.parametrize("name", NAMES)
def test_damped_oscillator_convergence_order(name):
    order = INTEGRATORS[name].order
    # asymptotic range: ω0 h0 = 0.05 for first order, 0.1 for second, 0.2 beyond (the
    # leading error term ~ (ω h)^p dominates, and at 1/8 of h0 rk4's error, ~1e-9, is still
    # far above round-off)
    h0 = 0.05 * 2.0 ** (min(order, 3) - 1) / W0
    hs = h0 / 2.0 ** np.arange(4)  # three halvings
    errs = [oscillator_error(name, h) for h in hs]
    slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert abs(slope - order) < 0.15, (slope, errs)
    # and the error itself is of the size the order predicts: below (ω0 h)^p times a
    # modest constant at the finest step
    assert errs[-1] < 10 * U0 * (W0 * hs[-1]) ** order


# ------------------------------------------- implicit steps = their equations

def pinned_sheet():
    return sheet(res=4, k=500.0, kd=0.3, gravity=G3, drag=0.2,
                 pins=[PinGroup([0]),
                       PinGroup([3], lambda t: np.array([0.1 * t, 0.0, 0.2 * np.sin(5 * t)]),
                                lambda t: np.array([0.1, 0.0, np.cos(5 * t)]))])


def _solve_pinned(A, rhs, model, dv_pinned):
    p, f = np.repeat(~model.free, 3), np.repeat(model.free, 3)
    dv = np.zeros(len(rhs))
    dv[p] = dv_pinned.ravel()
    dv[f] = np.linalg.solve(A[f][:, f], rhs[f] - A[f][:, p] @ dv[p])
    return dv.reshape(-1, 3)


def _system(model, x, v, t, a, b, xhat_minus_x, vhat_minus_v):
    K, D = dense_terms(model, x, v, t)
    M = np.diag(np.repeat(model.mass, 3))
    rhs = M @ vhat_minus_v.ravel() + a * (model.forces(x, v, t).ravel()
                                          + K @ (xhat_minus_x + a * v).ravel())
    return M - a * D - b * K, rhs


def test_backward_euler_step_is_baraff_witkin():
    model = pinned_sheet()
    s = perturbed(model, dx=0.02, dv=0.3, seed=4)
    h = 0.01
    new = make_integrator("backward_euler", model, **tight("backward_euler")).step(s, h)
    # (M - h D - h² K) Δv = h (f + h K v), pinned Δv so that x + h v' hits the pin target
    zero = np.zeros_like(s.x)
    A, rhs = _system(model, s.x, s.v, s.t, h, h * h, zero, zero)
    idx = model.pins.indices
    dv_p = (model.pins.positions(s.t + h) - s.x[idx]) / h - s.v[idx]
    v_new = s.v + _solve_pinned(A, rhs, model, dv_p)
    free = model.free
    np.testing.assert_allclose(new.v[free], v_new[free], rtol=0, atol=1e-10)
    np.testing.assert_allclose(new.x[free], (s.x + h * v_new)[free], rtol=0, atol=1e-12)


def test_bdf2_step_is_choi_ko():
    model = pinned_sheet()
    s0 = perturbed(model, dx=0.02, dv=0.3, seed=5)
    h = 0.01
    # corrections=0: Choi–Ko's single linearized solve (the corrections are checked below)
    integ = make_integrator("bdf2", model, corrections=0, **tight("bdf2"))
    be = make_integrator("backward_euler", model, **tight("backward_euler"))
    s1 = integ.step(s0, h)
    # the first step is a backward-Euler step
    np.testing.assert_array_equal(s1.x, be.step(s0, h).x)
    s2 = integ.step(s1, h)
    # x̂ = (4 x1 - x0)/3, v̂ = (4 v1 - v0)/3, a = 2h/3:
    # (M - a D - a² K) Δv = M (v̂ - v1) + a [f + K (x̂ - x1 + a v1)], x2 = x̂ + a v2
    a = 2.0 * h / 3.0
    xh, vh = (4 * s1.x - s0.x) / 3, (4 * s1.v - s0.v) / 3
    A, rhs = _system(model, s1.x, s1.v, s1.t, a, a * a, xh - s1.x, vh - s1.v)
    idx = model.pins.indices
    dv_p = (model.pins.positions(s1.t + h) - xh[idx]) / a - s1.v[idx]
    v2 = s1.v + _solve_pinned(A, rhs, model, dv_p)
    free = model.free
    np.testing.assert_allclose(s2.v[free], v2[free], rtol=0, atol=1e-10)
    np.testing.assert_allclose(s2.x[free], (xh + a * v2)[free], rtol=0, atol=1e-12)
    # a state it did not produce (or a new h) restarts with backward Euler
    s3 = integ.step(s1, h)
    np.testing.assert_array_equal(s3.x, be.step(s1, h).x)
    # a chord correction lowers the BDF2 residual M (v2 - v̂) - a f(x̂ + a v2, v2) of that step
    corrected = make_integrator("bdf2", model, corrections=1, **tight("bdf2"))
    c2 = corrected.step(corrected.step(s0, h), h)

    def residual(v):
        g = model.mass[:, None] * (v - vh) - a * model.forces(xh + a * v, v, s1.t + h)
        return np.linalg.norm(g[free])

    assert residual(c2.v) < 0.1 * residual(s2.v)


def test_newton_solves_implicit_euler():
    """implicit_euler_newton's v' satisfies M (v' - v) = h f(x + h v', v', t + h) on the free
    vertices to its tolerance."""
    model = pinned_sheet()
    s = perturbed(model, dx=0.03, dv=0.5, seed=6)
    h = 0.02
    integ = make_integrator("implicit_euler_newton", model, **tight("implicit_euler_newton"))
    new = integ.step(s, h)
    # the solve moves the pins with their secant velocity (x_p(t + h) - x_p(t))/h, so that
    # x + h v' lands them; the step then reports their prescribed velocity x_p'(t + h)
    v_solve = new.v.copy()
    idx = model.pins.indices
    v_solve[idx] = (new.x[idx] - s.x[idx]) / h
    g = model.mass[:, None] * (v_solve - s.v) - h * model.forces(new.x, v_solve, new.t)
    g0 = h * model.forces(s.x + h * s.v, s.v, new.t)
    free = model.free
    assert integ.n_unconverged == 0 and integ.n_newton >= 2
    assert np.linalg.norm(g[free]) <= 1e-9 * np.linalg.norm(g0[free])
    np.testing.assert_allclose(new.x, s.x + h * v_solve, rtol=0, atol=1e-14)  # x' = x + h v'


def test_newton_tolerance_is_relative_to_the_balancing_terms_and_reported():
    """Converged means |g_F| <= tol (|M Δv|_F + Σ |h f_term|_F) at the last iterate (not
    relative to the largest residual seen in the step, which one large intermediate
    residual inflated), and ``last_residual`` is that ratio (it was the last linear solve's
    residual). Tolerance 0 runs exactly max_newton_iterations and is not "unconverged"."""
    model = pinned_sheet()
    s = perturbed(model, dx=0.03, dv=0.5, seed=6)
    h = 0.02
    integ = make_integrator("implicit_euler_newton", model, newton_tolerance=1e-6)
    new = integ.step(s, h)
    v_solve = new.v.copy()
    idx = model.pins.indices
    v_solve[idx] = (new.x[idx] - s.x[idx]) / h
    free = model.free
    inertia = model.mass[:, None] * (v_solve - s.v)
    hf = [h * t.forces(new.x, v_solve, new.t) for t in model.terms]
    g = inertia - sum(hf)
    scale = np.linalg.norm(inertia[free]) + sum(np.linalg.norm(f[free]) for f in hf)
    ratio = np.linalg.norm(g[free]) / scale
    assert integ.n_unconverged == 0 and ratio <= 1e-6
    assert integ.last_residual == pytest.approx(ratio, rel=1e-6, abs=1e-15)
    fixed = make_integrator("implicit_euler_newton", model, newton_tolerance=0.0,
                            max_newton_iterations=3)
    for _ in range(2):
        fixed.step(s, h)
    assert fixed.n_newton == 6 and fixed.n_unconverged == 0


# ------------------------------------------------------ energy and momentum

def _energy_run(name, n_steps=10_000):
    model = sheet(res=5, k=1000.0, kd=0.0)  # no gravity, no pins, undamped
    w_max = np.sqrt(stiffness_bounds(model)[0])
    h = 0.2 / w_max  # ω_max h = 0.2, stable for both (limit 2)
    s = perturbed(model, dx=0.01, dv=0.1)
    E0 = model.kinetic_energy(s.v) + model.potential_energy(s.x)
    E = np.empty(n_steps)
    k = iter(range(n_steps))

    def record(st):
        E[next(k)] = model.kinetic_energy(st.v) + model.potential_energy(st.x)

    run(make_integrator(name, model), s, h, n_steps, record)
    return np.abs(E - E0) / E0, w_max * h


@pytest.mark.parametrize("name, bound", [
    # symplectic Euler conserves H̃ = H - (h/2) vᵀ K x + O(h²): |ΔE|/E ≲ ½ ω_max h per mode,
    # twice that between two times
    ("symplectic_euler", lambda wh: wh),
    # velocity Verlet conserves H̃ = H + O(h²): |ΔE|/E ≲ (ω_max h)²/4, twice that
    ("verlet", lambda wh: wh**2 / 2),
    # undamped, leapfrog is velocity Verlet
    ("leapfrog", lambda wh: wh**2 / 2),
])
def test_symplectic_energy_bounded(name, bound):
    dev, wh = _energy_run(name)
    assert dev.max() < bound(wh)
    # no secular growth: the last thousand steps stray no further than the first thousand
    # (a non-symplectic method fails this: rk4 at the same step drifts ~10× between them)
    assert dev[-1000:].max() <= 1.5 * dev[:1000].max()


@pytest.mark.parametrize("name", NAMES)
def test_linear_momentum_conserved(name):
    """No gravity, no pins, no drag, no wind: spring forces (damped) are equal and opposite,
    so Σ m v is constant. Implicit steps keep it too: K and D have zero block-column sums, so
    summing the rows of (M - h D - h² K) Δv = h f gives Σ m Δv = h Σ f = 0."""
    model = sheet(res=4, k=200.0, kd=0.5)
    h = 0.2 / np.sqrt(stiffness_bounds(model)[0])
    s = perturbed(model, dx=0.02, dv=0.2, drift=(0.3, -0.2, 0.1))
    P0 = model.mass @ s.v
    errs = []
    run(make_integrator(name, model, **tight(name)), s, h, 100,
        lambda st: errs.append(np.max(np.abs(model.mass @ st.v - P0))))
    # round-off: a few ulps per step, over 100 steps, of what v is computed from: Σ m |v|,
    # and Σ m |x| / h for methods whose velocity is a position difference (x' - x)/h
    ulps = 4 * np.finfo(float).eps
    scale = model.mass @ np.abs(s.v).max(axis=1) + model.mass @ np.abs(s.x).max(axis=1) / h
    assert max(errs) < 100 * ulps * scale, max(errs) / scale


# ----------------------------------------------------------------- registry

def test_registry_and_options():
    model = spring_mass()
    for name, cls in INTEGRATORS.items():
        integ = make_integrator(name, model)
        assert type(integ) is cls and cls.order >= 1
        # an option the method does not declare is an error naming the ones it does
        takes = ", ".join(sorted(cls.options)) or "none"
        with pytest.raises(TypeError, match=f"{name}: unknown option.*not_an_option.*"
                                            f"the options {name} takes: {takes}$"):
            make_integrator(name, model, not_an_option=1)
    with pytest.raises(ValueError, match="unknown integrator"):
        make_integrator("leapfrog_typo", model)
    with pytest.raises(TypeError, match="verlet: unknown option.*linear_solver.*takes: none"):
        INTEGRATORS["verlet"](model, linear_solver="direct")
    with pytest.raises(TypeError, match="projective: unknown option.*tolerance.*takes: "
                                        "acceleration, compiled, iterations, "
                                        "min_relative_decrease, strain_limit"):
        make_integrator("projective", model, tolerance=1e-6)


@pytest.mark.parametrize("name, options, error, fragment", [
    ("backward_euler", {"linear_solver": "lu"}, ValueError, "must be one of"),
    ("backward_euler", {"tolerance": 0.0}, ValueError, "must be > 0"),
    ("bdf2", {"max_iterations": 0}, ValueError, "must be >= 1"),
    ("bdf2", {"max_iterations": 10.0}, TypeError, "needs an integer"),
    ("implicit_euler_newton", {"strain_limit": -0.1}, ValueError, "must be >= 0"),
    ("implicit_euler_newton", {"newton_tolerance": True}, TypeError, "needs a number"),
    ("projective", {"acceleration": "anderson"}, ValueError, "must be one of"),
    ("projective", {"iterations": 0}, ValueError, "must be >= 1"),
    ("projective", {"compiled": "yes"}, TypeError, "needs true or false"),
])
def test_option_values_are_checked_against_the_declaration(name, options, error, fragment):
    with pytest.raises(error, match=f"{name}: option '{next(iter(options))}' {fragment}"):
        make_integrator(name, spring_mass(), **options)


def test_declared_defaults_are_what_the_classes_use():
    model = sheet(res=4, k=100.0, gravity=G3, pins=[PinGroup([0, 3])])
    for name, cls in INTEGRATORS.items():
        integ = make_integrator(name, model)
        assert integ.opts == defaults(cls.options), name
    for name in ("backward_euler", "bdf2", "implicit_euler_newton"):
        integ = make_integrator(name, model)
        # the linear solver is made from the declared defaults, and the limiter is on at 10 %
        assert (integ.solver.tolerance, integ.solver.max_iterations) == (
            TOLERANCE.default, MAX_ITERATIONS.default) == (1e-6, 1000)
        assert integ.limiter is not None and integ.limiter.limit == STRAIN_LIMIT.default == 0.1
        assert make_integrator(name, model, strain_limit=0.0).limiter is None
    pd = make_integrator("projective", model)
    pd.step(model.initial_state(), 0.01)
    # no early stop by default: all 10 iterations, and no limiter
    assert pd.last_iterations == pd.opts["iterations"] == 10 and pd.limiter is None


def test_shared_options_mean_the_same_in_every_method():
    by_name: dict = {}
    for cls in INTEGRATORS.values():
        for name, option in cls.options.items():
            assert option.name == name
            by_name.setdefault(name, []).append(option)
    for name, declared in by_name.items():
        assert len({(o.type, o.unit, o.choices, o.minimum, o.exclusive) for o in declared}) == 1
    # the linear solver's options are declared once, for every method that solves with one
    for name in ("backward_euler", "bdf2", "implicit_euler_newton"):
        assert INTEGRATORS[name].options["tolerance"] is TOLERANCE
    assert "tolerance" not in INTEGRATORS["projective"].options


def test_options_for_picks_the_declared_ones_and_refuses_strays():
    chosen = {"linear_solver": "direct", "max_newton_iterations": 8, "iterations": 20}
    assert options_for("backward_euler", chosen) == {"linear_solver": "direct"}
    assert options_for("implicit_euler_newton", chosen) == {"linear_solver": "direct",
                                                            "max_newton_iterations": 8}
    assert options_for("projective", chosen) == {"iterations": 20}
    assert options_for("rk4", chosen) == {}
    with pytest.raises(ValueError, match="no integrator takes the option.*newton_tolerence"):
        options_for("rk4", {"newton_tolerence": 1e-6})


def test_step_advances_time_and_keeps_input():
    model = pinned_sheet()
    s = perturbed(model)
    x0, v0 = s.x.copy(), s.v.copy()
    for name in NAMES:
        new = make_integrator(name, model, **tight(name)).step(s, 0.005)
        assert isinstance(new, State) and new.t == pytest.approx(s.t + 0.005)
        np.testing.assert_array_equal(s.x, x0)  # the input state is not modified
        np.testing.assert_array_equal(s.v, v0)


# ------------------------------------------------------------------ work counters

BASE_COUNTERS = {"n_steps", "n_force_evals", "n_unconverged", "n_assemblies"}
IMPLICIT_COUNTERS = BASE_COUNTERS | {"n_linear_solves", "linear_iterations", "n_newton"}
PROJECTIVE_COUNTERS = BASE_COUNTERS | {"n_iterations", "n_linear_solves", "n_factorizations",
                                       "n_restarts"}
# force evaluations a step of the methods that take a fixed number (RK4: its four stages;
# the linearized implicit methods and projective: one at the linearization point)
FORCE_EVALS_PER_STEP = {"explicit_euler": 1, "symplectic_euler": 1, "verlet": 2, "rk4": 4,
                        "backward_euler": 1, "projective": 1, "xpbd": 1}


@pytest.mark.parametrize("name", NAMES)
def test_counters_after_a_few_steps(name):
    model = pinned_sheet()
    # cg: a linear solve takes several iterations, so the iteration total is not the count
    integ = make_integrator(name, model, **options_for(name, {"linear_solver": "cg"}))
    steps = 4
    run(integ, perturbed(model), 0.01, steps)
    c = integ.counters()
    assert all(type(v) is int and v >= 0 for v in c.values()), c
    assert c["n_steps"] == steps and c["n_unconverged"] == 0
    if name in FORCE_EVALS_PER_STEP:
        assert c["n_force_evals"] == FORCE_EVALS_PER_STEP[name] * steps
    if isinstance(integ, ImplicitIntegrator):
        assert set(c) == IMPLICIT_COUNTERS | ({"n_rejected_corrections"} if name == "bdf2"
                                              else set())
        # the linear solver's own counts agree with the integrator's
        assert c["n_linear_solves"] == integ.solver.n_solves >= steps
        assert c["linear_iterations"] == integ.solver.total_iterations > c["n_linear_solves"]
        if name == "bdf2":
            # one assembly a step; each step after the first (backward-Euler) one evaluates
            # the residual of its linearized solution, back-substitutes with the step's
            # factorization for its one correction and evaluates the residual again
            assert c["n_assemblies"] == steps
            assert c["n_linear_solves"] == steps + (steps - 1)
            assert c["n_force_evals"] == steps + 2 * (steps - 1)
            return
        # one assembly (Jacobians at the linearization point) for every linear solve
        assert c["n_assemblies"] == c["n_linear_solves"]
        if name == "implicit_euler_newton":
            # a solve per Newton iteration; a residual at the start of a step and after each
            assert c["n_newton"] == c["n_linear_solves"]
            assert c["n_force_evals"] == steps + c["n_newton"]
        else:
            assert c["n_newton"] == 0 and c["n_linear_solves"] == steps
    elif name == "projective":
        assert set(c) == PROJECTIVE_COUNTERS and c["n_assemblies"] == 0
        # tolerance 0 and 10 iterations, far from round-off: every step runs all of them,
        # each with at least one solve on the one factorization (one step size)
        assert c["n_iterations"] == steps * integ.opts["iterations"]
        assert c["n_linear_solves"] >= c["n_iterations"] and c["n_factorizations"] == 1
    elif name == "xpbd":
        # one explicit-force evaluation and ``iterations`` constraint passes a step, no system
        assert set(c) == BASE_COUNTERS | {"n_iterations"} and c["n_assemblies"] == 0
        assert c["n_iterations"] == steps * integ.opts["iterations"]
    else:
        assert set(c) == BASE_COUNTERS and c["n_assemblies"] == 0
    c["n_steps"] = -1        # a snapshot, not a view of the integrator
    assert integ.counters()["n_steps"] == steps
