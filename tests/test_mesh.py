"""Mesh topology, spring sets and lumped masses against hand counts and closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from solvers.mesh import (
    TriMesh,
    grid,
    grid_springs,
    interior_hinges,
    lumped_masses,
    mesh_springs,
    vertex_areas,
)


def as_set(edges):
    return {tuple(sorted(map(int, e))) for e in edges}


@pytest.mark.parametrize("plane, axes", [("xy", (0, 1, 2)), ("xz", (0, 2, 1)), ("yz", (1, 2, 0))])
def test_grid_vertex_order_is_row_major(plane, axes):
    nx, ny, w, h = 4, 3, 3.0, 1.0
    origin = np.array([0.5, -1.0, 2.0])
    mesh = grid((w, h), (nx, ny), origin=origin, plane=plane)
    assert mesh.grid_shape == (nx, ny) and mesh.n_vertices == nx * ny
    a0, a1, a2 = axes
    for j in range(ny):
        for i in range(nx):
            p = mesh.rest[j * nx + i] - origin
            # vertex j*nx + i at column i, row j: (i w/(nx-1), j h/(ny-1)) in the plane, 0 off it
            assert p[a0] == pytest.approx(i * w / (nx - 1), abs=1e-15)
            assert p[a1] == pytest.approx(j * h / (ny - 1), abs=1e-15)
            assert p[a2] == 0.0
    # 2 (nx-1)(ny-1) triangles, each of area w h / (2 (nx-1)(ny-1)), all facing the normal side
    assert len(mesh.triangles) == 2 * (nx - 1) * (ny - 1)
    np.testing.assert_allclose(mesh.triangle_areas(), w * h / (2 * (nx - 1) * (ny - 1)),
                               rtol=1e-14)
    x = mesh.rest[mesh.triangles]
    normal = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    if plane == "xy":
        assert np.all(normal[:, 2] > 0)  # counter-clockwise seen from +z


@pytest.mark.parametrize("nx, ny", [(2, 2), (3, 2), (5, 4), (7, 7)])
def test_grid_spring_counts_and_lengths(nx, ny):
    s = grid_springs(nx, ny)
    # structural: ny (nx-1) along rows + nx (ny-1) along columns = 2 nx ny - nx - ny
    assert len(s["structural"]) == 2 * nx * ny - nx - ny
    # shear: both diagonals of each of the (nx-1)(ny-1) cells
    assert len(s["shear"]) == 2 * (nx - 1) * (ny - 1)
    # bend: ny (nx-2) along rows + nx (ny-2) along columns
    assert len(s["bend"]) == ny * (nx - 2) + nx * (ny - 2)
    dx, dy = 1.0 / (nx - 1), 1.0 / (ny - 1)
    rest = grid((1.0, 1.0), (nx, ny)).rest
    length = {k: np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1) for k, e in s.items()}
    assert np.all(np.isclose(length["structural"], dx) | np.isclose(length["structural"], dy))
    np.testing.assert_allclose(length["shear"], np.hypot(dx, dy), rtol=1e-14)
    assert np.all(np.isclose(length["bend"], 2 * dx) | np.isclose(length["bend"], 2 * dy))
    # no duplicates within or across sets
    sets = [as_set(e) for e in s.values()]
    assert sum(map(len, sets)) == sum(len(e) for e in s.values())
    assert not (sets[0] & sets[1] or sets[0] & sets[2] or sets[1] & sets[2])
    # the grid's mesh_springs are the grid springs
    m = mesh_springs(grid((1.0, 1.0), (nx, ny)))
    for k in s:
        np.testing.assert_array_equal(m[k], s[k])


def two_quads() -> TriMesh:
    """tests/data/two_quads.obj, fan-triangulated as the loader does: (a,b,c,d) -> (a,b,c),
    (a,c,d). Vertices 0 1 2 on y = 0, 3 4 5 on y = 1."""
    rest = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0]], float)
    quads = np.array([[0, 1, 4, 3], [1, 2, 5, 4]])
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return TriMesh(rest, tris, quads)


def test_mesh_springs_on_quads():
    s = mesh_springs(two_quads())
    # structural: the 7 quad edges, without the triangulating diagonals
    assert as_set(s["structural"]) == {(0, 1), (1, 2), (3, 4), (4, 5), (0, 3), (1, 4), (2, 5)}
    # shear: both diagonals of each quad
    assert as_set(s["shear"]) == {(0, 4), (1, 3), (1, 5), (2, 4)}
    # bend: opposite vertices of the hinge across the shared edge 1-4 (triangles (0,1,4) and
    # (1,5,4)). The hinges across the quads' own diagonals give the other diagonal, which is
    # a shear spring already and must not be counted twice.
    assert as_set(s["bend"]) == {(0, 5)}
    sets = [as_set(e) for e in s.values()]
    assert not (sets[0] & sets[1] or sets[0] & sets[2] or sets[1] & sets[2])


def test_mesh_springs_on_triangles_only():
    m = two_quads()
    tri_only = TriMesh(m.rest, m.triangles)
    s = mesh_springs(tri_only)
    # every triangle edge is structural: 7 quad edges + 2 diagonals; no quads, no shear
    assert len(s["structural"]) == 9 and len(s["shear"]) == 0
    # 3 interior edges -> 3 hinges -> bend pairs (1,3), (0,5), (2,4)
    assert as_set(s["bend"]) == {(1, 3), (0, 5), (2, 4)}


def test_interior_hinges_two_triangles():
    tris = np.array([[0, 1, 2], [2, 1, 3]])
    h = interior_hinges(tris)
    # one interior edge (1, 2); opposite vertices 0 (first triangle) and 3 (second)
    np.testing.assert_array_equal(h, [[1, 2, 0, 3]])
    # a third triangle on the same edge makes it non-manifold: skipped
    assert len(interior_hinges(np.array([[0, 1, 2], [2, 1, 3], [1, 2, 4]]))) == 0
    # disjoint triangles: no interior edge
    assert len(interior_hinges(np.array([[0, 1, 2], [3, 4, 5]]))) == 0


def test_lumped_masses_sum_to_density_times_area():
    rho = 0.3
    m = lumped_masses(grid((2.0, 0.5), (9, 5)), rho)
    assert m.sum() == pytest.approx(rho * 2.0 * 0.5, rel=1e-14)  # Σ m = ρ w h
    q = lumped_masses(two_quads(), rho)
    assert q.sum() == pytest.approx(rho * 2.0, rel=1e-14)  # two unit quads
    # barycentric lumping: an interior grid vertex gets six thirds of half-cells = one cell
    mesh = grid((1.0, 1.0), (5, 5))
    a = vertex_areas(mesh)
    assert a[2 * 5 + 2] == pytest.approx((1 / 4) ** 2, rel=1e-14)
    with pytest.raises(ValueError):
        lumped_masses(mesh, 0.0)


def test_lumped_masses_converge_under_refinement():
    """Σ m_i = ρ w h and Σ m_i x_i = ρ ∫x dA are exact at every resolution (a triangle's
    centroid is its vertex mean); the second moment Σ m_i x_i² converges to
    ρ ∫∫ x² dA = ρ w³ h / 3 at second order in the spacing."""
    rho, w, h = 0.2, 1.5, 1.0
    errors, spacings = [], []
    for n in (5, 9, 17, 33):
        mesh = grid((w, h), (n, n))
        m = lumped_masses(mesh, rho)
        x = mesh.rest[:, 0]
        assert m.sum() == pytest.approx(rho * w * h, rel=1e-13)
        assert np.sum(m * x) == pytest.approx(rho * w**2 * h / 2, rel=1e-13)  # ρ ∫ x dA
        errors.append(abs(np.sum(m * x**2) - rho * w**3 * h / 3))
        spacings.append(w / (n - 1))
    slope = np.polyfit(np.log(spacings), np.log(errors), 1)[0]
    assert abs(slope - 2.0) < 0.15  # barycentric lumping is second order for a moment


def test_trimesh_validation():
    rest = np.zeros((3, 3))
    with pytest.raises(ValueError):
        TriMesh(rest, np.array([[0, 1, 3]]))  # index out of range
    with pytest.raises(ValueError):
        TriMesh(np.zeros((3, 2)), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError):
        TriMesh(np.full((3, 3), np.nan), np.array([[0, 1, 2]]))
