"""Triangle meshes, procedural grids, spring topology and lumped masses.

Everything here is computed once per shot from the rest shape; nothing depends on time.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_PLANES = {"xy": (0, 1, 2), "xz": (0, 2, 1), "yz": (1, 2, 0)}


@dataclass(frozen=True)
class TriMesh:
    """A cloth mesh in its rest state.

    Attributes
    ----------
    rest : (n, 3) float64
        Rest positions, m.
    triangles : (m, 3) int64
        Triangles, counter-clockwise seen from the normal side.
    quads : (q, 4) int64
        The quads the mesh came with (grid cells, or quads of an OBJ), possibly empty. Their
        diagonals become shear springs.
    uvs : (n, 2) float64 or None
        Texture coordinates, where the mesh has them.
    grid_shape : (nx, ny) or None
        Set for procedural grids, whose vertex ``j * nx + i`` sits at column i, row j.
    corner_uvs : (m, 3, 2) float64 or None
        Texture coordinates per triangle corner, where UV seams give a vertex several.
    """

    rest: np.ndarray
    triangles: np.ndarray
    quads: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.int64))
    uvs: np.ndarray | None = None
    grid_shape: tuple[int, int] | None = None
    corner_uvs: np.ndarray | None = None

    def __post_init__(self):
        rest = np.ascontiguousarray(self.rest, dtype=np.float64)
        tris = np.ascontiguousarray(self.triangles, dtype=np.int64)
        quads = np.ascontiguousarray(self.quads, dtype=np.int64).reshape(-1, 4)
        if rest.ndim != 2 or rest.shape[1] != 3:
            raise ValueError(f"rest positions must have shape (n, 3), got {rest.shape}")
        if tris.ndim != 2 or tris.shape[1] != 3 or len(tris) == 0:
            raise ValueError(f"triangles must have shape (m, 3) with m > 0, got {tris.shape}")
        n = len(rest)
        for name, idx in (("triangles", tris), ("quads", quads)):
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise ValueError(f"{name} index a vertex outside 0..{n - 1}")
        if not np.all(np.isfinite(rest)):
            raise ValueError("rest positions contain NaN or infinite values")
        object.__setattr__(self, "rest", rest)
        object.__setattr__(self, "triangles", tris)
        object.__setattr__(self, "quads", quads)
        if self.uvs is not None:
            object.__setattr__(self, "uvs", np.ascontiguousarray(self.uvs, dtype=np.float64))
        if self.corner_uvs is not None:
            cuv = np.ascontiguousarray(self.corner_uvs, dtype=np.float64)
            if cuv.shape != (len(tris), 3, 2):
                raise ValueError(f"corner_uvs must have shape ({len(tris)}, 3, 2), got "
                                 f"{cuv.shape}")
            object.__setattr__(self, "corner_uvs", cuv)

    @property
    def n_vertices(self) -> int:
        return len(self.rest)

    def triangle_areas(self, x: np.ndarray | None = None) -> np.ndarray:
        """Areas (m,) in m² of the triangles at positions ``x`` (default: rest)."""
        x = self.rest if x is None else x
        a, b, c = (x[self.triangles[:, k]] for k in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def grid(size=(1.0, 1.0), resolution=(33, 33), origin=(0.0, 0.0, 0.0), plane="xy") -> TriMesh:
    """A rectangular sheet of ``nx × ny`` vertices, each cell split into two triangles.

    Parameters
    ----------
    size : (w, h) in m, along the plane's first and second axis.
    resolution : (nx, ny) vertices per side, each >= 2.
    origin : (3,) position in m of the minimum corner (vertex 0).
    plane : "xy", "xz" or "yz"; the first axis is the grid's "x" (column), the second its "y".

    Vertex ``k = j * nx + i`` (column ``i``, row ``j``: ``grid_coordinates``) rests at
    ``origin + i / (nx - 1) * w * e1 + j / (ny - 1) * h * e2``, with ``e1``, ``e2`` the unit
    vectors of the plane's two axes. This is the one layout of grid garments: the simulation's
    rest shape and the selection of grid pins both come from here.
    """
    nx, ny = (int(r) for r in resolution)
    w, h = (float(s) for s in size)
    if nx < 2 or ny < 2:
        raise ValueError(f"grid resolution must be at least 2 x 2, got {nx} x {ny}")
    if not (w > 0 and h > 0):
        raise ValueError(f"grid size must be positive, got {w} x {h}")
    if plane not in _PLANES:
        raise ValueError(f"plane must be one of {sorted(_PLANES)}, got {plane!r}")
    col, row = grid_coordinates(nx, ny)
    u = np.linspace(0.0, 1.0, nx)[col]
    v = np.linspace(0.0, 1.0, ny)[row]
    rest = np.zeros((nx * ny, 3))
    a0, a1, _ = _PLANES[plane]
    rest[:, a0] = u * w
    rest[:, a1] = v * h
    rest += np.asarray(origin, dtype=np.float64)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1))
    v00 = (j * nx + i).ravel()
    v10, v01, v11 = v00 + 1, v00 + nx, v00 + nx + 1
    quads = np.stack([v00, v10, v11, v01], axis=1)
    tris = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    uvs = np.stack([u, v], axis=1)
    return TriMesh(rest, tris, quads, uvs, grid_shape=(nx, ny))


def grid_coordinates(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Column ``i`` and row ``j`` of every vertex of an ``nx × ny`` grid (see ``grid``).

    Returns
    -------
    i, j : (nx * ny,) int64 each
        Vertex ``k = j * nx + i`` sits at column ``i`` (the grid's first axis, "x") and row
        ``j`` (its second axis, "y").
    """
    k = np.arange(nx * ny, dtype=np.int64)
    return k % nx, k // nx


def _unique_edges(pairs: np.ndarray) -> np.ndarray:
    e = np.sort(pairs, axis=1)
    return np.unique(e, axis=0)


def grid_springs(nx: int, ny: int) -> dict[str, np.ndarray]:
    """Spring sets of a grid, as the cloth literature defines them.

    structural: neighbours along rows and columns; shear: both diagonals of every cell;
    bend: neighbours two apart along rows and columns. Each is an (k, 2) int64 array.
    """
    idx = np.arange(nx * ny).reshape(ny, nx)
    structural = np.concatenate([
        np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1),
        np.stack([idx[:-1, :].ravel(), idx[1:, :].ravel()], 1),
    ])
    shear = np.concatenate([
        np.stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel()], 1),
        np.stack([idx[:-1, 1:].ravel(), idx[1:, :-1].ravel()], 1),
    ])
    bend = np.concatenate([
        np.stack([idx[:, :-2].ravel(), idx[:, 2:].ravel()], 1),
        np.stack([idx[:-2, :].ravel(), idx[2:, :].ravel()], 1),
    ])
    return {"structural": structural, "shear": shear, "bend": bend.reshape(-1, 2)}


def interior_hinges(triangles: np.ndarray) -> np.ndarray:
    """Interior edges with their two opposite vertices: (h, 4) rows ``(e0, e1, o0, o1)``.

    Edges shared by more than two triangles (non-manifold) are skipped.
    """
    tris = np.asarray(triangles, dtype=np.int64)
    local = np.array([[0, 1, 2], [1, 2, 0], [2, 0, 1]])
    e = tris[:, local[:, :2]].reshape(-1, 2)          # (3m, 2) directed edges
    opp = tris[:, local[:, 2]].reshape(-1)            # vertex opposite each edge
    key = np.sort(e, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, opp = key[order], opp[order]
    _, start, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    two = start[counts == 2]
    return np.stack([key[two, 0], key[two, 1], opp[two], opp[two + 1]], axis=1)


def mesh_springs(mesh: TriMesh) -> dict[str, np.ndarray]:
    """Spring sets of a general mesh.

    structural: the triangle edges (without the diagonals that split its quads);
    shear: both diagonals of each quad; bend: the opposite vertices of each interior edge's
    triangle pair.
    """
    if mesh.grid_shape is not None:
        return grid_springs(*mesh.grid_shape)
    t = mesh.triangles
    edges = _unique_edges(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]))
    q = mesh.quads
    if len(q):
        shear = _unique_edges(np.concatenate([q[:, [0, 2]], q[:, [1, 3]]]))
        # drop the quad diagonals from the structural set: they are shear springs
        edges = edges[~_rows_in(edges, shear)]
    else:
        shear = np.zeros((0, 2), np.int64)
    hinges = interior_hinges(t)
    bend = _unique_edges(hinges[:, 2:]) if len(hinges) else np.zeros((0, 2), np.int64)
    bend = bend[bend[:, 0] != bend[:, 1]]
    if len(bend) and len(shear):
        # the hinge across a quad's own diagonal pairs the other diagonal: already shear
        bend = bend[~_rows_in(bend, shear)]
    return {"structural": edges, "shear": shear, "bend": bend}


def _rows_in(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Boolean mask of the rows of ``a`` (k, 2) that occur in ``b``."""
    n = int(max(a.max(initial=0), b.max(initial=0))) + 1
    return np.isin(a[:, 0] * n + a[:, 1], b[:, 0] * n + b[:, 1])


def vertex_areas(mesh: TriMesh) -> np.ndarray:
    """Lumped (barycentric) vertex areas (n,) in m²: a third of each adjacent triangle."""
    area = mesh.triangle_areas()
    return np.bincount(mesh.triangles.ravel(), np.repeat(area / 3.0, 3), minlength=mesh.n_vertices)


def lumped_masses(mesh: TriMesh, density: float) -> np.ndarray:
    """Vertex masses (n,) in kg from an area density (kg/m²).

    Mass follows area, so the total is the same at every resolution and results converge as
    the mesh is refined.
    """
    if not density > 0:
        raise ValueError(f"area density must be positive, got {density}")
    m = density * vertex_areas(mesh)
    if np.any(m <= 0):
        raise ValueError("some vertices belong to no triangle of positive area and get no mass")
    return m


def boundary_chain(triangles: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """The vertices (k,) of a set ordered along the mesh boundary edges joining them.

    The set must be a path (or a closed loop, started at its smallest index) of boundary
    edges (edges of one triangle): the sewing edge of a panel.

    Raises
    ------
    ValueError
        The set is not such a chain.
    """
    vertices = np.unique(np.asarray(vertices, np.int64))
    if len(vertices) < 2:
        return vertices
    t = np.asarray(triangles, np.int64)
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    edges, count = np.unique(e, axis=0, return_counts=True)
    b = edges[(count == 1) & np.isin(edges, vertices).all(axis=1)]
    neighbours: dict[int, list[int]] = {int(v): [] for v in vertices}
    for i, j in b:
        neighbours[int(i)].append(int(j))
        neighbours[int(j)].append(int(i))
    degree = np.array([len(neighbours[int(v)]) for v in vertices])
    ends = vertices[degree == 1]
    if np.any(degree == 0) or np.any(degree > 2) or len(ends) not in (0, 2):
        raise ValueError(f"the vertex group of {len(vertices)} vertices is not one chain of "
                         "boundary edges (a panel edge)")
    order = [int(ends[0]) if len(ends) else int(vertices[0])]
    prev = -1
    while len(order) < len(vertices):
        nxt = [w for w in neighbours[order[-1]] if w != prev]
        if not nxt or nxt[0] in order[:-1]:
            raise ValueError(f"the vertex group of {len(vertices)} vertices is not one chain "
                             "of boundary edges (a panel edge)")
        prev = order[-1]
        order.append(nxt[0])
    return np.array(order, np.int64)


def seam_hinges(triangles: np.ndarray, pairs: np.ndarray, rest: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """The hinges a seam adds: interior edges of the mesh with each stitched pair welded
    into one vertex that are not interior edges of the unwelded mesh.

    Parameters
    ----------
    triangles : (m, 3) the mesh's triangles.
    pairs : (k, 2) stitched vertex pairs; the second of each is welded onto the first.
    rest : (n, 3) rest positions, m.

    Returns
    -------
    hinges : (h, 4) rows ``(e0, e1, o0, o1)`` as ``interior_hinges``, the edge on the lowest
        vertex of each welded set, the wings each triangle's own vertex.
    wing_area : (h,) m², the sum of the two wings' rest areas (their triangles do not meet
        at rest while the seam is open).
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    t = np.asarray(triangles, np.int64)
    n = len(rest)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    # chains and cycles of stitches (panel corners) weld onto one vertex: the first (lowest
    # index) of their connected component
    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    first = np.full(label.max() + 1, n)
    np.minimum.at(first, label, np.arange(n))
    rep = first[label]
    welded = rep[t]
    local = np.array([[0, 1, 2], [1, 2, 0], [2, 0, 1]])
    e = welded[:, local[:, :2]].reshape(-1, 2)
    opp = t[:, local[:, 2]].reshape(-1)
    tri = np.repeat(np.arange(len(t)), 3)
    key = np.sort(e, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, opp, tri = key[order], opp[order], tri[order]
    _, start, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    two = start[counts == 2]
    t0, t1 = tri[two], tri[two + 1]
    shared = (t[t0][:, :, None] == t[t1][:, None, :]).sum(axis=(1, 2))
    # the two triangles meet only once welded, and traverse their common edge in opposite
    # directions (consistently wound across the seam: a flat rest angle means flat)
    new = (shared < 2) & ~_same_direction(welded[t0], welded[t1], key[two])
    two, t0, t1 = two[new], t0[new], t1[new]
    hinges = np.stack([key[two, 0], key[two, 1], opp[two], opp[two + 1]], axis=1)
    x = rest[t]
    area = 0.5 * np.linalg.norm(np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), axis=1)
    return hinges, area[t0] + area[t1]


def _same_direction(a: np.ndarray, b: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """Whether triangles a and b (h, 3) both traverse edge (h, 2) from edge[:, 0] to
    edge[:, 1] (or both the other way)."""
    def forward(t):
        pos0 = np.argmax(t == edge[:, :1], axis=1)
        return t[np.arange(len(t)), (pos0 + 1) % 3] == edge[:, 1]
    return forward(a) == forward(b)


def tee_shirt(spacing: float = 0.026, width: float = 0.5, height: float = 0.7,
              sleeve: float = 0.22, sleeve_height: float = 0.2, neck: float = 0.2,
              depth: float = 0.2, top: float = 1.6) -> tuple[TriMesh, np.ndarray]:
    """A procedural T-shirt: a front and a back T-shaped panel of square cells (side
    ``spacing`` m) sewn along the shoulders, the sleeves' undersides and the sides, open at
    the neck, the hem and the cuffs, and puffed apart between the seams to about ``depth`` m.

    The shirt faces +y, centred on x = 0, its shoulders at height ``top`` (z, m). Returns the
    mesh (quads and their triangles; outward normals) and the indices of the shoulder-seam
    vertices over the torso (where a hanger holds it). Lengths are rounded to whole cells.
    """
    def cells_of(length):
        return spacing * max(int(round(length / spacing)), 1)

    half, sleeve, neck = cells_of(0.5 * width), cells_of(sleeve), 2 * cells_of(0.5 * neck)
    height, sleeve_height = cells_of(height), cells_of(sleeve_height)
    reach = half + sleeve
    nu = int(round(2 * reach / spacing))
    nw = int(round(height / spacing))
    u = -reach + spacing * np.arange(nu + 1)
    w = spacing * np.arange(nw + 1)
    uc, wc = 0.5 * (u[:-1] + u[1:]), 0.5 * (w[:-1] + w[1:])
    UC, WC = np.meshgrid(uc, wc, indexing="ij")
    cells = (np.abs(UC) < half) | (WC > height - sleeve_height)
    used = np.zeros((nu + 1, nw + 1), bool)
    for di in (0, 1):
        for dj in (0, 1):
            used[di:nu + di, dj:nw + dj] |= cells
    U, W = np.meshgrid(u, w, indexing="ij")
    tol = 1e-9
    on_side = (np.abs(np.abs(U) - half) < tol) & (W <= height - sleeve_height + tol)
    under = (np.abs(W - (height - sleeve_height)) < tol) & (np.abs(U) >= half - tol)
    shoulder = (np.abs(W - height) < tol) & (np.abs(U) >= 0.5 * neck - tol)
    seam = used & (on_side | under | shoulder)
    # a bulge that grows with the distance from the seams
    su, sw = U[seam], W[seam]
    dist = np.sqrt(np.min((U[..., None] - su) ** 2 + (W[..., None] - sw) ** 2, axis=-1))
    bulge = 0.5 * depth * np.sqrt(np.clip(dist / (0.6 * half), 0.0, 1.0))
    front = -np.ones((nu + 1, nw + 1), np.int64)
    back = -np.ones((nu + 1, nw + 1), np.int64)
    pts = []
    for i in range(nu + 1):
        for j in range(nw + 1):
            if not used[i, j]:
                continue
            front[i, j] = len(pts)
            pts.append((U[i, j], bulge[i, j], top - height + W[i, j]))
            if seam[i, j]:
                back[i, j] = front[i, j]
            else:
                back[i, j] = len(pts)
                pts.append((U[i, j], -bulge[i, j], top - height + W[i, j]))
    quads = []
    for i in range(nu):
        for j in range(nw):
            if cells[i, j]:
                f = front[[i, i, i + 1, i + 1], [j, j + 1, j + 1, j]]
                b = back[[i, i + 1, i + 1, i], [j, j, j + 1, j + 1]]
                quads += [f, b]
    quads = np.array(quads, np.int64)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    hanger = np.unique(front[shoulder & used & (np.abs(U) <= half + tol)])
    return TriMesh(np.array(pts), tris, quads), hanger
