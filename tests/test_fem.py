"""Continuum cloth (solvers.fem): derivatives, invariance, closed forms, refinement, stiffness."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from solvers.fem import (
    HingeBending,
    Membrane,
    _orthotropic_tensor,
    _positive_part_2x2,
    _voigt,
    continuum_terms,
    dihedral_angles,
)
from solvers.forces import AirDrag, Gravity, dense_jacobian
from solvers.integrators import make_integrator
from solvers.mesh import grid, interior_hinges, lumped_masses, vertex_areas
from solvers.model import ClothModel, PinGroup, Pins

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
RNG = np.random.default_rng(7)


def _membrane(mesh, damping=0.05):
    return Membrane(mesh.triangles, mesh.rest, warp=1000.0, weft=400.0, shear=30.0,
                    poisson=0.3, damping=damping, uvs=mesh.uvs)


def _hinges(mesh, damping=0.05, rest_angle=None):
    return HingeBending(interior_hinges(mesh.triangles), mesh.rest, 0.01, damping=damping,
                        rest_angle=rest_angle)


def _terms():
    mesh = grid((1.0, 0.8), (4, 3))
    h = len(interior_hinges(mesh.triangles))
    return mesh, {"membrane": _membrane(mesh),
                  "hinge": _hinges(mesh, rest_angle=0.2 * RNG.standard_normal(h))}


def _rel(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


@pytest.fixture(scope="module")
def deformed():
    mesh, terms = _terms()
    x = mesh.rest + 0.08 * RNG.standard_normal(mesh.rest.shape)
    v = RNG.standard_normal(mesh.rest.shape)
    return mesh, terms, x, v


# --------------------------------------------------------------------------- derivatives
@pytest.mark.parametrize("kind", ["membrane", "hinge"])
def test_projected_jacobian_is_symmetric_negative_semidefinite(deformed, kind):
    mesh, terms, x, v = deformed
    _assert_definite_where_exact_is_not(terms[kind], x, v, mesh.n_vertices)


def _assert_definite_where_exact_is_not(t, x, v, n):
    """The definite Jacobian is symmetric negative semi-definite while the exact one has
    unstable directions (so the definite part did something); returns both, dense."""
    J = dense_jacobian(t.pattern_x, t.jacobian_x(x, v, 0.0), n)
    Je = dense_jacobian(t.pattern_x, t.jacobian_x(x, v, 0.0, exact=True), n)
    scale = np.abs(Je).max()
    assert np.abs(J - J.T).max() < 1e-10 * scale
    assert np.linalg.eigvalsh(J).max() < 1e-10 * scale
    assert np.linalg.eigvalsh(0.5 * (Je + Je.T)).max() > 1e-3 * scale
    return J, Je


def _folded(rest, angle=np.radians(170.0), squeeze=0.85):
    """The sheet folded by ``angle`` about the line x = 0.5 (x > 0.5 rotated up about it),
    squeezed to ``squeeze`` along y and slightly wrinkled: strong folds plus compression."""
    x = rest.copy()
    u = x[:, 0] - 0.5
    up = u > 0
    x[up, 0], x[up, 2] = 0.5 + u[up] * np.cos(angle), u[up] * np.sin(angle)
    x[:, 1] *= squeeze
    return x + 0.01 * RNG.standard_normal(x.shape)


STATES = {
    "compressed": lambda X: X * np.array([0.7, 0.8, 1.0]) + 0.02 * RNG.standard_normal(X.shape),
    "crumpled": lambda X: 0.85 * X + 0.1 * RNG.standard_normal(X.shape),
    "folded": _folded,
}


@pytest.mark.parametrize("state", sorted(STATES))
@pytest.mark.parametrize("kind", ["membrane", "hinge"])
def test_definite_jacobian_is_negative_semidefinite_in_compression_and_folds(kind, state):
    mesh = grid((1.0, 0.8), (5, 4))
    h = len(interior_hinges(mesh.triangles))
    t = _membrane(mesh) if kind == "membrane" else \
        _hinges(mesh, rest_angle=0.2 * RNG.standard_normal(h))
    x, v, n = STATES[state](mesh.rest), RNG.standard_normal(mesh.rest.shape), mesh.n_vertices
    J, Je = _assert_definite_where_exact_is_not(t, x, v, n)
    if kind == "membrane":
        S = np.einsum("abcd,mcd->mab", t.C, t.green_strain(x))
        assert np.linalg.eigvalsh(S).min() < 0           # some triangles are compressed


@pytest.mark.parametrize("rotate", [False, True])
def test_definite_membrane_jacobian_is_exact_in_tension(rotate):
    """Uniform biaxial stretch (S positive definite everywhere): definite = exact."""
    mesh = grid((1.0, 0.8), (5, 4))
    t = _membrane(mesh, damping=0.0)
    x = mesh.rest * np.array([1.1, 1.05, 1.0])
    if rotate:
        x = _rigid(x)
    S = np.einsum("abcd,mcd->mab", t.C, t.green_strain(x))
    assert np.linalg.eigvalsh(S).min() > 0
    n = mesh.n_vertices
    J = dense_jacobian(t.pattern_x, t.jacobian_x(x, None, 0.0), n)
    Je = dense_jacobian(t.pattern_x, t.jacobian_x(x, None, 0.0, exact=True), n)
    assert _rel(J, Je) < 1e-12


def test_definite_membrane_jacobian_drops_only_compressive_stress():
    """Stretched along warp, shortened along weft (S22 < 0 < S11 on every triangle): the
    definite part differs from the exact one by exactly the geometric stiffness of the
    compressive stress, ``J - J_exact = Σ A0 (B S₋ Bᵀ) ⊗ I₃``, ``S₋ = diag(0, S22)`` — the
    continuum form of clamping a compressed spring's transverse stiffness."""
    mesh = grid((1.0, 0.8), (5, 4))
    t = _membrane(mesh, damping=0.0)
    x = mesh.rest * np.array([1.1, 0.9, 1.0])
    S = np.einsum("abcd,mcd->mab", t.C, t.green_strain(x))
    assert np.all(S[:, 1, 1] < 0) and np.all(S[:, 0, 0] > 0)
    np.testing.assert_allclose(S[:, 0, 1], 0.0, atol=1e-12 * np.abs(S).max())
    n = mesh.n_vertices
    J = dense_jacobian(t.pattern_x, t.jacobian_x(x, None, 0.0), n)
    Je = dense_jacobian(t.pattern_x, t.jacobian_x(x, None, 0.0, exact=True), n)
    neg = np.zeros((n, n))
    Sm = np.zeros_like(S)
    Sm[:, 1, 1] = S[:, 1, 1]
    G = t.area[:, None, None] * np.einsum("maz,mzy,mby->mab", t.B, Sm, t.B)
    np.add.at(neg, (t.tris[:, :, None], t.tris[:, None, :]), G)
    assert _rel(J - Je, np.kron(neg, np.eye(3))) < 1e-10
    assert np.abs(J - Je).max() > 1e-3 * np.abs(Je).max()


def test_definite_bending_jacobian_is_exact_at_rest():
    """A curved rest shape moved rigidly: every hinge at its rest angle, definite = exact."""
    mesh = grid((1.0, 0.8), (5, 4))
    rest = mesh.rest.copy()
    rest[:, 2] = 0.1 * np.sin(3 * rest[:, 0]) + 0.05 * RNG.standard_normal(len(rest))
    t = HingeBending(interior_hinges(mesh.triangles), rest, 0.01)
    assert np.abs(t.rest_angle).max() > 0.1
    x, n = _rigid(rest), mesh.n_vertices
    J = dense_jacobian(t.pattern_x, t.jacobian_x(x, None, 0.0), n)
    Je = dense_jacobian(t.pattern_x, t.jacobian_x(x, None, 0.0, exact=True), n)
    assert _rel(J, Je) < 1e-10


def test_dihedral_gradient_closed_form_matches_forward_differentiation():
    mesh = grid((1.0, 0.8), (5, 4))
    hinges = interior_hinges(mesh.triangles)
    for x in (mesh.rest, mesh.rest + 0.15 * RNG.standard_normal(mesh.rest.shape),
              _folded(mesh.rest)):
        theta1, g1 = dihedral_angles(x, hinges, order=1)
        theta2, g2, _ = dihedral_angles(x, hinges, order=2)
        np.testing.assert_allclose(theta1, theta2, rtol=0, atol=1e-13)
        np.testing.assert_allclose(dihedral_angles(x, hinges), theta2, rtol=0, atol=1e-13)
        assert _rel(g1, g2) < 1e-12


def test_compiled_hinge_forces_match_numpy():
    """The numba kernel of ``HingeBending.forces`` (closed-form gradient per hinge, the
    fold-rate damper) gives the vectorized numpy forces to round-off: rest, random, folded
    and a wing collapsed onto its edge; and a zero-length edge (its two vertices at one point)
    has no force in either (numpy gave NaN: 0/0 where the height floor is 0 too)."""
    from solvers.fem import HingeBending

    pytest.importorskip("numba")
    mesh = grid((1.0, 0.8), (9, 7))
    hinges = interior_hinges(mesh.triangles)
    fast = HingeBending(hinges, mesh.rest, 2e-4, damping=0.02, compiled=True)
    slow = HingeBending(hinges, mesh.rest, 2e-4, damping=0.02, compiled=False)
    collapsed = mesh.rest.copy()
    h = hinges[len(hinges) // 2]
    collapsed[h[2]] = 0.5 * (collapsed[h[0]] + collapsed[h[1]])
    v = RNG.standard_normal(mesh.rest.shape)
    for x in (mesh.rest + 0.01, mesh.rest + 0.15 * RNG.standard_normal(mesh.rest.shape),
              _folded(mesh.rest), collapsed):
        for vel in (v, None):
            ref = slow.forces(x, vel)
            assert np.abs(fast.forces(x, vel) - ref).max() <= 1e-12 * np.abs(ref).max() + 1e-18
    x = mesh.rest.copy()
    x[h[1]] = x[h[0]]
    for term in (fast, slow):
        f = term.forces(x, v)
        assert np.all(np.isfinite(f))


def test_positive_part_2x2_matches_eigendecomposition():
    S = RNG.standard_normal((2000, 2, 2))
    S = S + S.transpose(0, 2, 1)
    S[:4] = [[[0, 0], [0, 0]], [[1, 0], [0, -2]], [[-1, 3], [3, -1]], [[2, 2], [2, 2]]]
    S[4:8] = -np.abs(S[4:8]) - 5 * np.eye(2)             # negative definite
    S[8:12] = np.abs(S[8:12]) + 5 * np.eye(2)            # positive definite
    w, V = np.linalg.eigh(S)
    ref = (V * np.maximum(w, 0.0)[:, None, :]) @ V.transpose(0, 2, 1)
    a, b, c = _positive_part_2x2(S[:, 0, 0], S[:, 0, 1], S[:, 1, 1])
    got = np.stack([np.stack([a, b], -1), np.stack([b, c], -1)], -2)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13 * np.abs(S).max())


@pytest.mark.parametrize("poisson", [0.0, 0.3, 0.99])
def test_orthotropic_tensor_is_positive_definite_on_strains(poisson):
    """The material stiffness F C Fᵀ is PSD because C is: E:C:E > 0 for every symmetric E ≠ 0,
    through the Voigt matrix the definite Jacobian uses."""
    C = _orthotropic_tensor(1000.0, 400.0, 30.0, poisson)
    Cv = _voigt(C)
    assert np.linalg.eigvalsh(Cv).min() > 0
    E = RNG.standard_normal((50, 2, 2))
    E = E + E.transpose(0, 2, 1)
    e = np.stack([E[:, 0, 0], E[:, 1, 1], 2 * E[:, 0, 1]], 1)
    np.testing.assert_allclose(np.einsum("mab,abcd,mcd->m", E, C, E),
                               np.einsum("mv,vw,mw->m", e, Cv, e), rtol=1e-12)
    # on all 2x2 tensors (the antisymmetric part is in the null space)
    assert np.linalg.eigvalsh(C.reshape(4, 4)).min() > -1e-12 * np.abs(C).max()


def _rigid(x):
    Q, _ = np.linalg.qr(RNG.standard_normal((3, 3)))
    Q *= np.sign(np.linalg.det(Q))
    return x @ Q.T + np.array([0.3, -1.2, 2.0])


@pytest.mark.parametrize("kind", ["membrane", "hinge"])
def test_no_force_at_rest_or_after_rigid_motion(kind):
    mesh = grid((1.0, 0.8), (5, 4))
    t = _membrane(mesh) if kind == "membrane" else _hinges(mesh)
    x = _rigid(mesh.rest)
    # rigid velocity ω × x + u: no strain rate, no damping force
    v = np.cross(np.array([0.4, -0.1, 0.7]), x) + np.array([1.0, 2.0, 3.0])
    # a force of 1e-9 of the force a 10 % stretch gives is round-off
    ref = np.abs(t.forces(mesh.rest * 1.1, None)).max() if kind == "membrane" else \
        np.abs(t.forces(mesh.rest + 0.1 * RNG.standard_normal(mesh.rest.shape), None)).max()
    for y, w in ((mesh.rest, None), (x, v)):
        assert np.abs(t.forces(y, w)).max() < 1e-9 * ref
        assert abs(t.energy(y)) < 1e-12 * ref


# --------------------------------------------------------------------------- closed forms
def test_patch_uniform_stretch():
    """x = diag(λ1, λ2, 1) X on a flat square of 32 triangles: constant strain
    E11 = (λ1² - 1)/2, E22 = (λ2² - 1)/2, so U = A [½ C11 E11² + ½ C22 E22² + C12 E11 E22],
    interior nodes carry no force and the x_max edge carries -P11 · height with
    P11 = λ1 (C11 E11 + C12 E22)."""
    w, h = 1.0, 0.6
    mesh = grid((w, h), (5, 5))
    c11, c22, nu = 1000.0, 400.0, 0.3
    t = Membrane(mesh.triangles, mesh.rest, c11, c22, 30.0, nu, uvs=mesh.uvs)
    l1, l2 = 1.1, 0.97
    x = mesh.rest * np.array([l1, l2, 1.0])
    e11, e22 = 0.5 * (l1**2 - 1), 0.5 * (l2**2 - 1)
    c12 = nu * np.sqrt(c11 * c22)
    U = w * h * (0.5 * c11 * e11**2 + 0.5 * c22 * e22**2 + c12 * e11 * e22)
    assert t.energy(x) == pytest.approx(U, rel=1e-12)
    f = t.forces(x, None)
    X = mesh.rest
    inner = (X[:, 0] > 0) & (X[:, 0] < w) & (X[:, 1] > 0) & (X[:, 1] < h)
    assert np.abs(f[inner]).max() < 1e-10
    right = np.isclose(X[:, 0], w)
    assert f[right, 0].sum() == pytest.approx(-l1 * (c11 * e11 + c12 * e22) * h, rel=1e-12)
    np.testing.assert_allclose(t.green_strain(x)[:, 0, 0], e11, rtol=1e-12)


def test_warp_follows_uvs():
    """The warp axis is texture u: swapping u and v swaps which direction is stiff."""
    mesh = grid((1.0, 1.0), (3, 3))
    x = mesh.rest * np.array([1.1, 1.0, 1.0])
    stiff_x = Membrane(mesh.triangles, mesh.rest, 1000.0, 10.0, 5.0, uvs=mesh.uvs)
    stiff_y = Membrane(mesh.triangles, mesh.rest, 1000.0, 10.0, 5.0, uvs=mesh.uvs[:, ::-1])
    assert stiff_x.energy(x) == pytest.approx(100.0 * stiff_y.energy(x), rel=1e-12)


def test_a_panel_facing_the_warp_direction_has_one_warp():
    """Without UVs the warp is ``warp_direction`` (x) in each triangle's plane; a panel in
    the y-z plane faces it, and every triangle takes the next world axis, y: stretched along
    y it stores the warp's ½ C11 ε² A, along z the weft's (the first-edge fallback turned
    the warp from triangle to triangle: stretch along y gave 0.63x the warp's energy, along
    z 13x the weft's)."""
    mesh = grid((1.0, 1.0), (4, 4))
    rest = mesh.rest[:, [2, 0, 1]]          # the grid's x, y onto y, z: the panel faces x
    warp, weft, eps = 1000.0, 10.0, 1e-4
    t = Membrane(mesh.triangles, rest, warp, weft, 5.0)
    assert t.warp_fallbacks == len(mesh.triangles)
    for axis, modulus in ((1, warp), (2, weft)):
        x = rest.copy()
        x[:, axis] *= 1 + eps
        # Green strain of a stretch 1 + ε: ε + ε²/2
        e = eps + 0.5 * eps**2
        assert t.energy(x) == pytest.approx(0.5 * modulus * e**2, rel=1e-9), axis
    # a panel the warp direction lies in is left as it was
    assert Membrane(mesh.triangles, mesh.rest, warp, weft, 5.0).warp_fallbacks == 0


def test_a_tube_around_y_keeps_its_warp_round_it():
    """A tube around y without UVs: x projected into each triangle is the hoop direction,
    also where the tube nearly faces x (a 0.1 threshold sent a band of triangles to y, the
    hoop stretch storing 0.95x the warp's energy and the axial 5.6x the weft's)."""
    nu, nv = 65, 5
    g = grid((1.0, 1.0), (nu, nv))
    u, v = g.rest[:, 0], g.rest[:, 1]
    th = 2 * np.pi * u * (nu - 1) / nu + 0.3 * 2 * np.pi / nu
    rest = np.stack([0.2 * np.cos(th), v, 0.2 * np.sin(th)], 1)
    warp, weft, eps = 1000.0, 10.0, 1e-4
    t = Membrane(g.triangles, rest, warp, weft, 5.0)
    assert t.warp_fallbacks == 0
    e, area = eps + 0.5 * eps**2, t.area.sum()
    x = rest.copy()
    x[:, [0, 2]] *= 1 + eps
    assert t.energy(x) == pytest.approx(0.5 * warp * e**2 * area, rel=1e-3)
    x = rest.copy()
    x[:, 1] *= 1 + eps
    assert t.energy(x) == pytest.approx(0.5 * weft * e**2 * area, rel=1e-3)


def test_dihedral_angle_of_a_hinge():
    # edge along x; wings at +y (flat) and folded up by 0.7 rad out of the plane
    a = 0.7
    x = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -np.cos(a), np.sin(a)]], float)
    theta = dihedral_angles(x, np.array([[0, 1, 2, 3]]))
    assert abs(theta[0]) == pytest.approx(a, rel=1e-12)


@pytest.mark.parametrize("axis", [0, 1])
def test_cylinder_bending_energy(axis):
    """A grid rolled to radius R about a grid axis: U → ½ k A / R² (Grinspun et al. 2003 with
    w = |ē|²/(Ā0 + Ā1)); the hinges of the first cell row are missing, a 1/(N - 1) deficit."""
    N, R, k = 17, 2.0, 0.3
    mesh = grid((1.0, 1.0), (N, N))
    t = HingeBending(interior_hinges(mesh.triangles), mesh.rest, k)
    u = mesh.rest[:, axis]
    x = mesh.rest.copy()
    x[:, axis], x[:, 2] = R * np.sin(u / R), R * (1 - np.cos(u / R))
    assert t.energy(x) / (0.5 * k / R**2) == pytest.approx(1 - 1 / (N - 1), rel=1e-3)


def test_plasticity_creeps_beyond_yield_only():
    x = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0]], float)
    hinges = np.array([[0, 1, 2, 3]])
    t = HingeBending(hinges, x, 1.0, yield_angle=0.3, rate=2.0)
    a = 0.5
    bent = x.copy()
    bent[3] = [0.5, -np.cos(a), np.sin(a)]
    theta = dihedral_angles(bent, hinges)[0]
    t.update_plasticity(bent, dt=0.1)
    # rest angle moves by rate·dt = 0.2 of the excess |θ| - 0.3
    assert t.rest_angle[0] == pytest.approx(np.sign(theta) * 0.2 * (a - 0.3), rel=1e-12)
    before = t.rest_angle.copy()
    t.update_plasticity(x, dt=0.1)      # back to flat: |0 - θ̄| < yield, nothing moves
    np.testing.assert_array_equal(t.rest_angle, before)


# --------------------------------------------------------------------------- dynamics
def _sheet(n, warp=1000.0, weft=1000.0, shear=30.0, pins=("x_min", "x_max"), gravity=(0, 0, -9.81),
           bend=1e-5, damping=0.0, drag=0.0):
    """A 1 m horizontal sheet (xy, z = 1) with whole grid edges or corners pinned."""
    mesh = grid((1.0, 1.0), (n, n), (0.0, 0.0, 1.0))
    i, j = np.arange(n * n) % n, np.arange(n * n) // n
    select = {"x_min": i == 0, "x_max": i == n - 1, "y_min": j == 0, "y_max": j == n - 1,
              "corners_y_min": (j == 0) & ((i == 0) | (i == n - 1))}
    mask = np.any([select[p] for p in pins], axis=0)
    mass = lumped_masses(mesh, 0.2)
    terms = continuum_terms(mesh, warp=warp, weft=weft, shear=shear, bend=bend,
                            damping=damping)
    terms.append(Gravity(mass, gravity))
    if drag:
        terms.append(AirDrag(vertex_areas(mesh), drag))
    model = ClothModel(mesh, mass, terms, Pins(mesh.rest, [PinGroup(np.flatnonzero(mask))]))
    return model, terms[0]


def _settle(model, h, steps, vtol=1e-7):
    """Backward-Euler steps until the sheet is static (max |v| < vtol m/s)."""
    it = make_integrator("backward_euler", model, linear_solver="direct")
    s = model.initial_state()
    for _ in range(steps):
        s = it.step(s, h)
        if np.abs(s.v).max() < vtol:
            break
    assert np.abs(s.v).max() < vtol, "did not reach equilibrium"
    return s


def test_sag_converges_under_refinement():
    """Static sag of the centre of a sheet pinned along two opposite edges: successive
    differences over 5², 9², 17² shrink, so the discretization converges. With no Poisson
    coupling each strip is a shallow elastic cable: tension ``T = k ε``, ``ε ≈ (8/3)(δ/L)²``,
    ``T = q L² / (8 δ)``, so ``δ ≈ (3 q L⁴ / (64 k))^(1/3)`` with ``q = ρ g`` (bending and
    the shear coupling near the pinned edges account for the few % left)."""
    sags = []
    for n in (5, 9, 17):
        model, _ = _sheet(n)
        s = _settle(model, h=0.5, steps=200)
        centre = (n // 2) * n + n // 2
        sags.append(1.0 - s.x[centre, 2])
    d1, d2 = abs(sags[1] - sags[0]), abs(sags[2] - sags[1])
    cable = (3 * 0.2 * 9.81 / (64 * 1000.0)) ** (1 / 3)
    assert sags[-1] == pytest.approx(cable, rel=0.05), sags
    assert d2 < 0.6 * d1, sags


def test_stiff_membrane_is_stable_at_film_rate():
    """1e6 N/m membrane (shear 3e5 N/m), h = 1/24 s, 96 steps from rest, hanging from two
    corners: bounded, and the strain settles near the static ρ g L / k ~ 1e-6. One linearized
    backward-Euler step per frame stretches the sheet by up to ~40 % in the first, fastest
    swinging steps (the rotation the linearization misses; stiff springs show ~5 %;
    Newton-converged implicit Euler keeps it below 1e-4 but takes 15x longer)."""
    model, membrane = _sheet(9, warp=1e6, weft=1e6, shear=3e5, pins=("corners_y_min",),
                             bend=1e-4)
    it = make_integrator("backward_euler", model, linear_solver="direct")
    s = model.initial_state()
    worst = 0.0
    for _ in range(96):
        s = it.step(s, 1.0 / 24.0)
        assert np.all(np.isfinite(s.x))
        worst = max(worst, membrane.strain(s.x).max())
    assert worst < 0.5
    assert membrane.strain(s.x).max() < 2e-3
    assert np.abs(s.v).max() < 1.0
    assert s.x[:, 2].min() < 0.2          # it did fall and hang


def test_stiffer_warp_stretches_less():
    """Same sheet hanging from an edge under the same load, once along warp (x) and once
    along weft (y): warp 4x stiffer than weft, so in the linear range (strains of a few
    per cent here) the warp extension is a quarter of the weft's (measured 0.255)."""
    ext = {}
    for axis, edge in (("warp", "x_max"), ("weft", "y_max")):
        g = (-9.81, 0, 0) if axis == "warp" else (0, -9.81, 0)
        model, membrane = _sheet(7, warp=400.0, weft=100.0, pins=(edge,), gravity=g,
                                 drag=0.5)
        s = _settle(model, h=0.5, steps=300)
        k = 0 if axis == "warp" else 1
        ext[axis] = np.ptp(s.x[:, k]) - 1.0
    assert 0 < ext["warp"] and ext["warp"] / ext["weft"] == pytest.approx(0.25, rel=0.05), ext


# --------------------------------------------------------------------------- configs
@pytest.mark.parametrize("name", ["hanging_sheet_fem.yaml", "draped_fem.yaml"])
def test_configs_give_continuum_parameters(name):
    from pipeline.config import ContinuumConfig, load_config

    cfg = load_config(CONFIGS / name)
    m = cfg.garments[0].material
    assert m.model == "continuum"
    params = (m.continuum or ContinuumConfig()).parameters(m.moduli)
    mesh = grid((1.0, 1.0), (3, 3))
    terms = continuum_terms(mesh, **params)
    assert [t.name for t in terms] == ["membrane", "hinge_bending"]
    if name == "draped_fem.yaml":
        assert (params["warp"], params["weft"], params["yield_angle"]) == (1200.0, 800.0, 0.6)
    else:
        assert params["warp"] == params["weft"] == m.moduli.stretch


def test_a_hinge_whose_wing_collapses_onto_its_edge_stays_finite():
    """A wing vertex moved onto the hinge's edge (a triangle passing through collinear, as
    an inverted one does) gave NaN forces and Jacobians, and 4908 N a hair's breadth off the
    edge for k = 1e-5 N·m: the wing's height is floored at 1e-3 of the edge, so the force
    stays finite and bounded, and vanishes on the edge."""
    from solvers.fem import HingeBending

    rest = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 0.8, 0], [0.5, -0.8, 0]])
    term = HingeBending(np.array([[0, 1, 2, 3]]), rest, 1e-5)
    for wing in ([0.5, 0.0, 0.0], [0.5, 1e-9, 1e-9], [0.5, 1e-4, 1e-4]):
        x = rest.copy()
        x[2] = wing
        f = term.forces(x, np.zeros_like(x))
        assert np.all(np.isfinite(f)) and np.abs(f).max() < 1.0
        for exact in (False, True):
            assert np.all(np.isfinite(term.jacobian_x(x, np.zeros_like(x), exact=exact)))
    x = rest.copy()
    x[2] = [0.5, 0.0, 0.0]
    np.testing.assert_array_equal(term.forces(x, np.zeros_like(x))[2], 0.0)


@pytest.mark.parametrize("compiled", [True, False])
def test_a_spring_whose_ends_coincide_has_no_force_and_no_crash(compiled):
    """Two ends at one point (a collapsed row of a crumpled start): the spring has no
    direction, so no force, and its Jacobian is finite (the compiled kernel raised
    ZeroDivisionError, numpy gave NaN)."""
    from solvers.forces import SpringSet

    x = np.array([[0.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0]])
    s = SpringSet("structural", [[0, 1], [1, 2]], [0.5, 1.0], 100.0, 0.1, 3, compiled=compiled)
    f = s.forces(x, np.ones_like(x))
    assert np.all(np.isfinite(f))
    np.testing.assert_array_equal(f[0], 0.0)
    for exact in (False, True):
        assert np.all(np.isfinite(s.jacobian_x(x, np.ones_like(x), exact=exact)))
