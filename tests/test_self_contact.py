"""Self-collision: the crossing counter, proximity pairs, continuous checks, friction, impact
zones, and the shirt in the wind that must not pass through itself."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.checks.shirt import bake, shirt_shot
from solvers import proximity as prox
from solvers.contact import SelfContact
from solvers.mesh import grid
from solvers.model import State

# one triangle (0, 1, 2) in the plane z = 0 and a separate edge (3, 4), plus a tiny second
# triangle holding the edge so that it is a mesh edge
TRI = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _edge_through(z_top, z_bottom, at=(0.2, 0.2)):
    """The triangle and a triangle (3, 4, 5) whose edge 3–4 is vertical at ``at``."""
    x, y = at
    pts = np.array([[x, y, z_top], [x, y, z_bottom], [x + 0.5, y + 3.0, z_top]])
    return np.concatenate([TRI, pts]), np.array([[0, 1, 2], [3, 4, 5]])


def _probe(p):
    """The triangle with a probe triangle (3, 4, 5) standing upright on its corner 3 at p."""
    p = np.asarray(p, float)
    x = np.concatenate([TRI, [p, p + [0.0, 0.0, 0.5], p + [0.05, 0.0, 0.5]]])
    return x, np.array([[0, 1, 2], [3, 4, 5]])


# --------------------------------------------------------------------------- crossings
def test_crossing_counter_counts_an_edge_through_a_triangle_and_not_one_beside_it():
    """Triangle 1 pierces triangle 0: its edge 3–4 passes through triangle 0, and the edge
    1–2 of triangle 0 passes through triangle 1 (two triangles cut each other along a
    segment whose ends are two such crossings)."""
    x, tris = _edge_through(0.5, -0.5)
    edges = prox.mesh_edges(tris)
    found = {(tuple(edges[e]), t) for e, t in prox.crossing_pairs(x, tris)}
    assert found == {((3, 4), 0), ((1, 2), 1)}
    x_beside, _ = _edge_through(0.5, -0.5, at=(0.7, 0.7))     # outside the triangle
    assert prox.count_crossings(x_beside, tris) == 0
    x_above, _ = _edge_through(0.5, 0.1)                       # ends above the plane
    assert prox.count_crossings(x_above, tris) == 0


def test_crossing_counter_matches_brute_force_on_a_crumpled_sheet():
    mesh = grid((1.0, 1.0), (15, 15))
    rng = np.random.default_rng(4)
    x = mesh.rest + rng.normal(size=mesh.rest.shape) * 0.06
    fast = prox.crossing_pairs(x, mesh.triangles)
    slow = prox.crossing_pairs_bruteforce(x, mesh.triangles)
    assert len(slow) > 50
    assert set(map(tuple, fast)) == set(map(tuple, slow))
    assert prox.count_crossings(mesh.rest, mesh.triangles) == 0


# --------------------------------------------------------------------------- proximity
def _two_layers(gap, shape=(6, 6), size=0.5):
    """Two sheets, one ``gap`` m above the other, as one mesh."""
    sheet = grid((size, size), shape)
    rest = np.concatenate([sheet.rest, sheet.rest + [0.0, 0.0, gap]])
    tris = np.concatenate([sheet.triangles, sheet.triangles + sheet.n_vertices])
    return rest, tris, sheet.n_vertices


def test_layers_close_at_rest_still_repel_and_ring_neighbours_do_not():
    """Exclusion is by topology: two layers 3 mm apart at rest (thickness 5 mm) are in
    contact, though a distance rule (pairs closer at rest than an edge) would drop them; a
    single flat sheet, all of whose vertices are within an edge of their neighbours, has no
    pair in contact."""
    rest, tris, n = _two_layers(0.003)
    term = SelfContact(rest, tris, np.ones(len(rest)), 0.005, 100.0)
    ids, alpha, normal, dist = term.pairs(rest)
    upper = ids >= n
    assert len(ids) and np.all(upper.any(axis=1) & ~upper.all(axis=1))
    np.testing.assert_allclose(dist, 0.003, rtol=1e-9)
    np.testing.assert_allclose(np.abs(normal[:, 2]), 1.0, rtol=1e-12)
    # every upper vertex over the lower sheet's inside is pushed up with k (d - 3 mm) in all
    f = term.forces(rest, np.zeros_like(rest))
    assert np.all(f[n:, 2] >= 0) and np.all(f[:n, 2] <= 0)
    np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1e-12)
    flat = grid((0.5, 0.5), (6, 6))
    alone = SelfContact(flat.rest, flat.triangles, np.ones(flat.n_vertices), 0.05, 100.0)
    assert len(alone.pairs(flat.rest)[0]) == 0


def test_friction_cuts_tangential_slip_by_mu_times_the_normal_correction():
    """A free vertex 2 mm over the inside of a pinned triangle (thickness 5 mm) moving down by
    1 mm and sideways by 10 mm: the filter raises its normal displacement to 0.1 (5 − 2) mm =
    0.3 mm and cuts its slip by μ (1.3 mm + h² k (d − dist) / m)."""
    x0, tris = _probe([0.25, 0.25, 0.002])
    mass = np.ones(6)
    free = np.array([False, False, False, True, False, False])
    mu, k, h = 0.4, 50.0, 0.01
    term = SelfContact(x0, tris, mass, 0.005, k, friction=mu, free=free)
    dx = np.zeros((6, 3))
    dx[3] = [0.010, 0.0, -0.001]
    v = dx / h
    new = term.project(State(x0, np.zeros((6, 3)), 0.0), State(x0 + dx, v, h), h)
    moved = new.x[3] - x0[3]
    assert moved[2] == pytest.approx(0.1 * (0.005 - 0.002), abs=1e-15)
    normal_change = 0.0003 + 0.001
    cut = mu * (normal_change + h * h * k * (0.005 - 0.002))
    assert moved[0] == pytest.approx(0.010 - cut, abs=1e-15)
    np.testing.assert_array_equal(np.delete(new.x, 3, axis=0), np.delete(x0, 3, axis=0))
    np.testing.assert_allclose(new.v[3], v[3] + (moved - dx[3]) / h, atol=1e-12)


# --------------------------------------------------------------------------- continuous checks
def test_a_vertex_shot_through_a_triangle_in_one_step_is_stopped_on_its_side():
    """The vertex goes from 1 cm above to 1 cm below the triangle within one step (nothing
    is within the thickness at the start): the continuous check stops it above, at about
    the separation, with momentum conserved."""
    x0, tris = _probe([0.25, 0.25, 0.01])
    mass = np.array([1.0, 2.0, 3.0, 0.5, 0.5, 0.5])
    term = SelfContact(x0, tris, mass, 0.004, 10.0)
    dx = np.zeros((6, 3))
    dx[3:] = [0.0, 0.0, -0.02]
    h = 0.01
    new = term.project(State(x0, np.zeros((6, 3)), 0.0), State(x0 + dx, dx / h, h), h)
    assert term.n_impulses >= 1
    p, tri = new.x[3], new.x[:3]
    n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    n /= np.linalg.norm(n)
    # above, about the separation (the triangle tilts: its corners' masses differ)
    assert 0.5 * term.sep < (p - tri[0]) @ n < 2 * term.sep
    np.testing.assert_allclose((mass[:, None] * (new.x - x0)).sum(axis=0),
                               (mass[:, None] * dx).sum(axis=0), atol=1e-15)
    assert prox.count_crossings(new.x, tris) == 0
    assert prox.count_crossings(x0 + dx, tris) > 0                   # uncorrected, it would


def test_crossed_edges_are_stopped_and_impact_zones_catch_what_passes_do_not():
    """Two sticks 2 cm apart, each the foot of an upright triangle (one standing above, one
    hanging below), cross over in one step: the continuous check stops them with the upper
    stick the separation above the lower one, symmetrically. With the Gauss–Seidel passes
    switched off the sticks' four vertices form an impact zone that moves as one rigid body
    instead: with no net momentum or angular momentum it stays where it was. Either way
    nothing crosses at the end, and the uncorrected step would have."""
    x0 = np.array([[-0.5, 0.0, 0.01], [0.5, 0.0, 0.01], [0.0, 0.0, 0.51],
                   [0.0, -0.5, -0.01], [0.0, 0.5, -0.01], [0.0, 0.0, -0.51]])
    tris = np.array([[0, 1, 2], [3, 4, 5]])
    dx = np.zeros_like(x0)
    dx[:3, 2] = -0.03
    dx[3:, 2] = +0.03
    h = 0.01
    assert prox.count_crossings(x0 + dx, tris) > 0
    for passes in (8, 0):
        term = SelfContact(x0, tris, np.ones(6), 0.004, 10.0, max_passes=passes)
        new = term.project(State(x0, np.zeros_like(x0), 0.0), State(x0 + dx, dx / h, h), h)
        assert prox.count_crossings(new.x, tris) == 0
        upper, lower = new.x[[0, 1], 2], new.x[[3, 4], 2]
        assert upper.mean() > lower.mean()
        if passes == 0:
            assert term.n_zone_rounds >= 1 and term.n_impulses == 0
            zone = [0, 1, 3, 4]
            np.testing.assert_allclose(new.x[zone], x0[zone], atol=1e-15)
            np.testing.assert_array_equal(new.x[[2, 5]], (x0 + dx)[[2, 5]])
        else:
            assert term.n_impulses >= 1 and term.n_zone_rounds == 0
            np.testing.assert_allclose(upper, upper[0], atol=1e-15)     # symmetric
            assert upper.mean() - lower.mean() == pytest.approx(term.sep, rel=1e-9)


# --------------------------------------------------------------------------- the shirt
@pytest.fixture(scope="module")
def shirt_bakes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("shirt")
    # the control needs less time to pass through itself
    return {on: bake(shirt_shot(folder, on, 3.0 if on else 1.5)) for on in (True, False)}


def test_shirt_in_gusty_wind_does_not_pass_through_itself(shirt_bakes):
    """A T-shirt of about 1,400 vertices hanging by its shoulders in gusts that press its
    front onto its back for 3 s: with self-collision no edge crosses a triangle at the end;
    without it (the control, 1.5 s) the cloth passes through itself in many places."""
    x, _, scene = shirt_bakes[True]
    assert 1200 < scene.model.n < 1500
    assert prox.count_crossings(x, scene.model.mesh.triangles) == 0
    x_free, _, scene_free = shirt_bakes[False]
    assert prox.count_crossings(x_free, scene_free.model.mesh.triangles) > 50
    # the layers did meet: the continuous checks had to stop vertices and edges many times
    sc = next(t for t in scene.model.terms if isinstance(t, SelfContact))
    assert sc.n_impulses > 100 and sc.n_frozen == 0
