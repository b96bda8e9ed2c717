"""Strain limiting (fast projection): the limit is met where it can be, and the velocity
update never adds energy nor momentum."""

from __future__ import annotations

import numpy as np
import pytest
from models import sheet

from solvers.integrators.strain_limit import StrainLimiter
from solvers.model import PinGroup


def _limiter(model, limit=0.1):
    structural = [s for s in model.springs if s.limit_strain]
    inv_mass = np.where(model.free, 1.0 / model.mass, 0.0)
    return StrainLimiter(structural, inv_mass, limit), structural[0]


def test_projection_meets_the_limit_and_keeps_pins_and_momentum():
    model = sheet(res=9, pins=[PinGroup([0, 8])])
    lim, springs = _limiter(model)
    rng = np.random.default_rng(1)
    x = model.mesh.rest * 1.15 + 0.01 * rng.standard_normal(model.mesh.rest.shape)
    x[[0, 8]] = model.mesh.rest[[0, 8]]
    y = lim.project(x)
    # every structural spring within (1 + 0.1) l0, to the projection's 1e-3 of the target
    assert springs.strain(y).max() <= 0.1 + 1.1e-3
    np.testing.assert_array_equal(y[[0, 8]], x[[0, 8]])     # pins have infinite mass
    unpinned = sheet(res=9)
    lim2, _ = _limiter(unpinned)
    y2 = lim2.project(x)
    m = unpinned.mass[:, None]
    # internal constraint forces: the mass-weighted centre does not move
    np.testing.assert_allclose((m * y2).sum(0), (m * x).sum(0), atol=1e-12)


def test_velocity_limit_removes_stretching_rate_without_adding_energy():
    model = sheet(res=7)
    lim, springs = _limiter(model, limit=0.05)
    x = lim.project(model.mesh.rest * 1.2)
    rng = np.random.default_rng(2)
    v = rng.standard_normal(x.shape)
    w = lim.limit_velocity(x, v)
    # the projection is M-orthogonal: kinetic energy can only drop; momentum is kept
    assert model.kinetic_energy(w) <= model.kinetic_energy(v) + 1e-12
    m = model.mass[:, None]
    np.testing.assert_allclose((m * w).sum(0), (m * v).sum(0), atol=1e-10)
    # no spring at the limit is still stretching
    i, j = springs.edges.T
    d = x[i] - x[j]
    at_limit = springs.strain(x) >= 0.05 * (1 - 1e-3)
    rate = np.einsum("ij,ij->i", d, w[i] - w[j]) / np.linalg.norm(d, axis=1)
    assert at_limit.any() and rate[at_limit].max() < 1e-9
    # the limit is one-sided: a sheet contracting towards its centre (every spring at the
    # limit shortening) keeps its velocities exactly, where a two-sided constraint would
    # stop the springs at the limit from coming back
    c = x.mean(axis=0) - x
    np.testing.assert_array_equal(lim.limit_velocity(x, c), c)


def test_pins_pulled_apart_gain_no_energy_from_the_limiter():
    """Pins moved to 3× their distance make the limit infeasible; the limiter must then not
    feed its displacement back as kinetic energy."""
    model = sheet(res=5, k=1000.0, kd=0.0, gravity=(0, 0, 0), pins=[PinGroup([0]), PinGroup([4])])
    lim, _ = _limiter(model)
    x = model.mesh.rest.copy()
    x[4, 0] = 3.0 * x[4, 0]
    v = np.zeros_like(x)
    for _ in range(20):
        x = lim.project(x)
        v = lim.limit_velocity(x, v)
    assert model.kinetic_energy(v) == pytest.approx(0.0, abs=1e-20)


def _membrane_limiter(res=7, limit=0.05, pins=()):
    from solvers.fem import Membrane
    from solvers.mesh import grid, lumped_masses

    mesh = grid((1.0, 1.0), (res, res))
    mass = lumped_masses(mesh, 0.1)
    membrane = Membrane(mesh.triangles, mesh.rest, 1000.0, 1000.0, 300.0)
    inv_mass = 1.0 / mass
    inv_mass[list(pins)] = 0.0
    return StrainLimiter([], inv_mass, limit, membranes=[membrane]), membrane, mesh, mass


def test_triangle_stretch_gradient_matches_finite_differences():
    """∂σ₁/∂x = (v₁·B_a) u₁, checked by central differences on a random sheared stretch."""
    lim, membrane, mesh, _ = _membrane_limiter(res=4)
    rng = np.random.default_rng(5)
    x = mesh.rest @ np.array([[1.3, 0.2, 0.1], [0.1, 0.9, 0.3], [0, 0, 1.0]]) \
        + 0.02 * rng.standard_normal(mesh.rest.shape)
    fam = lim.families[0]
    idx = np.arange(len(fam.elements))
    s, g = fam.gradients(x, idx)
    np.testing.assert_allclose(s[:fam.m], membrane.strain(x) + 1.0, rtol=1e-12)
    assert np.all(s[fam.m:] <= s[:fam.m])                  # σ₂ rows after the σ₁ rows
    np.testing.assert_allclose(fam.stretch(x), s, rtol=1e-14)
    eps = 1e-6
    for t in (0, 5, 11, fam.m + 3, fam.m + 11):
        for a in range(3):
            for c in range(3):
                xp, xm = x.copy(), x.copy()
                xp[fam.elements[t, a], c] += eps
                xm[fam.elements[t, a], c] -= eps
                fd = (fam.stretch(xp, [t])[0] - fam.stretch(xm, [t])[0]) / (2 * eps)
                assert g[t, a, c] == pytest.approx(fd, abs=1e-7)


def test_triangle_projection_meets_the_limit_and_keeps_pins_and_momentum():
    lim, membrane, mesh, mass = _membrane_limiter(limit=0.05)
    rng = np.random.default_rng(3)
    # 30 % uniform stretch plus a shear: every triangle far over the limit
    x = mesh.rest @ np.array([[1.3, 0.1, 0.0], [0.0, 1.2, 0.0], [0, 0, 1.0]]) \
        + 0.005 * rng.standard_normal(mesh.rest.shape)
    y = lim.project(x)
    assert membrane.strain(x).min() > 0.15
    assert membrane.strain(y).max() <= 0.05 + 1.1e-3
    m = mass[:, None]
    np.testing.assert_allclose((m * y).sum(0), (m * x).sum(0), atol=1e-12)
    pinned, _, _, _ = _membrane_limiter(limit=0.05, pins=(0, 6))
    xp = x.copy()
    xp[[0, 6]] = mesh.rest[[0, 6]]            # pins where the limit can be met
    z = pinned.project(xp)
    np.testing.assert_array_equal(z[[0, 6]], xp[[0, 6]])
    assert membrane.strain(z).max() <= 0.05 + 1.1e-3


def test_triangle_velocity_limit_adds_no_energy_and_stops_stretching():
    lim, membrane, mesh, mass = _membrane_limiter(limit=0.05)
    x = lim.project(mesh.rest * 1.2)
    v = np.random.default_rng(4).standard_normal(x.shape)
    w = lim.limit_velocity(x, v)
    ke = lambda u: 0.5 * float(np.sum(mass * np.einsum("ij,ij->i", u, u)))  # noqa: E731
    assert ke(w) <= ke(v) + 1e-12
    m = mass[:, None]
    np.testing.assert_allclose((m * w).sum(0), (m * v).sum(0), atol=1e-10)
    fam = lim.families[0]
    at_limit = np.flatnonzero(fam.stretch(x) >= 1.05 * (1 - 1e-3))
    _, g = fam.gradients(x, at_limit)
    rate = np.einsum("mak,mak->m", g, w[fam.elements[at_limit]])
    assert len(at_limit) and rate.max() < 1e-9
    # one-sided: a contraction towards the centre (every triangle at the limit shrinking)
    # keeps its velocities exactly
    c = x.mean(axis=0) - x
    np.testing.assert_array_equal(lim.limit_velocity(x, c), c)


def test_strain_terms_are_the_flagged_terms_else_every_spring_set():
    """``ClothModel.strain_terms`` (what max_strain measures and the limiter projects) is
    chosen by ``limit_strain``, not by name. A sheet sheared by γ = 0.2 (``x += γ y``): the
    horizontal springs keep their length, the vertical ones stretch by ``√(1 + γ²) - 1``, the
    diagonals (1, 1) by ``√((1 + γ)² + 1)/√2 - 1``."""
    from solvers.fem import Membrane
    from solvers.forces import SpringSet
    from solvers.integrators import make_integrator
    from solvers.mesh import grid, grid_springs, lumped_masses
    from solvers.model import ClothModel, Pins

    mesh = grid((1.0, 1.0), (4, 4))
    edges = grid_springs(4, 4)
    mass = lumped_masses(mesh, 0.1)

    def model(flag_structural, membrane=None):
        terms = [SpringSet.at_rest(name, edges[name], mesh.rest, 100.0, 0.0,
                                   limit_strain=flag_structural and name == "structural")
                 for name in ("structural", "shear")]
        return ClothModel(mesh, mass, tuple(terms) + ((membrane,) if membrane else ()),
                          Pins(mesh.rest))

    gamma = 0.2
    x = mesh.rest.copy()
    x[:, 0] += gamma * mesh.rest[:, 1]
    vertical, diagonal = np.sqrt(1 + gamma**2) - 1, np.sqrt((1 + gamma) ** 2 + 1) / np.sqrt(2) - 1
    flagged, unflagged = model(True), model(False)
    assert [t.name for t in flagged.strain_terms] == ["structural"]
    assert flagged.max_strain(x) == pytest.approx(vertical, rel=1e-12)
    # no spring set flagged: every spring set
    assert [t.name for t in unflagged.strain_terms] == ["structural", "shear"]
    assert unflagged.max_strain(x) == pytest.approx(diagonal, rel=1e-12)
    # a membrane counts where flagged (the default) and not otherwise; the implicit strain
    # limiter takes the same selection
    for flag in (True, False):
        membrane = Membrane(mesh.triangles, mesh.rest, 1000.0, 1000.0, 300.0,
                            limit_strain=flag)
        m = model(True, membrane)
        assert (membrane in m.strain_terms) == flag
        assert m.max_strain(1.5 * mesh.rest) == pytest.approx(0.5, rel=1e-12)
        alone = ClothModel(mesh, mass, (membrane,), Pins(mesh.rest))
        limiter = make_integrator("backward_euler", alone, strain_limit=0.1).limiter
        assert (limiter is not None) == flag
        if flag:
            assert len(limiter.families) == 1 and limiter.families[0].m == len(mesh.triangles)
