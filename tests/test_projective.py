"""Projective dynamics (solvers/integrators/projective.py) and the compiled kernels
(solvers/kernels.py), for springs and for the continuum terms of solvers/fem.py."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from solvers import kernels
from solvers.assembly import SystemAssembler
from solvers.colliders import Plane
from solvers.contact import Contact
from solvers.fem import HingeBending, Membrane, continuum_terms, dihedral_angles
from solvers.forces import AirDrag, BlockPattern, ForceTerm, Gravity, SpringSet
from solvers.integrators import INTEGRATORS, make_integrator
from solvers.integrators.projective import (
    Projective,
    closest_rotation,
    hinge_weights,
    membrane_modulus,
)
from solvers.mesh import grid, grid_springs, interior_hinges, lumped_masses, vertex_areas
from solvers.model import ClothModel, PinGroup, Pins

H = 1.0 / 24.0
REPO = Path(__file__).resolve().parents[1]
needs_numba = pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not available")


def sheet(nx=9, k=(1000.0, 1000.0, 100.0), kd=0.001, drag=0.0, motion=None, edge=False):
    """A 0.5 m sheet at z = 1 pinned at the corners of its y_min edge (``edge``: along the
    whole edge), 0.1 kg/m²."""
    mesh = grid((0.5, 0.5), (nx, nx), origin=(0.0, 0.0, 1.0))
    mass = lumped_masses(mesh, 0.1)
    springs = grid_springs(nx, nx)
    terms = [SpringSet.at_rest(name, springs[name], mesh.rest, ks, kd,
                               limit_strain=name == "structural")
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
    integ = make_integrator("projective", model, iterations=3)
    assert INTEGRATORS["projective"] is Projective
    assert integ.opts["iterations"] == 3 and integ.implicit and integ.order == 1
    with pytest.raises(ValueError, match="acceleration"):
        Projective(model, acceleration="anderson")


@pytest.mark.parametrize("kind", ["springs", "continuum"])
@pytest.mark.parametrize("acceleration", ["none", "lbfgs"])
def test_potential_decreases_monotonically(kind, acceleration):
    # plain local/global is block coordinate descent on g(x, d) with Φ(x) = min_d g(x, d)
    # (the local step minimizes over the spring directions, the triangles' rotations and the
    # dashpot projections exactly); L-BFGS backtracks until Φ decreases (Armijo). Either way
    # Φ never rises.
    model = sheet(9, drag=0.02) if kind == "springs" else \
        continuum_sheet(9, damping=0.01, drag=0.02)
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


@pytest.mark.parametrize("acceleration", ["none", "chebyshev", "lbfgs"])
def test_steps_that_miss_the_early_stop_are_counted_unconverged(acceleration):
    """With ``min_relative_decrease`` asked for, a step whose iterations run out before an
    iteration lowers Φ by less than that fraction counts in ``n_unconverged`` (the runner
    then warns); one that stops early does not; a fixed iteration count (0) never does."""
    model = sheet(9)
    s = swinging_state(model)
    counts = {}
    for tol, iterations in [(1e-12, 3), (0.5, 40), (0.0, 3)]:
        integ = Projective(model, iterations=iterations, min_relative_decrease=tol,
                           acceleration=acceleration)
        for _ in range(4):
            integ.step(s, H)
        counts[tol] = (integ.n_unconverged, integ.last_iterations)
    assert counts[1e-12] == (4, 3)                    # the cap, every step
    assert counts[0.5][0] == 0 and counts[0.5][1] < 40   # stopped early, every step
    assert counts[0.0] == (0, 3)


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


@pytest.mark.parametrize("make_model, steps", [
    (lambda: sheet(7), 10),
    (lambda: continuum_sheet(7, damping=0.01), 30),
], ids=["springs", "continuum"])
def test_factorization_once_per_step_size(make_model, steps):
    model = make_model()
    integ = Projective(model, iterations=4)
    s = model.initial_state()
    for _ in range(steps):
        s = integ.step(s, H)
    assert integ.n_factorizations == 1
    assert integ.n_linear_solves >= steps * 4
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


def _stiff_run(model, acceleration, strain, steps=48):
    """``steps`` projective steps of 10 iterations from rest, all finite; the max strain of
    each (``strain(x)``) and the last state."""
    integ = Projective(model, iterations=10, acceleration=acceleration)
    s = model.initial_state()
    strains = []
    for _ in range(steps):
        s = integ.step(s, H)
        assert np.all(np.isfinite(s.x)) and np.all(np.isfinite(s.v))
        strains.append(strain(s.x))
    return np.array(strains), s


@pytest.mark.parametrize("acceleration", ["lbfgs", "chebyshev", "none"])
def test_stable_and_bounded_at_high_stiffness(acceleration):
    model = sheet(9, k=(1e7, 1e7, 1e6))
    strains, s = _stiff_run(model, acceleration, model.max_strain)
    # ten iterations do not reach inextensibility (measured: up to 3.6 % in the first
    # steps, 1-3 % later), but the strain stays bounded and does not grow
    assert max(strains) < 0.1
    assert max(strains[-12:]) <= max(strains[:12])
    # bounded: the sheet hangs below its pins and the fastest vertex stays slower than
    # free fall over the whole run (g t = 19.6 m/s after 2 s)
    assert s.x[:, 2].max() <= 1.0 + 1e-9
    assert np.abs(s.v).max() < 9.81 * s.t


@needs_numba
@pytest.mark.parametrize("kind", ["springs", "continuum"])
@pytest.mark.parametrize("acceleration", ["lbfgs", "none"])
def test_compiled_projective_matches_numpy(kind, acceleration):
    model = sheet(9, drag=0.02) if kind == "springs" else \
        continuum_sheet(9, warp=1000.0, weft=400.0, poisson=0.3, damping=0.01, drag=0.02)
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


# --------------------------------------------------------------------------- continuum
# The continuum model (solvers.fem: Membrane, HingeBending) by projective dynamics: the
# membrane as co-rotated (closest-rotation) triangle strain, bending as the quadratic model of
# Bergou et al. 2006, their stiffness-proportional damping as lagged / linearized dashpots.

def continuum_sheet(nx=9, warp=1000.0, weft=1000.0, shear=30.0, poisson=0.0, bend=1e-4,
                    damping=0.0, size=0.5, density=0.1, gravity=(0.0, 0.0, -9.81), drag=0.0,
                    pinned="corners", springs=0.0):
    """A ``size`` m continuum sheet at z = 1 (xy, warp along x), ``density`` kg/m², pinned at
    the two corners of its y_min edge ("corners"), along its x_min and x_max edges ("sides"),
    or nowhere (None); ``springs`` > 0 adds bend springs of that stiffness (N/m)."""
    mesh = grid((size, size), (nx, nx), origin=(0.0, 0.0, 1.0))
    mass = lumped_masses(mesh, density)
    terms = continuum_terms(mesh, warp=warp, weft=weft, shear=shear, bend=bend,
                            poisson=poisson, damping=damping)
    if springs:
        terms.append(SpringSet.at_rest("bend", grid_springs(nx, nx)["bend"], mesh.rest,
                                       springs, 0.01))
    if gravity is not None:
        terms.append(Gravity(mass, gravity))
    if drag:
        terms.append(AirDrag(vertex_areas(mesh), drag))
    i = np.arange(nx * nx) % nx
    groups = []
    if pinned == "corners":
        groups = [PinGroup(np.array([0, nx - 1]))]
    elif pinned == "sides":
        groups = [PinGroup(np.flatnonzero((i == 0) | (i == nx - 1)))]
    return ClothModel(mesh, mass, tuple(terms), Pins(mesh.rest, groups))


def rotation(axis, angle):
    """Rotation matrix (3, 3) about ``axis`` by ``angle`` rad (Rodrigues)."""
    k = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def moving_state(model, seed=0, dx=0.02, dv=0.3):
    """A state off rest (random positions and velocities, pins at their targets)."""
    rng = np.random.default_rng(seed)
    x = model.mesh.rest + dx * rng.standard_normal(model.mesh.rest.shape)
    v = dv * rng.standard_normal(x.shape)
    return model.initial_state(x=x, v=v)


@pytest.mark.parametrize("kind", ["springs", "continuum"])
@pytest.mark.parametrize("compiled", [False, pytest.param(True, marks=needs_numba)])
def test_gradient_identity(kind, compiled):
    # A x - b(x) = h² ∇Φ, by central differences of Φ: springs with dashpots, drag and pins;
    # and every continuum part on, an anisotropic Poisson membrane and bending, both damped,
    # plus springs, drag and pins
    model = sheet(4, drag=0.05) if kind == "springs" else continuum_sheet(
        4, warp=1000.0, weft=400.0, shear=30.0, poisson=0.3, bend=1e-3, damping=0.01,
        drag=0.05, springs=50.0)
    s = moving_state(model)
    integ = Projective(model, compiled=compiled)
    x = s.x + 0.01 * np.random.default_rng(1).standard_normal(s.x.shape)
    x[model.pins.indices] = model.pins.positions(s.t + H)
    phi, g = integ.potential_gradient(x, s, H)
    assert phi == integ.incremental_potential(x, s, H)
    free = model.free
    fd = np.zeros_like(x)
    eps = 1e-6
    for i in np.flatnonzero(free):
        for c in range(3):
            xp, xm = x.copy(), x.copy()
            xp[i, c] += eps
            xm[i, c] -= eps
            fd[i, c] = (integ.incremental_potential(xp, s, H)
                        - integ.incremental_potential(xm, s, H)) / (2 * eps)
    err = np.abs(g[free] - H * H * fd[free]).max() / np.abs(g[free]).max()
    assert err < 1e-7, err
    np.testing.assert_array_equal(g[~free], 0.0)
    if kind == "springs":
        return
    # the membrane, its dashpot and bending all contribute (Φ would not see a missing one)
    parts = [continuum_sheet(4, warp=1000.0, weft=400.0, shear=30.0, poisson=0.3, bend=b,
                             damping=d, drag=0.05, springs=50.0) for b, d in
             ((1e-3, 0.0), (0.0, 0.01))]
    for other in parts:
        assert abs(Projective(other).incremental_potential(x, s, H) - phi) > 1e-6 * abs(phi)


def test_closest_rotation_is_the_polar_factor():
    rng = np.random.default_rng(3)
    F = rng.standard_normal((500, 3, 2))
    F[1] = 0.0                                                     # a collapsed point
    F[2] = np.outer(rng.standard_normal(3), rng.standard_normal(2))  # a segment (rank 1)
    F[3] = F[2] + 1e-10 * rng.standard_normal((3, 2))              # nearly one
    F[4] = np.eye(3)[:, :2] @ np.diag([1.0, -1.0])                 # flipped in plane
    F[5] = np.eye(3)[:, :2] * 1e-200
    R = closest_rotation(F)
    np.testing.assert_allclose(np.einsum("mik,mil->mkl", R, R),
                               np.broadcast_to(np.eye(2), (500, 2, 2)), rtol=0, atol=1e-14)
    # the minimizer of |F - R| over orthonormal columns: U Vᵀ of the thin SVD, and the
    # distance (unique even where R is not) is that of the SVD
    U, S, Vt = np.linalg.svd(F, full_matrices=False)
    np.testing.assert_allclose(R[6:], (U @ Vt)[6:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.sum((F - R) ** 2, axis=(1, 2)),
                               np.sum((S - 1.0) ** 2, axis=1), rtol=1e-12, atol=1e-14)
    # rotation-equivariant, and rotated rest frames are their own projections
    Q = rotation((1.0, 2.0, 3.0), 0.7)
    np.testing.assert_allclose(closest_rotation(Q @ F[6:]), Q @ R[6:], atol=1e-12)
    frame = Q @ np.eye(3)[:, :2]
    np.testing.assert_allclose(closest_rotation(frame[None]), frame[None], atol=1e-15)


def test_membrane_energy_zero_under_rigid_motion():
    model = continuum_sheet(5, warp=1000.0, weft=400.0, shear=30.0, poisson=0.3, bend=1e-3)
    integ = Projective(model)
    rest = model.mesh.rest
    scale = 0.5 * 1000.0 * 0.25              # k_m · area: the energy of a unit strain
    assert abs(integ.continuum_energy(rest)) < 1e-15 * scale
    rigid = rest @ rotation((0.3, -1.0, 2.0), 2.5).T + np.array([0.4, -7.0, 3.0])
    assert abs(integ.continuum_energy(rigid)) < 1e-13 * scale
    # while a 1 % stretch costs ½ k_m A ε² (both axes here: 2 ε²)
    stretched = rest * np.array([1.01, 1.01, 1.0])
    membrane = model.terms[0]
    km = membrane_modulus(membrane)
    assert km == 0.5 * (1000.0 + 400.0)
    assert integ.continuum_energy(stretched) == pytest.approx(
        0.5 * km * 0.25 * 2 * 0.01**2, rel=1e-9)


def test_membrane_stretch_map_scales_the_pd_membrane():
    """A weight map on stretch (``Membrane.stretch_scale``) scales each triangle's k_m: a
    uniform factor 2.5 is the membrane with warp and weft 2.5 times higher; PD ignored the
    map before, so a mapped garment baked with projective had the unmapped stiffness."""
    plain = continuum_sheet(5, warp=1000.0, weft=400.0, shear=30.0, bend=1e-3)
    stiff = continuum_sheet(5, warp=2500.0, weft=1000.0, shear=30.0, bend=1e-3)
    membrane = plain.terms[0]
    m = len(membrane.tris)
    args = dict(warp=1000.0, weft=400.0, shear=30.0)
    rest = plain.mesh.rest

    def with_scale(scale):
        mapped = Membrane(membrane.tris, rest, **args, stretch_scale=scale)
        return ClothModel(plain.mesh, plain.mass, (mapped,) + plain.terms[1:], plain.pins)

    stretched = rest * np.array([1.02, 0.99, 1.0])
    e_stiff = Projective(stiff).continuum_energy(stretched)
    e_bend = Projective(plain).continuum_energy(stretched) - 0.5 * membrane_modulus(
        membrane) * float(membrane.area.sum()) * (0.02**2 + 0.01**2)
    mapped = Projective(with_scale(np.full(m, 2.5))).continuum_energy(stretched)
    assert mapped == pytest.approx(e_stiff, rel=1e-9)
    assert mapped - e_bend == pytest.approx(2.5 * (Projective(plain).continuum_energy(
        stretched) - e_bend), rel=1e-9)
    # a map that is 0 on half the triangles leaves only the other half's membrane energy
    half = np.where(np.arange(m) < m // 2, 1.0, 0.0)
    e_half = Projective(with_scale(half)).continuum_energy(stretched) - e_bend
    assert e_half == pytest.approx(float(membrane.area[: m // 2].sum() / membrane.area.sum())
                                   * (Projective(plain).continuum_energy(stretched) - e_bend),
                                   rel=1e-9)


def test_small_strain_membrane_matches_stvk_where_isotropic():
    """For warp = weft = k, shear = k/2, poisson = 0 the StVK small-strain energy is
    ½ k (ε₁₁² + ε₂₂² + 2 ε₁₂²) A, the co-rotated energy exactly; otherwise the approximation
    misses anisotropy, the shear modulus and Poisson, by the ratios the docstring states."""
    rng = np.random.default_rng(5)
    mesh = grid((0.5, 0.5), (5, 5))
    Q = rotation((1.0, 1.0, 0.2), 1.1)
    base = mesh.rest @ Q.T
    strain = 1e-4
    for _ in range(3):
        x = base + strain * 0.5 * rng.standard_normal(base.shape)
        model = ClothModel(mesh, lumped_masses(mesh, 0.1),
                           tuple(continuum_terms(mesh, warp=800.0, weft=800.0, shear=400.0,
                                                 bend=0.0)), Pins(mesh.rest))
        fem = model.terms[0].energy(x)
        assert Projective(model).continuum_energy(x) == pytest.approx(fem, rel=2e-3)
    # orthotropic: uniaxial warp strain, weft strain, shear (ε₁₂ = γ/2): PD / StVK ratios
    warp, weft, shear = 1500.0, 500.0, 40.0
    km = 0.5 * (warp + weft)
    for deform, ratio in ((np.diag([1 + strain, 1, 1]), km / warp),
                          (np.diag([1, 1 + strain, 1]), km / weft),
                          (np.eye(3) + strain * np.outer([1, 0, 0], [0, 1, 0]), km / 2 / shear)):
        model = ClothModel(mesh, lumped_masses(mesh, 0.1),
                           tuple(continuum_terms(mesh, warp=warp, weft=weft, shear=shear,
                                                 bend=0.0)), Pins(mesh.rest))
        x = mesh.rest @ deform.T
        got = Projective(model).continuum_energy(x) / model.terms[0].energy(x)
        assert got == pytest.approx(ratio, rel=2e-3)


def test_quadratic_bending_matches_hinge_bending():
    mesh = grid((1.0, 1.0), (5, 5))
    bend = 0.01
    hinge = HingeBending(interior_hinges(mesh.triangles), mesh.rest, bend)
    model = ClothModel(mesh, lumped_masses(mesh, 0.1), (hinge,), Pins(mesh.rest))
    integ = Projective(model)
    # the weights are ∇θ at the flat rest: c ⊗ n, n = ±z
    c = hinge_weights(mesh.rest, hinge.hinges)
    _, g = dihedral_angles(mesh.rest, hinge.hinges, order=1)
    g = g.reshape(-1, 4, 3)
    np.testing.assert_allclose(np.abs(g[:, :, 2]), np.abs(c), rtol=1e-12)
    np.testing.assert_allclose(g[:, :, :2], 0.0, atol=1e-12)
    assert np.all(np.abs(np.einsum("ha,hai->hi", c, mesh.rest[hinge.hinges])) < 1e-12)
    # a small isometric fold along x = 0.5 by θ: ½ k θ² against ½ k (2 sin(θ/2))²
    for theta in (0.05, -0.2):
        x = mesh.rest.copy()
        right = x[:, 0] > 0.5 + 1e-9
        d = x[right, 0] - 0.5
        x[right, 0], x[right, 2] = 0.5 + d * np.cos(theta), d * np.sin(theta)
        ratio = integ.continuum_energy(x) / hinge.energy(x)
        assert ratio - 1.0 == pytest.approx(-theta**2 / 12, rel=0.01, abs=1e-7)
    # a small smooth out-of-plane bump: equal to leading order
    rng = np.random.default_rng(2)
    x = mesh.rest.copy()
    x[:, 2] = 1e-3 * rng.standard_normal(len(x))
    assert integ.continuum_energy(x) == pytest.approx(hinge.energy(x), rel=1e-3)
    # rigid motions cost nothing
    rigid = mesh.rest @ rotation((1.0, -2.0, 0.5), 0.9).T + 1.0
    assert integ.continuum_energy(rigid) < 1e-12 * hinge.energy(x)


def test_continuum_damping_is_linearized_rayleigh():
    """The dashpots' share of Φ at ``x = xₙ + h v`` is ``h R(v)`` of the FEM terms: for the
    membrane from a rotated rest (in the isotropic Poisson-free case, where the energies agree)
    with any velocity, for bending from the flat rest with an out-of-plane velocity (which
    leaves the membrane's strain rate zero)."""
    rng = np.random.default_rng(4)

    def dashpot_share(bend, x0, v):
        phis = []
        for beta in (0.0, 0.01):
            model = continuum_sheet(5, warp=800.0, weft=800.0, shear=400.0, bend=bend,
                                    damping=beta, gravity=None, pinned=None)
            s = model.initial_state(x=x0)
            phis.append(Projective(model).incremental_potential(x0 + H * v, s, H))
        return phis[1] - phis[0], model

    rest = continuum_sheet(5).mesh.rest
    x0 = rest @ rotation((0.2, 1.0, -0.5), 0.8).T
    v = rng.standard_normal(rest.shape)
    share, model = dashpot_share(0.0, x0, v)
    assert share > 0
    assert share == pytest.approx(H * model.terms[0].dissipation(x0, v), rel=1e-9)
    v = np.zeros_like(rest)
    v[:, 2] = rng.standard_normal(len(rest))
    share, model = dashpot_share(1e-2, rest, v)
    assert share > 0
    assert share == pytest.approx(H * sum(t.dissipation(rest, v) for t in model.terms[:2]),
                                  rel=1e-9)


def _free_sheet_energy(beta, v_of, h, steps, newton=False, **material):
    """Mechanical energy (kinetic + FEM potential) of a free, weightless continuum sheet after
    ``steps`` steps from rest shape with velocity ``v_of(r)`` (r from the centroid), as a
    fraction of the initial energy."""
    model = continuum_sheet(7, damping=beta, gravity=None, pinned=None, **material)
    x = model.mesh.rest
    s = model.initial_state(v=v_of(x - x.mean(axis=0)))
    e0 = model.kinetic_energy(s.v)
    integ = make_integrator("implicit_euler_newton", model, linear_solver="direct",
                            newton_tolerance=1e-10) if newton else Projective(model, iterations=30)
    for _ in range(steps):
        s = integ.step(s, h)
    return (model.kinetic_energy(s.v) + model.potential_energy(s.x)) / e0


def test_continuum_damping_leaves_rigid_rotation_alone():
    """The membrane's strain-rate dashpot, in the frame of the predicted mid-step, does not
    damp a spinning and tumbling sheet. Measured energy ratios (damped / undamped) after 12
    steps at β = 0.01 s: 1.02 here, 1.08 for Newton-converged implicit Euler on the FEM terms
    (in both, the dashpot slightly resists the radial stretching by which implicit Euler
    itself loses 16 % of the rotation's energy), against 5e-15 for a plain
    ``(β/h) (x - xₙ)ᵀ Gᵀ W G (x - xₙ)`` dashpot and 0.07 for the frame lagged at the start of
    the step (whose chord is a spurious strain rate ``ω² h / 2``)."""
    def spin(r):
        return np.cross([0.5, 1.0, 2.0], r)

    damped, undamped = (_free_sheet_energy(beta, spin, H, 12, bend=1e-4) for beta in (0.01, 0))
    assert damped > 0.99 * undamped


@pytest.mark.parametrize("mode", ["breathing", "shearing"])
def test_continuum_damping_matches_fem_decay(mode):
    """In-plane vibration of the isotropic, Poisson-free membrane (where PD and StVK agree at
    small strain), resolved in time (h = 0.2 ms, hω ~ 0.1): with β = 0.2 ms PD's dashpot
    removes energy as Newton-converged implicit Euler with the FEM's viscous stress does
    (measured: equal to 1e-5), and the undamped runs agree too."""
    def velocity(r):
        if mode == "breathing":
            return 0.05 * r * np.array([1.0, 1.0, 0.0])
        return 0.05 * np.stack([r[:, 1], r[:, 0], np.zeros(len(r))], axis=1)

    material = dict(warp=1000.0, weft=1000.0, shear=500.0, bend=0.0)
    h = 2e-4
    pd = [_free_sheet_energy(beta, velocity, h, 50, **material) for beta in (0.0, 2e-4)]
    fem = [_free_sheet_energy(beta, velocity, h, 50, newton=True, **material)
           for beta in (0.0, 2e-4)]
    assert pd[1] < 0.65 * pd[0]
    np.testing.assert_allclose(pd, fem, rtol=1e-3)


@pytest.mark.parametrize("acceleration", ["lbfgs", "chebyshev", "none"])
def test_continuum_stable_and_bounded_at_high_stiffness(acceleration):
    model = continuum_sheet(9, warp=1e7, weft=1e7, shear=1e7, bend=1e-4)
    membrane = model.terms[0]
    strains, s = _stiff_run(model, acceleration, lambda x: membrane.strain(x).max())
    # measured: 1.7 % (L-BFGS) to 4.5 % (plain) in the first steps, about half that later
    assert max(strains) < 0.1
    assert max(strains[-12:]) <= max(strains[:12])
    assert s.x[:, 2].max() <= 1.0 + 1e-2
    assert np.abs(s.v).max() < 9.81 * s.t
    # it falls, if slowly: ten iterations of a 1e7 N/m sheet lock its rotation partly, as
    # they do for springs (measured z_min after 2 s: 0.70-0.85, Newton 0.52)
    assert s.x[:, 2].min() < 0.9


def test_continuum_static_sag_matches_backward_euler():
    """A sheet pinned along two opposite edges sags like a row of cables (tension along the
    warp, no shear away from the free edges, no Poisson): PD's k_m = warp there, and the
    static sags agree to the co-rotated/StVK difference at the 0.6 % strain (~1 % in
    tension, ~0.3 % in sag; measured 0.27 %), so 2 % is the tolerance. With warp ≠ weft the
    PD sag is that of k_m = ½ (warp + weft): δ ∝ k^(-1/3), a 15 % difference here."""
    def sags(**kw):
        n = 9
        model = continuum_sheet(n, size=1.0, density=0.2, bend=1e-5, drag=0.5,
                                pinned="sides", **kw)
        centre = (n // 2) * n + n // 2
        out = []
        for integ, h in ((make_integrator("backward_euler", model, linear_solver="direct"), 0.5),
                         (Projective(model, iterations=200), 0.5)):
            s = model.initial_state()
            for _ in range(300):
                s = integ.step(s, h)
                if np.abs(s.v).max() < 1e-7:
                    break
            assert np.abs(s.v).max() < 1e-7, "did not settle"
            out.append(1.0 - s.x[centre, 2])
        return out

    be, pd = sags(warp=1000.0, weft=1000.0, shear=30.0)
    assert pd == pytest.approx(be, rel=0.02)
    be, pd = sags(warp=1500.0, weft=500.0, shear=30.0)
    assert pd / be == pytest.approx((1500.0 / 1000.0) ** (1 / 3), rel=0.02)


def test_hanging_sheet_fem_config_is_stable():
    # the reference continuum config went NaN within 5 steps when the continuum terms were
    # explicit external forces
    from pipeline.config import load_config
    from pipeline.scene.build import build_scene

    path = REPO / "configs" / "hanging_sheet_fem.yaml"
    model = build_scene(load_config(path), str(path)).model
    integ = Projective(model, iterations=10)
    s = model.initial_state()
    for _ in range(24):
        s = integ.step(s, H)
        assert np.all(np.isfinite(s.x))
    assert model.max_strain(s.x) < 0.1
    assert integ.n_factorizations == 1


def test_continuum_limits_are_errors():
    mesh = grid((0.5, 0.5), (4, 4))
    hinges = interior_hinges(mesh.triangles)
    mass = lumped_masses(mesh, 0.1)

    def model_of(*terms):
        return ClothModel(mesh, mass, terms, Pins(mesh.rest))

    with pytest.raises(ValueError, match="non-flat rest"):
        Projective(model_of(HingeBending(hinges, mesh.rest, 0.01, rest_angle=0.1)))
    with pytest.raises(ValueError, match="plasticity"):
        Projective(model_of(HingeBending(hinges, mesh.rest, 0.01, yield_angle=0.5, rate=1.0)))
    # elastic hinges with a yield but no flow are fine
    Projective(model_of(HingeBending(hinges, mesh.rest, 0.01, yield_angle=0.5, rate=0.0)))

    class Stiff(ForceTerm):
        name = "mystery"
        pattern_x = BlockPattern(np.zeros(1, np.int64), np.zeros(1, np.int64),
                                 np.zeros(1, np.int64), np.ones(1))

        def forces(self, x, v, t=0.0):
            return np.zeros_like(x)

    with pytest.raises(TypeError, match="mystery"):
        Projective(model_of(Stiff()))

    class Sub(Membrane):
        pass

    with pytest.raises(TypeError, match="not supported"):
        Projective(model_of(Sub(mesh.triangles, mesh.rest, 100.0, 100.0, 10.0)))
    # contact stays an explicit force (with its post-step projection), as before
    contact = Contact([Plane((0.0, 0.0, -1.0), (0.0, 0.0, 1.0))], 0.01, 0.3, 100.0,
                      mesh.n_vertices)
    Projective(model_of(contact, Gravity(mass, (0.0, 0.0, -9.81))))


def test_strain_limit_holds_for_projective():
    # soft springs (20 N/m) sag to 8 % strain in 1 s; with strain_limit 0.05 the post-step
    # projection (the implicit methods' StrainLimiter) keeps every structural spring within
    # its tolerance, l <= (1 + 0.05) (1 + 1e-3) l0, at every step
    model = sheet(9, k=(20.0, 20.0, 2.0))
    limit = 0.05

    def worst(integ):
        s, most = model.initial_state(), 0.0
        for _ in range(24):
            s = integ.step(s, H)
            most = max(most, model.max_strain(s.x))
        return most

    assert make_integrator("projective", model).limiter is None      # off by default
    assert worst(make_integrator("projective", model)) > 0.08
    limited = make_integrator("projective", model, strain_limit=limit)
    assert worst(limited) <= (1.0 + limit) * (1.0 + 1e-3) - 1.0
    assert limited.limiter.n_projections > 0 and limited.limiter.limit == limit
