"""Stiff cloth at film rate: implicit methods stay bounded, explicit ones are stopped by the
divergence monitor with a usable step suggestion; the monitor's own checks."""

from __future__ import annotations

import numpy as np
import pytest
from models import G, run, sheet, spring_mass

from solvers.forces import dense_jacobian
from solvers.integrators import make_integrator
from solvers.linear import pardiso_available
from solvers.model import PinGroup, State
from solvers.monitor import DivergenceError, StabilityMonitor, stiffness_bounds

N = 33  # vertices per side of the 1 m sheet
H = 1.0 / 24  # s
STEPS = 120
SOLVER = "pardiso" if pardiso_available() else "direct"


@pytest.fixture(scope="module")
def stiff():
    """1 m sheet, 33×33, 0.1 kg lumped, corners 0 and 32 of the y = 0 edge pinned, all
    spring sets at k_s = 1e6 N/m, k_d = 0.001 N·s/m, gravity -z."""
    return sheet(res=N, k=1e6, kd=0.001, total_mass=0.1, gravity=G, pins=[PinGroup([0, N - 1])])


def _run_strains(model, name, **options):
    integ = make_integrator(name, model, StabilityMonitor(model), linear_solver=SOLVER,
                            **options)
    strains = []
    s = run(integ, model.initial_state(), H, STEPS,
            lambda st: strains.append(model.max_strain(st.x)))
    assert np.all(np.isfinite(s.x)) and np.all(np.isfinite(s.v))
    assert s.t == pytest.approx(STEPS * H)
    return np.array(strains), s, integ


# one free-fall stretch: at rest the springs have no out-of-plane stiffness in the
# linearization (geometric stiffness k (1 - l0/l) = 0 at l = l0), so the first linearized
# step lets every free vertex fall h² g while the pins hold: the springs at the pins stretch
# to √(l0² + (h² g)²), strain √(1 + (h² g / l0)²) - 1 = 13.9 %
L0 = 1.0 / (N - 1)
FIRST_STEP_STRAIN = np.sqrt(1.0 + (H * H * 9.81 / L0) ** 2) - 1.0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["backward_euler", "bdf2"])
def test_linearized_implicit_stays_bounded(stiff, name):
    strains, s, integ = _run_strains(stiff, name, strain_limit=0.0)   # without the limiter
    # the monitor (strain limit 100 %) never tripped; the cloth hangs below the pins
    assert strains.max() < 1.0
    assert s.x[:, 2].min() < -0.5
    # the start-up transient is the linearization's, in closed form (see FIRST_STEP_STRAIN)
    assert strains[0] == pytest.approx(FIRST_STEP_STRAIN, rel=1e-6)
    # after it (t >= 10 h ≈ 0.42 s) the sheet is inextensible in practice: < 5 % everywhere,
    # and it ends at the static stretch scale (weight / k ≪ l0)
    assert strains[10:].max() < 0.05
    assert strains[-1] < 0.005
    assert integ.n_unconverged == 0 and integ.solver.n_symbolic == 1


@pytest.mark.slow
@pytest.mark.parametrize("name", ["backward_euler", "bdf2"])
def test_linearized_implicit_with_strain_limit_stays_below_5_percent(stiff, name):
    """The issue's bound at every step: the start-up stretch above is a linearization error
    (a converged implicit Euler step stays below 0.1 %), and the fast-projection strain
    limiter (solvers.strain_limit, what configs/stiff_sheet.yaml uses) removes it."""
    strains, s, integ = _run_strains(stiff, name, strain_limit=0.03)
    assert strains.max() < 0.05
    assert s.x[:, 2].min() < -0.5                     # still hangs: the limiter only projects
    assert integ.limiter.n_projections > 0            # it did act, in the start-up transient


@pytest.mark.slow
def test_newton_implicit_euler_stays_inextensible(stiff):
    """Backward Euler solved by Newton has no start-up transient: < 5 % at every step.

    Newton converges only linearly here (the definite, clamped Jacobian misses the compressed
    springs' negative geometric stiffness, which is what governs a hanging sheet's bending),
    taking 20-50 iterations a step to its 1e-6 tolerance: > 60 s for 120 steps. The cap of
    four iterations keeps this test at seconds; the steps are then not converged (counted
    in n_unconverged), and the strain bound holds regardless."""
    strains, s, integ = _run_strains(stiff, "implicit_euler_newton", max_newton_iterations=4,
                                     strain_limit=0.0)
    assert strains.max() < 0.05
    assert s.x[:, 2].min() < -0.5
    assert integ.n_newton == 4 * STEPS and integ.n_unconverged == STEPS


@pytest.mark.parametrize("name", ["explicit_euler", "rk4"])
def test_explicit_diverges_with_a_suggestion(stiff, name):
    integ = make_integrator(name, stiff, StabilityMonitor(stiff))
    with pytest.raises(DivergenceError) as info:
        run(integ, stiff.initial_state(), H, STEPS)
    e = info.value
    assert e.kind in ("nan", "strain", "energy") and e.step < 5
    assert e.time == pytest.approx((e.step + 1) * H) and e.dt == H
    assert e.suggested_dt is not None and 0 < e.suggested_dt < H
    w2, gamma = stiffness_bounds(stiff)
    if name == "rk4":
        # |R(iωh)| <= 1 up to ωh = 2√2 for rk4; 0.9 of it at the fastest estimated mode
        assert e.suggested_dt == pytest.approx(0.9 * 2 * np.sqrt(2) / np.sqrt(w2))
    else:
        # explicit Euler: |1 + hλ| < 1 for λ = -γ/2 ± iω needs h < γ/ω²
        assert e.suggested_dt == pytest.approx(0.9 * gamma / w2)
    assert f"{e.suggested_dt:.3g}" in str(e)


# ------------------------------------------------------------------- monitor

def _small():
    model = sheet(res=4, k=1e4, kd=0.01, gravity=G, pins=[PinGroup([0, 3])])
    return model, make_integrator("symplectic_euler", model)


def test_monitor_nan():
    model, integ = _small()
    s = model.initial_state()
    x = s.x.copy()
    x[5, 1] = np.nan
    with pytest.raises(DivergenceError) as info:
        StabilityMonitor(model).check(State(x, s.v, 0.25), 7, 0.01, integ)
    e = info.value
    assert (e.kind, e.step, e.time, e.dt) == ("nan", 7, 0.25, 0.01)
    assert np.isnan(e.max_strain)


def test_monitor_strain():
    model, integ = _small()
    s = model.initial_state()
    x = 2.5 * s.x  # every structural spring at 2.5 l0: strain 1.5
    with pytest.raises(DivergenceError) as info:
        StabilityMonitor(model, max_strain=1.0).check(State(x, s.v, 1.0), 3, 0.02, integ)
    e = info.value
    assert e.kind == "strain" and e.max_strain == pytest.approx(1.5)
    w2, _ = stiffness_bounds(model)
    assert e.suggested_dt == pytest.approx(0.9 * 2.0 / np.sqrt(w2))  # symplectic: ωh < 2
    assert e.suggested_dt < e.dt
    # just under the limit passes
    StabilityMonitor(model, max_strain=1.6).check(State(x, s.v, 1.0), 3, 0.02, integ)


def test_monitor_energy():
    model, integ = _small()
    s = model.initial_state()
    v = np.zeros_like(s.v)
    v[:, 0] = 150.0  # everything at 150 m/s: ½ M 150² beyond ½ M 100²
    with pytest.raises(DivergenceError) as info:
        StabilityMonitor(model, max_speed=100.0).check(State(s.x, v, 0.0), 0, 0.01, integ)
    assert info.value.kind == "energy" and info.value.max_strain == pytest.approx(0.0)
    StabilityMonitor(model, max_speed=100.0).check(State(s.x, v / 2, 0.0), 0, 0.01, integ)


def test_suggestion_without_stable_step_and_for_implicit():
    model = sheet(res=3, k=100.0, kd=0.0)
    e = make_integrator("explicit_euler", model)
    dt, advice = e.suggest_step(0.01)
    assert dt is None and "unstable at any step" in advice  # |1 + iωh| > 1 for every h
    be = make_integrator("backward_euler", model, linear_solver="direct")
    assert be.suggest_step(0.01)[0] == pytest.approx(0.0025)  # implicit: h / 4


def test_stiffness_bounds():
    # one free vertex on one spring: ω² ≈ 2 Σ k / m = 2 k / m, γ ≈ 2 Σ k_d / m
    model = spring_mass(m=0.5, k=80.0, c=0.3)
    w2, gamma = stiffness_bounds(model)
    assert w2 == pytest.approx(2 * 80.0 / 0.5) and gamma == pytest.approx(2 * 0.3 / 0.5)
    # a pinned sheet at rest: the estimate bounds the true fastest mode of M⁻¹ K over the
    # free dofs (Gershgorin on the rows of M⁻¹ K), and is not loose by more than 4×
    sh = sheet(res=5, k=1000.0, pins=[PinGroup([0, 4])])
    n, x, v = sh.n, sh.mesh.rest, np.zeros((sh.n, 3))
    K = sum(dense_jacobian(t.pattern_x, t.jacobian_x(x, v, exact=True), n) for t in sh.springs)
    f = np.repeat(sh.free, 3)
    Minv = 1.0 / np.repeat(sh.mass, 3)[f]
    lam = np.linalg.eigvals(Minv[:, None] * -K[f][:, f]).real.max()
    w2, _ = stiffness_bounds(sh)
    assert lam <= w2 * (1 + 1e-12) and lam > w2 / 4


@pytest.fixture(scope="module")
def stiff_continuum():
    """The stiff case with the continuum model: the same 1 m, 33×33, 0.1 kg sheet and pins,
    an isotropic StVK membrane of 1e6 N/m (shear 3e5 N/m) and hinge bending of 1e-4 N·m."""
    from solvers.fem import continuum_terms
    from solvers.forces import Gravity
    from solvers.mesh import grid, lumped_masses
    from solvers.model import ClothModel, Pins

    mesh = grid((1.0, 1.0), (N, N))
    mass = lumped_masses(mesh, 0.1)
    terms = continuum_terms(mesh, warp=1e6, weft=1e6, shear=3e5, bend=1e-4)
    terms.append(Gravity(mass, G))
    return ClothModel(mesh, mass, tuple(terms), Pins(mesh.rest, [PinGroup([0, N - 1])]))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["backward_euler", "bdf2"])
def test_continuum_with_strain_limit_stays_below_5_percent(stiff_continuum, name):
    """The core's stiff guarantee for the continuum model: with the triangle strain limiter
    (largest principal stretch of each membrane triangle <= 1.03) every step stays below 5 %
    (the monitor measures the same σ₁ - 1); unlimited, one linearized step per frame reaches
    ~40 % on this sheet (tests/test_fem.py)."""
    strains, s, integ = _run_strains(stiff_continuum, name, strain_limit=0.03)
    assert strains.max() < 0.05
    assert s.x[:, 2].min() < -0.5                     # it falls and hangs below the pins
    assert integ.limiter.n_projections > 0
    assert strains[-1] < 0.005                        # and settles to the static stretch


def test_one_pin_dragged_among_hundreds_is_found():
    """Pins are compared pairwise on a sample: one dragged 30 m among 300 fixed ones was not
    in the evenly spaced sample and went unblamed; the farthest-moved pins are always in."""
    from models import sheet

    from solvers.model import PinGroup
    from solvers.monitor import pins_pulled_apart

    fixed = np.arange(300)                  # the first 12 rows of a 25² sheet
    dragged = np.array([612])               # 152nd of the 301 pins: not in an even sample
    model = sheet(25, pins=[PinGroup(fixed[:151]),
                            PinGroup(dragged, lambda t: np.array([30.0 * t, 0, 0])),
                            PinGroup(fixed[151:])])
    found = pins_pulled_apart(model, 1.0, 1.0)
    assert found is not None and 612 in found[:2]
    assert pins_pulled_apart(model, 0.0, 1.0) is None
