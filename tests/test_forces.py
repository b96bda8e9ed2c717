"""Force terms against closed forms, and what the contract test (tests/test_force_contract.py,
derivatives by finite differences for every term) does not check: the definite spring
Jacobian's clamp, the compiled spring kernel against numpy.
"""

from __future__ import annotations

import numpy as np
import pytest

from solvers import kernels
from solvers.forces import AirDrag, Gravity, SpringSet, Wind, dense_jacobian
from solvers.mesh import grid, grid_springs, vertex_areas


def rel_err(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


RES = 4


def setup(seed=0, dx=0.08, scale=1.0):
    """A 4×4 unit grid (all spring sets), positions jittered by up to ``dx`` m (so some springs
    are compressed, some stretched, and the sheet is not flat), random velocities."""
    rng = np.random.default_rng(seed)
    mesh = grid((1.0, 1.0), (RES, RES))
    x = scale * mesh.rest + rng.uniform(-dx, dx, mesh.rest.shape)
    v = rng.uniform(-1.0, 1.0, x.shape)
    return mesh, x, v


def springs(mesh, kd=0.3, k=None):
    e = grid_springs(RES, RES)
    edges = np.concatenate([e["structural"], e["shear"], e["bend"]])
    rng = np.random.default_rng(5)
    k = rng.uniform(50.0, 150.0, len(edges)) if k is None else k
    return SpringSet.at_rest("all", edges, mesh.rest, k, kd)


def test_spring_force_closed_form():
    """Two vertices along x at distance l: f1 = -[k (l - l0) + k_d (v12·d)] d, d = ex."""
    s = SpringSet("s", [[0, 1]], [1.0], 10.0, 2.0, 2)
    x = np.array([[1.5, 0, 0], [0, 0, 0.0]])
    v = np.array([[0.25, 0, 0], [0, 0.7, 0.0]])  # v12·d = 0.25 (the y part is transverse)
    f = s.forces(x, v)
    expected = -(10.0 * 0.5 + 2.0 * 0.25)  # -[k (l - l0) + k_d v12·d]
    np.testing.assert_allclose(f, [[expected, 0, 0], [-expected, 0, 0]], rtol=1e-15)
    assert s.energy(x) == pytest.approx(0.5 * 10.0 * 0.5**2)  # ½ k (l - l0)²
    assert s.dissipation(x, v) == pytest.approx(0.5 * 2.0 * 0.25**2)  # ½ k_d (v12·d)²
    assert s.strain(x)[0] == pytest.approx(0.5)  # (l - l0) / l0


def test_undamped_spring_has_no_velocity_pattern():
    mesh, _, _ = setup()
    assert springs(mesh, kd=0.0).pattern_v is None   # no df/dv blocks assembled


def test_definite_spring_jacobian():
    mesh, x, v = setup(5)
    s = springs(mesh)
    n = mesh.n_vertices
    assert s.strain(x).min() < -0.01  # compressed springs present
    K = dense_jacobian(s.pattern_x, s.jacobian_x(x, v, exact=False), n)
    K_exact = dense_jacobian(s.pattern_x, s.jacobian_x(x, v, exact=True), n)
    lam = np.linalg.eigvalsh(-K)
    scale = np.max(np.abs(lam))
    # -df/dx (definite part) is positive semi-definite: rigid motions give zeros
    assert lam.min() >= -1e-12 * scale
    # ...while the exact elastic Hessian is indefinite for these compressed springs (so the
    # clamp is what makes the difference)
    K_el = dense_jacobian(s.pattern_x, springs(mesh, kd=0.0).jacobian_x(x, v, exact=True), n)
    assert np.linalg.eigvalsh(-K_el).min() < -1e-6 * scale
    assert rel_err(K, K_exact) > 1e-3
    # all springs stretched (uniform dilation by 10 %, no damping): the clamp is inactive and
    # the definite part is the exact derivative
    _, x2, _ = setup(5, dx=0.0, scale=1.1)
    s0 = springs(mesh, kd=0.0)
    assert s0.strain(x2).min() > 0
    K2 = dense_jacobian(s0.pattern_x, s0.jacobian_x(x2, v, exact=False), n)
    K2_exact = dense_jacobian(s0.pattern_x, s0.jacobian_x(x2, v, exact=True), n)
    np.testing.assert_array_equal(K2, K2_exact)


def test_gravity_closed_form():
    mesh, x, v = setup()
    m = np.linspace(0.1, 0.4, mesh.n_vertices)
    g = np.array([0.3, -1.0, -9.81])
    grav = Gravity(m, g)
    f = grav.forces(x, v)
    np.testing.assert_allclose(f, m[:, None] * g, rtol=1e-15)  # f_i = m_i g
    assert grav.energy(x) == pytest.approx(-np.sum(m[:, None] * g * x))  # U = -Σ m_i g·x_i
    assert grav.pattern_x is None and grav.pattern_v is None


def test_air_drag_closed_form():
    mesh, x, v = setup(6)
    area = vertex_areas(mesh)
    drag = AirDrag(area, 0.7)
    f = drag.forces(x, v)
    np.testing.assert_allclose(f, -0.7 * area[:, None] * v, rtol=1e-15)  # f_i = -b A_i v_i


def wind_velocity(t):
    return np.array([2.0 + t, -1.0, 3.0])


def test_wind_closed_form_single_triangle():
    """A triangle in the xy plane (normal +z, area ½) at rest in a wind w:
    f_tri = c A (w·n) n, a third per vertex."""
    x = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    wind = Wind(np.array([[0, 1, 2]]), lambda t: np.array([5.0, 1.0, 2.0]), 0.6, 3)
    f = wind.forces(x, np.zeros_like(x), 0.0)
    np.testing.assert_allclose(f, np.tile([0, 0, 0.6 * 0.5 * 2.0 / 3], (3, 1)), rtol=1e-15)
    # flipping the triangle flips n twice: the same force
    f2 = Wind(np.array([[0, 2, 1]]), lambda t: np.array([5.0, 1.0, 2.0]), 0.6, 3).forces(
        x, np.zeros_like(x), 0.0)
    np.testing.assert_allclose(f2, f, rtol=1e-15)


def test_wind_position_jacobian_is_left_out_of_the_implicit_matrix():
    mesh, _, _ = setup(7)
    wind = Wind(mesh.triangles, wind_velocity, 0.8, mesh.n_vertices)
    # exact df/dx exists (not symmetric), the assembled matrix has only df/dv
    assert wind.pattern_x is None and wind.pattern_x_exact is not None
    assert wind.pattern_v is not None


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not available")
@pytest.mark.parametrize("kd", [0.0, 0.3])
def test_compiled_spring_forces_match_numpy(kd):
    mesh = grid((1.0, 1.0), (6, 5))
    edges = np.concatenate(list(grid_springs(6, 5).values()))
    rng = np.random.default_rng(7)
    x = mesh.rest * 1.1 + 0.02 * rng.standard_normal(mesh.rest.shape)
    v = rng.standard_normal(x.shape)
    f = [SpringSet.at_rest("s", edges, mesh.rest, 50.0, kd, compiled=c).forces(x, v)
         for c in (False, True)]
    # the same forces; only the order of the per-vertex sums differs
    np.testing.assert_allclose(f[1], f[0], rtol=0, atol=1e-13 * np.abs(f[0]).max())


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not available")
def test_compiled_wind_forces_match_numpy():
    """The numba kernel of ``Wind.forces`` gives the numpy forces to round-off, a collapsed
    (zero-area) triangle included: it has no normal, so no force."""
    mesh = grid((1.0, 1.0), (6, 5))
    rng = np.random.default_rng(3)
    x = mesh.rest + 0.05 * rng.standard_normal(mesh.rest.shape)
    tri = mesh.triangles[4]
    x[tri[2]] = 0.5 * (x[tri[0]] + x[tri[1]])
    v = rng.standard_normal(x.shape)
    f = [Wind(mesh.triangles, wind_velocity, 0.8, mesh.n_vertices, compiled=c).forces(x, v, 0.3)
         for c in (False, True)]
    assert np.abs(f[0]).max() > 0
    np.testing.assert_allclose(f[1], f[0], rtol=0, atol=1e-13 * np.abs(f[0]).max())
