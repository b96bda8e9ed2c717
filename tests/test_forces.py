"""Force terms against closed forms and their Jacobians against central finite differences.

A central difference with step ε has truncation error O(ε² f''') and round-off
O(u |f| / ε) (u = 2.2e-16); with ε = 1e-6 on quantities of order one both are below 1e-9
relative, so a Jacobian that is right passes a 1e-5 relative test by four orders of magnitude
and one with a wrong term (a missing factor, a transposed block) fails it by many.
"""

from __future__ import annotations

import numpy as np
import pytest

from solvers import kernels
from solvers.forces import AirDrag, Gravity, SpringSet, Wind, dense_jacobian
from solvers.mesh import grid, grid_springs, vertex_areas

EPS = 1e-6
RTOL = 1e-5


def fd_jacobian(fun, z):
    """Central-difference Jacobian d fun / d z, (3n, 3n), of fun: (n, 3) -> (n, 3)."""
    z = np.array(z, float)
    J = np.zeros((z.size, z.size))
    flat = z.reshape(-1)
    for k in range(z.size):
        zp, zm = flat.copy(), flat.copy()
        zp[k] += EPS
        zm[k] -= EPS
        J[:, k] = (fun(zp.reshape(z.shape)) - fun(zm.reshape(z.shape))).reshape(-1) / (2 * EPS)
    return J


def fd_gradient(fun, z):
    """Central-difference gradient (n, 3) of a scalar fun of (n, 3)."""
    z = np.array(z, float)
    g = np.zeros(z.size)
    flat = z.reshape(-1)
    for k in range(z.size):
        zp, zm = flat.copy(), flat.copy()
        zp[k] += EPS
        zm[k] -= EPS
        g[k] = (fun(zp.reshape(z.shape)) - fun(zm.reshape(z.shape))) / (2 * EPS)
    return g.reshape(z.shape)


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


@pytest.mark.parametrize("seed", [0, 1])
def test_spring_jacobian_x_exact_matches_finite_differences(seed):
    mesh, x, v = setup(seed)
    s = springs(mesh)
    strain = s.strain(x)
    assert strain.min() < 0 < strain.max()  # both regimes exercised
    J = dense_jacobian(s.pattern_x, s.jacobian_x(x, v, exact=True), mesh.n_vertices)
    J_fd = fd_jacobian(lambda z: s.forces(z, v), x)  # d f / d x, damping included
    assert rel_err(J, J_fd) < RTOL


def test_spring_jacobian_v_matches_finite_differences():
    mesh, x, v = setup(2)
    s = springs(mesh)
    D = dense_jacobian(s.pattern_v, s.jacobian_v(x, v), mesh.n_vertices)
    D_fd = fd_jacobian(lambda w: s.forces(x, w), v)  # d f / d v = -k_d d dᵀ blocks
    assert rel_err(D, D_fd) < RTOL
    # damping force = -dR/dv of the Rayleigh function R = ½ Σ k_d (v12·d)²
    f_damp = s.forces(x, v) - springs(mesh, kd=0.0).forces(x, v)
    np.testing.assert_allclose(f_damp, -fd_gradient(lambda w: s.dissipation(x, w), v),
                               rtol=0, atol=RTOL * np.max(np.abs(f_damp)))


def test_undamped_spring_has_no_velocity_pattern():
    mesh, x, v = setup()
    s = springs(mesh, kd=0.0)
    assert s.pattern_v is None and s.jacobian_v(x, v) is None
    np.testing.assert_array_equal(s.forces(x, v), s.forces(x, np.zeros_like(v)))


def test_spring_force_is_negative_energy_gradient():
    mesh, x, v = setup(3)
    s = springs(mesh, kd=0.0)
    g = fd_gradient(s.energy, x)  # f = -dU/dx, U = ½ Σ k (l - l0)²
    f = s.forces(x, v)
    np.testing.assert_allclose(f, -g, rtol=0, atol=RTOL * np.max(np.abs(f)))


def test_conservative_spring_jacobian_is_symmetric():
    mesh, x, v = setup(4)
    s = springs(mesh, kd=0.0)
    n = mesh.n_vertices
    for exact in (True, False):
        K = dense_jacobian(s.pattern_x, s.jacobian_x(x, v, exact=exact), n)
        # K = -d²U/dx² is a Hessian: symmetric to round-off
        assert np.max(np.abs(K - K.T)) <= 1e-13 * np.max(np.abs(K))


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


def test_gravity_force_is_negative_energy_gradient():
    mesh, x, v = setup()
    m = np.linspace(0.1, 0.4, mesh.n_vertices)
    g = np.array([0.3, -1.0, -9.81])
    grav = Gravity(m, g)
    f = grav.forces(x, v)
    np.testing.assert_allclose(f, m[:, None] * g, rtol=1e-15)  # f_i = m_i g
    assert grav.energy(x) == pytest.approx(-np.sum(m[:, None] * g * x))  # U = -Σ m_i g·x_i
    np.testing.assert_allclose(f, -fd_gradient(grav.energy, x), rtol=RTOL)
    assert grav.pattern_x is None and grav.pattern_v is None


def test_air_drag_closed_form_and_jacobian():
    mesh, x, v = setup(6)
    area = vertex_areas(mesh)
    drag = AirDrag(area, 0.7)
    f = drag.forces(x, v)
    np.testing.assert_allclose(f, -0.7 * area[:, None] * v, rtol=1e-15)  # f_i = -b A_i v_i
    D = dense_jacobian(drag.pattern_v, drag.jacobian_v(x, v), mesh.n_vertices)
    assert rel_err(D, fd_jacobian(lambda w: drag.forces(x, w), v)) < RTOL
    np.testing.assert_allclose(f, -fd_gradient(lambda w: drag.dissipation(x, w), v),
                               rtol=0, atol=RTOL * np.max(np.abs(f)))  # f = -dR/dv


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


def test_wind_jacobians_match_finite_differences():
    mesh, x, v = setup(7)
    wind = Wind(mesh.triangles, wind_velocity, 0.8, mesh.n_vertices)
    n, t = mesh.n_vertices, 0.5
    D = dense_jacobian(wind.pattern_v, wind.jacobian_v(x, v, t), n)
    assert rel_err(D, fd_jacobian(lambda w: wind.forces(x, w, t), v)) < RTOL
    assert np.max(np.abs(D - D.T)) <= 1e-14 * np.max(np.abs(D))  # -(cA/9) n nᵀ blocks
    assert np.linalg.eigvalsh(D).max() <= 1e-14 * np.max(np.abs(D))  # negative semi-definite
    J = dense_jacobian(wind.pattern_x_exact, wind.jacobian_x(x, v, t, exact=True), n)
    assert rel_err(J, fd_jacobian(lambda z: wind.forces(z, v, t), x)) < RTOL
    # the implicit matrix leaves wind's position dependence out
    assert wind.pattern_x is None and wind.jacobian_x(x, v, t) is None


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
