"""Projective dynamics (solvers/projective.py) and the compiled kernels (solvers/kernels.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from solvers import kernels
from solvers.assembly import SystemAssembler
from solvers.forces import AirDrag, Gravity, SpringSet
from solvers.integrators import INTEGRATORS, make_integrator
from solvers.mesh import grid, grid_springs, lumped_masses, vertex_areas
from solvers.model import ClothModel, PinGroup, Pins
from solvers.projective import Projective

H = 1.0 / 24.0
REPO = Path(__file__).resolve().parents[1]
needs_numba = pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not available")


def sheet(nx=9, k=(1000.0, 1000.0, 100.0), kd=0.001, drag=0.0, motion=None, edge=False):
    """A 0.5 m sheet at z = 1 pinned at the corners of its y_min edge (``edge``: along the
    whole edge), 0.1 kg/m²."""
    mesh = grid((0.5, 0.5), (nx, nx), origin=(0.0, 0.0, 1.0))
    mass = lumped_masses(mesh, 0.1)
    springs = grid_springs(nx, nx)
    terms = [SpringSet.at_rest(name, springs[name], mesh.rest, ks, kd)
             for name, ks in zip(("structural", "shear", "bend"), k)]
    terms.append(Gravity(mass, (0.0, 0.0, -9.81)))
    if drag:
        terms.append(AirDrag(vertex_areas(mesh), drag))
    pinned = np.arange(nx) if edge else np.array([0, nx - 1])
    pins = Pins(mesh.rest, [PinGroup(pinned, motion)])
    return ClothModel(mesh, mass, tuple(terms), pins)


def swinging_state(model, steps=12):
    """A state in motion (backward Euler from rest), to start test steps from."""
    be = make_integrator("backward_euler", model, linear_solver="direct")
    s = model.initial_state()
    for _ in range(steps):
        s = be.step(s, H)
    return s


def rms(a, b):
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def test_registered_and_configurable():
    model = sheet(5)
    integ = make_integrator("projective", model, iterations=3, linear_solver="direct",
                            newton_tolerance=1e-6)      # solver options are filtered out
    assert INTEGRATORS["projective"] is Projective
    assert integ.opts["iterations"] == 3 and integ.implicit and integ.order == 1
    with pytest.raises(ValueError, match="acceleration"):
        Projective(model, acceleration="anderson")


@pytest.mark.parametrize("acceleration", ["none", "lbfgs"])
def test_potential_decreases_monotonically(acceleration):
    # plain local/global is block coordinate descent on g(x, d) with Φ(x) = min_d g(x, d);
    # L-BFGS backtracks until Φ decreases (Armijo). Either way Φ never rises.
    model = sheet(9, drag=0.02)
    s = swinging_state(model)
    integ = Projective(model, iterations=15, acceleration=acceleration)
    for _ in range(5):
        s_new = integ.step(s, H)
        phis = np.array(integ.last_potentials)
        assert len(phis) >= 10
        assert np.all(np.diff(phis) <= 1e-12 * abs(phis[0])), np.diff(phis)
        assert phis[-1] < phis[0]
        # the returned state's potential is at most the last one recorded
        assert integ.incremental_potential(s_new.x, s, H) <= phis[-1] * (1 + 1e-12)
        s = s_new


def test_approaches_implicit_euler_newton():
    # pinned along a whole edge the hanging sheet is in tension and Φ has one minimum near
    # the start (with two corners pinned, the sagging edge buckles and PD may settle in the
    # other fold, 1 mm away and 2e-6 J higher)
    model = sheet(7, edge=True)
    s = swinging_state(model)
    newton = make_integrator("implicit_euler_newton", model, linear_solver="direct",
                             newton_tolerance=1e-10, max_newton_iterations=200)
    ref = newton.step(s, H).x
    moved = rms(ref, s.x)
    errors = [rms(Projective(model, iterations=it).step(s, H).x, ref) for it in (10, 50, 1000)]
    assert errors[0] > errors[1] > errors[2]
    # converged to well below the step's displacement; what is left is the modelling
    # difference, the dashpot direction (lagged here, implicit in Newton) at k_d = 0.001
    assert errors[2] < 1e-3 * moved, (errors, moved)


def test_factorization_once_per_step_size():
    model = sheet(7)
    integ = Projective(model, iterations=4)
    s = model.initial_state()
    for _ in range(10):
        s = integ.step(s, H)
    assert integ.n_factorizations == 1
    assert integ.n_linear_solves >= 10 * 4
    s = integ.step(s, H / 2)
    assert integ.n_factorizations == 2


def test_pins_exact_and_moving():
    def motion(t):
        return np.array([0.3 * t, 0.0, 0.1 * np.sin(3 * t)])

    model = sheet(7, motion=motion)
    integ = Projective(model, iterations=5)
    s = model.initial_state()
    for _ in range(12):
        s = integ.step(s, H)
        np.testing.assert_array_equal(s.x[model.pins.indices], model.pins.positions(s.t))


@pytest.mark.parametrize("acceleration", ["lbfgs", "chebyshev", "none"])
def test_stable_and_bounded_at_high_stiffness(acceleration):
    model = sheet(9, k=(1e7, 1e7, 1e6))
    integ = Projective(model, iterations=10, acceleration=acceleration)
    s = model.initial_state()
    strains = []
    for _ in range(48):
        s = integ.step(s, H)
        assert np.all(np.isfinite(s.x)) and np.all(np.isfinite(s.v))
        strains.append(model.max_strain(s.x))
    # ten iterations do not reach inextensibility (measured: up to 3.6 % in the first
    # steps, 1-3 % later), but the strain stays bounded and does not grow
    assert max(strains) < 0.1
    assert max(strains[-12:]) <= max(strains[:12])
    # bounded: the sheet hangs below its pins and the fastest vertex stays slower than
    # free fall over the whole run (g t = 19.6 m/s after 2 s)
    assert s.x[:, 2].max() <= 1.0 + 1e-9
    assert np.abs(s.v).max() < 9.81 * s.t


@needs_numba
@pytest.mark.parametrize("acceleration", ["lbfgs", "none"])
def test_compiled_projective_matches_numpy(acceleration):
    model = sheet(9, drag=0.02)
    s0 = swinging_state(model)
    out = []
    for compiled in (True, False):
        integ = Projective(model, iterations=8, acceleration=acceleration, compiled=compiled)
        s = s0
        for _ in range(3):
            s = integ.step(s, H)
        out.append((s.x, integ.last_potentials))
    np.testing.assert_allclose(out[0][0], out[1][0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out[0][1], out[1][1], rtol=1e-10)


@needs_numba
def test_compiled_assembly_matches_numpy():
    model = sheet(9, drag=0.02)
    s = swinging_state(model, steps=6)
    rng = np.random.default_rng(1)
    x = s.x + 1e-3 * rng.standard_normal(s.x.shape)     # compressed and stretched springs
    v = s.v + 0.1 * rng.standard_normal(s.v.shape)
    a, b = SystemAssembler(model, compiled=True), SystemAssembler(model, compiled=False)
    for got, want in zip(a.jacobians(x, v, 0.0), b.jacobians(x, v, 0.0)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())


def test_no_numba_environment_variable():
    # MUSLIN_NO_NUMBA forces the numpy paths, and asking for compiled kernels is an error
    code = ("import sys; sys.path.insert(0, %r); from solvers import kernels\n"
            "from solvers.assembly import SystemAssembler\n"
            "try:\n    kernels.use_compiled(True)\nexcept RuntimeError:\n    print('raised')\n"
            "print(kernels.HAVE_NUMBA, kernels.use_compiled(None))" % str(REPO))
    env = {**os.environ, "MUSLIN_NO_NUMBA": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["raised", "False", "False"]
