"""Loading garment rest meshes from OBJ (read here), USD (via usd-core) or other polygon
formats (via meshio).

The result is a ``LoadedMesh`` of plain read-only numpy arrays that keeps what the artist made:
the vertex order, the faces with their sizes in file order (quads and n-gons), the texture
coordinates per face corner (so UV seams survive), named vertex groups (USD ``GeomSubset``s,
OBJ ``g`` groups), weight maps (USD float primvars), loose edges (OBJ ``l`` lines, the sewing
edges of Blender) and the file's units and up axis. The simulation gets a triangulation of the
faces, in metres with z up.

OBJ files are parsed here rather than by meshio: meshio stores ``vt`` per vertex (it refuses
seams), and drops groups and ``l`` lines.

Loading also checks that the mesh is usable as cloth: at least one face, finite coordinates,
face indices in range, no repeated vertex within a face, no edge shared by more than two
faces, no zero-area triangle, no two faces covering the same triangle and no vertex that
belongs to no face (it would get no mass). Anything else raises ``MeshError``. What it accepts
but should be told (UVs on some faces only, primvars of the wrong length, vertices lying on
one another) is in ``LoadedMesh.notes``, which the shot's warnings repeat.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.io.formats import USD_SUFFIXES


class MeshError(Exception):
    """A mesh file is missing, unreadable, or not a usable cloth mesh.

    ``key``: the mesh entry's key the error is about (``"path"``, or ``"prim"`` for a USD
    prim that is missing or not a mesh)."""

    def __init__(self, message: str, key: str = "path") -> None:
        super().__init__(message)
        self.key = key


def y_up_to_z_up(p: np.ndarray) -> np.ndarray:
    """Rotate Y-up coordinates (..., 3) into Z-up ones: +90° about x, ``(x, y, z) -> (x, -z,
    y)`` (a proper rotation: windings and normals stay right)."""
    p = np.asarray(p, np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


def z_up_to_y_up(p: np.ndarray) -> np.ndarray:
    """The inverse of ``y_up_to_z_up``: ``(x, y, z) -> (x, z, -y)``."""
    p = np.asarray(p, np.float64)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1)


@dataclass(frozen=True)
class LoadedMesh:
    """A garment rest mesh as the artist made it, with the triangulation the solver uses.

    Attributes
    ----------
    vertices : ndarray, shape (n, 3), float64
        Rest positions in m with z up: file coordinates times ``meters_per_unit`` (after the
        USD local-to-world transform), a Y-up file rotated by ``y_up_to_z_up``.
    face_counts : ndarray, shape (F,), int64
        Vertex count of each face, in file order.
    face_indices : ndarray, shape (C,), int64
        The faces' vertex indices, face after face (C = sum of ``face_counts``).
    triangles : ndarray, shape (m, 3), int64
        All faces triangulated, in face order: a triangle as is, a quad ``(a, b, c, d)`` as
        ``(a, b, c), (a, c, d)``, an n-gon as the fan ``(v0, vi, vi+1)``, wherever that fan
        covers the face (every convex face); other faces (concave ones, faces with a straight
        corner at v0) by ear clipping in their plane.
    triangle_corners : ndarray, shape (m, 3), int64
        For each triangle corner, its face corner (index into ``face_indices``).
    quads : ndarray, shape (q, 4), int64
        The faces that were quads in the file (possibly ``(0, 4)``).
    uvs : ndarray, shape (n, 2), float64, or None
        Per-vertex texture coordinates, only when every face corner of a vertex carries the
        same UV (no seams).
    uv_values : ndarray, shape (k, 2), float64, or None
        The texture-coordinate table (OBJ ``vt``, the USD ``st`` values).
    uv_indices : ndarray, shape (C,), int64, or None
        Each face corner's row of ``uv_values``: face-varying UVs, seams included.
    groups : dict of str to ndarray (k,) int64
        Named vertex groups, sorted vertex indices.
    maps : dict of str to ndarray (n,) float64
        Named per-vertex weight maps.
    loose_edges : ndarray, shape (e, 2), int64
        Edges that belong to no face (OBJ ``l`` lines), in file order.
    meters_per_unit : float
        Size of the file unit in m (the scale applied to the file coordinates).
    up_axis : str
        ``"Z"`` or ``"Y"``: the file's up axis.
    to_world : ndarray, shape (4, 4), float64, or None
        The USD prim's local-to-world transform (file units and axes, USD's convention: row
        vectors, ``[p, 1] @ to_world``) that ``vertices`` has been moved by; None where it is
        the identity (and for other files). The caches write the points back in the prim's
        own frame (``pipeline.scene.info.GarmentTopology.transform``).
    left_handed : bool
        A USD mesh authored ``orientation = leftHanded``: its faces are clockwise seen from
        the front. ``face_indices`` stay the file's; ``triangles`` are turned counter-clockwise
        (the front the solver, the colliders' inside and the caches' normals use).
    notes : tuple of str
        What loading noticed and accepted, for the shot's warnings: UVs dropped because some
        faces have none, primvars of the wrong length, vertices lying on one another.
    face_sets : dict of str to FaceSet
        The artist's face sets by name: USD face ``GeomSubset``s (also read as vertex groups
        in ``groups``), OBJ ``usemtl`` materials.
    """

    vertices: np.ndarray
    face_counts: np.ndarray
    face_indices: np.ndarray
    triangles: np.ndarray
    triangle_corners: np.ndarray
    quads: np.ndarray
    uvs: np.ndarray | None = None
    uv_values: np.ndarray | None = None
    uv_indices: np.ndarray | None = None
    groups: dict = field(default_factory=dict)
    maps: dict = field(default_factory=dict)
    loose_edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    meters_per_unit: float = 1.0
    up_axis: str = "Z"
    to_world: np.ndarray | None = None
    left_handed: bool = False
    notes: tuple[str, ...] = ()
    face_sets: dict = field(default_factory=dict)

    def corner_uvs(self) -> np.ndarray | None:
        """UVs per triangle corner (m, 3, 2), seams kept, or None without UVs."""
        if self.uv_values is None:
            return None
        return self.uv_values[self.uv_indices[self.triangle_corners]]


@dataclass(frozen=True)
class FaceSet:
    """Faces the artist grouped: a USD face ``GeomSubset`` (its family, e.g. ``materialBind``,
    and the material it binds: a prim path in the artist's stage) or an OBJ ``usemtl`` run
    (family ``materialBind``, the material's name). ``faces``: sorted face indices in file
    order. The caches give them back (``pipeline.exporters``)."""

    faces: np.ndarray
    family: str = ""
    material: str | None = None


@dataclass
class _Raw:
    """What a reader found, in file units and axes."""

    points: np.ndarray
    counts: np.ndarray
    indices: np.ndarray
    uv_values: np.ndarray | None = None
    uv_indices: np.ndarray | None = None
    groups: dict = field(default_factory=dict)
    maps: dict = field(default_factory=dict)
    loose_edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    meters_per_unit: float | None = None
    up_axis: str | None = None
    to_world: np.ndarray | None = None
    left_handed: bool = False
    notes: list = field(default_factory=list)
    face_sets: dict = field(default_factory=dict)


def load_mesh(path: Path, prim: str | None = None, scale: float | None = None,
              up_axis: str | None = None) -> LoadedMesh:
    """Load and check a garment mesh.

    Parameters
    ----------
    path : Path
        An OBJ (or any other polygon format meshio reads) or USD file (``.usd``, ``.usda``,
        ``.usdc``, ``.usdz``).
    prim : str, optional
        USD only: path of the ``UsdGeom.Mesh`` prim; default the stage's only mesh (a stage
        with several is an error naming them).
    scale : float, optional
        Size of the file unit in m, e.g. 0.01 for a file authored in cm. Default: the USD
        stage's authored ``metersPerUnit`` (a stage without one is taken as metres, as Muslin
        writes them), 1 for other files.
    up_axis : "Y" or "Z", optional
        The file's up axis. Default: the USD stage's authored ``upAxis``, else Z (USD's own
        fallback is Y; Muslin's stages always author it).

    Raises
    ------
    MeshError
        The file is missing or unreadable, holds no mesh, or the mesh fails the checks above.
    """
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"mesh file not found: {path}")
    if not os.access(path, os.R_OK):
        raise MeshError(f"mesh file is not readable: {path}")
    is_usd = path.suffix.lower() in USD_SUFFIXES
    if prim is not None and not is_usd:
        raise MeshError(f"'prim' only applies to USD files, not {path.name}")
    raw = _read_usd(path, prim) if is_usd else _read_meshio(path)
    mpu = float(scale) if scale is not None else (raw.meters_per_unit or 1.0)
    up = up_axis or raw.up_axis or "Z"
    points = raw.points * mpu
    if up == "Y":
        points = y_up_to_z_up(points)
    return _build(path, points, raw, mpu, up)


# --------------------------------------------------------------------------- readers
def _read_meshio(path: Path) -> _Raw:
    """A non-USD file: OBJ by ``_read_obj``, any other polygon format by meshio."""
    if path.suffix.lower() == ".obj":
        return _read_obj(path)
    import meshio

    try:
        mesh = meshio.read(path)
    except Exception as exc:  # meshio raises many types; all mean "cannot read this file"
        raise MeshError(f"cannot read mesh {path}: {exc}") from exc
    points = np.asarray(mesh.points)
    if points.size == 0:
        raise MeshError(f"{path}: no vertices found")
    if points.ndim != 2 or points.shape[1] < 3 or points.dtype == object:
        raise MeshError(f"{path}: vertices must have 3 coordinates")
    blocks = [np.asarray(b.data, dtype=np.int64) for b in mesh.cells
              if b.type in ("triangle", "quad") or b.type.startswith("polygon")]
    blocks = [b for b in blocks if len(b)]
    counts = np.concatenate([np.full(len(b), b.shape[1]) for b in blocks] or [[]])
    indices = np.concatenate([b.ravel() for b in blocks] or [[]])
    return _Raw(points[:, :3].astype(np.float64), counts.astype(np.int64),
                indices.astype(np.int64))


def _obj_index(token: str, count: int) -> int:
    """A 0-based index from an OBJ index token (1-based, or negative: relative to the end)."""
    k = int(token)
    return k - 1 if k > 0 else count + k


def _read_obj(path: Path) -> _Raw:
    """Vertices, faces (file order), per-corner ``vt`` indices, groups and ``l`` edges."""
    v: list[list[float]] = []
    vt: list[list[float]] = []
    counts: list[int] = []
    indices: list[int] = []
    corner_vt: list[int] = []
    all_have_vt = True
    faces_without_vt = 0
    face_groups: dict[str, list[int]] = {}
    current: list[str] = []
    materials: dict[str, list[int]] = {}
    material: str | None = None
    loose: list[tuple[int, int]] = []
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            for line in fh:
                parts = line.split()
                if not parts:
                    continue
                tag = parts[0]
                if tag == "v":
                    v.append([float(c) for c in parts[1:4]])
                    if len(v[-1]) != 3:
                        raise MeshError(f"{path}: vertices must have 3 coordinates")
                elif tag == "vt":
                    vt.append([float(c) for c in parts[1:3]])
                    if len(vt[-1]) != 2:
                        raise MeshError(f"{path}: texture coordinates need at least u and v")
                elif tag == "f":
                    corners = [c.split("/") for c in parts[1:]]
                    counts.append(len(corners))
                    indices += [_obj_index(c[0], len(v)) for c in corners]
                    if all(len(c) > 1 and c[1] for c in corners):
                        corner_vt += [_obj_index(c[1], len(vt)) for c in corners]
                    else:
                        all_have_vt = False
                        faces_without_vt += 1
                    for name in current:
                        face_groups.setdefault(name, []).append(len(counts) - 1)
                    if material is not None:
                        materials.setdefault(material, []).append(len(counts) - 1)
                elif tag == "usemtl":
                    material = " ".join(parts[1:]) or None
                elif tag == "g":
                    current = [name for name in parts[1:] if name != "default"]
                elif tag == "l":
                    chain = [_obj_index(c.split("/")[0], len(v)) for c in parts[1:]]
                    loose += list(zip(chain[:-1], chain[1:]))
    except (OSError, ValueError) as exc:
        raise MeshError(f"cannot read mesh {path}: {exc}") from exc
    if not v:
        raise MeshError(f"{path}: no vertices found")
    counts_a = np.array(counts, np.int64)
    indices_a = np.array(indices, np.int64)
    uv_values = uv_indices = None
    notes = []
    if vt and all_have_vt and counts:
        uv_values = np.array(vt, np.float64)
        uv_indices = np.array(corner_vt, np.int64)
        if uv_indices.min() < 0 or uv_indices.max() >= len(vt):
            raise MeshError(f"{path}: texture coordinate index out of range 1..{len(vt)}")
    elif vt and counts:
        notes.append(f"{path}: {faces_without_vt} of {len(counts)} faces have no texture "
                     "coordinates (f v, not f v/vt): the mesh's UVs are dropped, and its "
                     "caches have none")
    starts = np.concatenate([[0], np.cumsum(counts_a)])
    groups = {}
    for name, faces in face_groups.items():
        members = [indices_a[starts[f]:starts[f + 1]] for f in faces]
        groups[name] = np.unique(np.concatenate(members))
    face_sets = {name: FaceSet(np.array(faces, np.int64), "materialBind", name)
                 for name, faces in materials.items()}
    return _Raw(np.array(v, np.float64), counts_a, indices_a, uv_values, uv_indices, groups,
                {}, np.array(loose, np.int64).reshape(-1, 2), notes=notes,
                face_sets=face_sets)


def _read_usd(path: Path, prim_path: str | None) -> _Raw:
    """A ``UsdGeom.Mesh`` at default time (its first time sample where its points have only
    time samples): points (world space, stage units), faces, ``st``,
    point and face ``GeomSubset``s as vertex groups, float primvars as maps (which selections
    also take as groups: ``pipeline.scene.selectors``), and the stage's authored
    ``metersPerUnit`` and ``upAxis``."""
    from pxr import Usd, UsdGeom, UsdShade, UsdSkel

    try:
        stage = Usd.Stage.Open(str(path))
    except Exception as exc:  # pxr raises Tf.ErrorException; it means "cannot read this file"
        raise MeshError(f"cannot open USD stage {path}: {exc}") from exc
    if stage is None:
        raise MeshError(f"cannot open USD stage {path}")
    if prim_path is not None:
        prim = stage.GetPrimAtPath(prim_path)
        if not prim.IsValid():
            raise MeshError(f"{path}: no prim at {prim_path}", key="prim")
        if not prim.IsA(UsdGeom.Mesh):
            raise MeshError(f"{path}: prim {prim_path} is a {prim.GetTypeName()}, not a Mesh",
                            key="prim")
    else:
        prim = only_mesh(stage, path)
    mesh = UsdGeom.Mesh(prim)
    time = Usd.TimeCode.Default()
    samples = mesh.GetPointsAttr().GetTimeSamples()
    keyed = transform_samples(prim)
    if mesh.GetPointsAttr().Get(time) is None and samples:
        time = Usd.TimeCode(samples[0])   # animated points without a default: the first sample
    elif keyed:
        # a keyed transform (an animated object from Blender: its ops have samples, no
        # default value, so at the default time it would be the identity): its first pose
        time = Usd.TimeCode(keyed[0])
    points = mesh.GetPointsAttr().Get(time)
    counts = mesh.GetFaceVertexCountsAttr().Get(time)
    indices = mesh.GetFaceVertexIndicesAttr().Get(time)
    if points is None or counts is None or indices is None:
        raise MeshError(f"{path}: mesh {prim.GetPath()} lacks points or face topology")
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    if counts.sum() != len(indices) or np.any(counts < 3):
        raise MeshError(f"{path}: faceVertexCounts do not match faceVertexIndices")
    # USD matrices act on row vectors: p_world = [p, 1] @ M.
    m = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time), dtype=np.float64)
    if not np.allclose(m[:, 3], [0.0, 0.0, 0.0, 1.0]) or abs(np.linalg.det(m[:3, :3])) < 1e-12:
        raise MeshError(f"{path}: mesh {prim.GetPath()}'s transform is projective or "
                        "singular; only invertible affine transforms are supported")
    points = points @ m[:3, :3] + m[3, :3]
    raw = _Raw(points, counts, indices)
    if prim.HasAPI(UsdSkel.BindingAPI) or prim.GetRelationship("skel:skeleton") \
            or prim.GetAttribute("skel:blendShapes"):
        raw.notes.append(f"{path}: mesh {prim.GetPath()} is deformed by UsdSkel (skinning or "
                         "blend shapes), which is not evaluated: it is read at its rest "
                         "points and does not move; bake the deformation into time-sampled "
                         "points (Blender: export with shape keys and armatures off)")
    if not np.allclose(m, np.eye(4), rtol=0.0, atol=1e-12):
        raw.to_world = m
    raw.left_handed = mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
    raw.uv_values, raw.uv_indices = _usd_uvs(mesh, time, len(points), indices)
    st = UsdGeom.PrimvarsAPI(prim).GetPrimvar("st")
    if raw.uv_values is None and st and st.HasValue():
        raw.notes.append(f"{path}: primvar st has {len(st.Get(time) or [])} values"
                         f"{' (indexed)' if st.IsIndexed() else ''} for {st.GetInterpolation()} "
                         "interpolation, which does not fit the mesh: the UVs are dropped")
    starts = np.concatenate([[0], np.cumsum(counts)])
    # a Muslin cache keeps each group's own name beside its USD identifier; those come last,
    # so that an artist's group named like the cache's own pin subset ("pinned") wins
    subsets = sorted(UsdGeom.Subset.GetAllGeomSubsets(mesh),
                     key=lambda s: s.GetPrim().GetCustomDataByKey("muslin:group") is not None)
    for subset in subsets:
        elements = np.asarray(subset.GetIndicesAttr().Get(time) or [], np.int64)
        kind = subset.GetElementTypeAttr().Get()
        sub = subset.GetPrim()
        if kind == UsdGeom.Tokens.face:
            if elements.size and (elements.min() < 0 or elements.max() >= len(counts)):
                raise MeshError(f"{path}: GeomSubset {sub.GetName()} names a face out of range")
            targets = UsdShade.MaterialBindingAPI(sub).GetDirectBindingRel().GetTargets()
            own = sub.GetCustomDataByKey("muslin:faceSet")
            raw.face_sets[str(own or sub.GetName())] = FaceSet(
                np.unique(elements), str(subset.GetFamilyNameAttr().Get() or ""),
                str(targets[0]) if targets else sub.GetCustomDataByKey("muslin:material"))
            if own is not None:   # a Muslin cache: its groups are its point subsets
                continue
            elements = np.concatenate([indices[starts[f]:starts[f + 1]] for f in elements]
                                      or [np.zeros(0, np.int64)])
        name = sub.GetCustomDataByKey("muslin:group") or sub.GetName()
        raw.groups[str(name)] = np.unique(elements)
    _mesh_binding(raw, prim, len(counts))
    for primvar in UsdGeom.PrimvarsAPI(prim).GetPrimvars():
        type_name = str(primvar.GetTypeName())
        interp = primvar.GetInterpolation()
        if (type_name in ("float[]", "double[]")
                and interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying)):
            values = primvar.ComputeFlattened(time)
            if values is not None and len(values) != len(points):
                raw.notes.append(f"{path}: primvar {primvar.GetPrimvarName()} has {len(values)} "
                                 f"values for {len(points)} points: not read as a weight map")
            elif values is not None:
                name = primvar.GetAttr().GetCustomDataByKey("muslin:map")
                raw.maps[str(name or primvar.GetPrimvarName())] = np.asarray(values, np.float64)
    if UsdGeom.StageHasAuthoredMetersPerUnit(stage):
        raw.meters_per_unit = float(UsdGeom.GetStageMetersPerUnit(stage))
    if stage.HasAuthoredMetadata(UsdGeom.Tokens.upAxis):
        raw.up_axis = "Y" if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y else "Z"
    return raw


def only_mesh(stage, path: Path):
    """The stage's one ``UsdGeom.Mesh`` prim; a MeshError (key ``prim``) where it has none or
    several (a whole scene: the first in traversal order may be the body, simulated as cloth),
    listing them."""
    from pxr import UsdGeom

    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    if not meshes:
        raise MeshError(f"{path}: the stage contains no UsdGeom.Mesh prim")
    if len(meshes) > 1:
        listed = ", ".join(str(p.GetPath()) for p in meshes[:6])
        more = f" and {len(meshes) - 6} more" if len(meshes) > 6 else ""
        raise MeshError(f"{path}: the stage has {len(meshes)} meshes ({listed}{more}): give "
                        "the prim to use", key="prim")
    return meshes[0]


def transform_samples(prim) -> list[float]:
    """The sorted time samples of the transforms of ``prim`` and its ancestors (empty where
    none is animated)."""
    from pxr import UsdGeom

    times: set[float] = set()
    while prim and prim.IsValid() and not prim.IsPseudoRoot():
        if prim.IsA(UsdGeom.Xformable):
            times.update(UsdGeom.Xformable(prim).GetTimeSamples())
        prim = prim.GetParent()
    return sorted(times)


def _mesh_binding(raw: _Raw, prim, n_faces: int) -> None:
    """A material bound to the mesh prim itself (as Blender binds a one-material mesh) as a
    ``materialBind`` face set of the faces no subset of that family covers (bound or not:
    the family stays non-overlapping), named
    after the material prim, so that the cache binds them to it as the artist did (the
    binding was dropped)."""
    from pxr import Sdf, UsdShade

    targets = UsdShade.MaterialBindingAPI(prim).GetDirectBindingRel().GetTargets()
    if not targets:
        return
    covered = [fs.faces for fs in raw.face_sets.values() if fs.family == "materialBind"]
    rest = np.setdiff1d(np.arange(n_faces), np.concatenate(covered) if covered else [])
    if not len(rest):
        return
    name = Sdf.Path(str(targets[0])).name or "material"
    while name in raw.face_sets:
        name += "_mesh"
    raw.face_sets[name] = FaceSet(rest.astype(np.int64), "materialBind", str(targets[0]))


def _usd_uvs(mesh, time, n_points: int, indices: np.ndarray):
    """(values (k, 2), per-corner index (C,)) from the ``st`` primvar, or (None, None)."""
    from pxr import UsdGeom

    primvar = UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar("st")
    if not primvar or not primvar.HasValue():
        return None, None
    values = primvar.Get(time)
    if values is None:
        return None, None
    values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)[:, :2]
    own = primvar.GetIndices(time) if primvar.IsIndexed() else None
    elements = np.asarray(own, np.int64) if own is not None else np.arange(len(values))
    interp = primvar.GetInterpolation()
    if interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(elements) == n_points:
        return values, elements[indices]
    if interp == UsdGeom.Tokens.faceVarying and len(elements) == len(indices):
        return values, elements
    return None, None


# --------------------------------------------------------------------------- checks
def _build(path: Path, vertices: np.ndarray, raw: _Raw, mpu: float, up: str) -> LoadedMesh:
    n = len(vertices)
    counts, flat = raw.counts, raw.indices
    if n == 0 or not len(counts):
        raise MeshError(f"{path}: no faces found")
    if np.any(counts < 3):
        raise MeshError(f"{path}: a face has fewer than 3 vertices")
    if not np.all(np.isfinite(vertices)):
        raise MeshError(f"{path}: vertex coordinates contain NaN or inf")
    if flat.min() < 0 or flat.max() >= n:
        first = 1 if path.suffix.lower() == ".obj" else 0     # as the file counts them
        raise MeshError(f"{path}: face vertex index out of range {first}..{n - 1 + first}")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    face_of = np.repeat(np.arange(len(counts)), counts)
    # each corner's successor in its face, for the polygon edges
    nxt = np.arange(len(flat)) + 1
    last = starts + counts - 1
    nxt[last] = starts
    pair = np.stack([flat, flat[nxt]], axis=1)
    if np.any(pair[:, 0] == pair[:, 1]) or _repeats_in_face(flat, face_of):
        raise MeshError(f"{path}: a face repeats a vertex (degenerate face)")
    # Manifoldness on the polygon edges (the diagonals of the triangulation are interior).
    edges = np.sort(pair, axis=1)
    _, edge_count = np.unique(edges, axis=0, return_counts=True)
    if np.any(edge_count > 2):
        raise MeshError(
            f"{path}: non-manifold mesh, {int(np.sum(edge_count > 2))} edge(s) shared by more "
            "than two faces"
        )
    used = np.zeros(n, dtype=bool)
    used[flat] = True
    if not used.all():
        raise MeshError(f"{path}: {int(n - used.sum())} vertex/vertices belong to no face")
    loose = raw.loose_edges
    if loose.size and (loose.min() < 0 or loose.max() >= n):
        raise MeshError(f"{path}: loose edge vertex index out of range 0..{n - 1}")

    extent = float(np.ptp(vertices, axis=0).max())
    corners = _triangulate(vertices, counts, flat, starts, face_of, nxt, 1e-12 * extent**2)
    tris = flat[corners]
    e1 = vertices[tris[:, 1]] - vertices[tris[:, 0]]
    e2 = vertices[tris[:, 2]] - vertices[tris[:, 0]]
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    if np.any(area <= 1e-12 * extent**2):
        raise MeshError(f"{path}: {int(np.sum(area <= 1e-12 * extent**2))} zero-area triangle(s)")
    sorted_tris = np.sort(tris, axis=1)
    _, first, times = np.unique(sorted_tris, axis=0, return_index=True, return_counts=True)
    if np.any(times > 1):
        t = int(first[np.argmax(times > 1)])
        twice = np.flatnonzero((sorted_tris == sorted_tris[t]).all(axis=1))
        faces = sorted({int(face_of[corners[k, 0]]) for k in twice})
        raise MeshError(f"{path}: faces {', '.join(map(str, faces))} overlap (they cover the "
                        f"triangle of vertices {', '.join(map(str, sorted(tris[t])))} twice)")
    if raw.left_handed:
        corners = corners[:, [0, 2, 1]]     # counter-clockwise seen from the front
        tris = flat[corners]
    notes = list(raw.notes)
    close = _coincident(vertices, 1e-9 * extent)
    if close:
        notes.append(f"{path}: {close} vertices lie on another vertex without sharing an edge "
                     "with it (a mesh split at its UV seams or panels?): the cloth is open "
                     "there; weld them in the file, or sew them (garments' seams)")

    quad_sel = starts[counts == 4][:, None] + np.arange(4)
    quads = flat[quad_sel].reshape(-1, 4)
    uvs = None
    if raw.uv_values is not None:
        uvs = _vertex_uvs(n, flat, raw.uv_values[raw.uv_indices])
    for group, members in raw.groups.items():
        if members.size and (members.min() < 0 or members.max() >= n):
            raise MeshError(f"{path}: vertex group {group} names a vertex out of range")
    for name, fs in raw.face_sets.items():
        if fs.faces.size and (fs.faces.min() < 0 or fs.faces.max() >= len(counts)):
            raise MeshError(f"{path}: face set {name} names a face out of range")
        fs.faces.flags.writeable = False
    arrays = [vertices, counts, flat, tris, corners, quads, loose, *raw.groups.values(),
              *raw.maps.values()]
    arrays += [a for a in (uvs, raw.uv_values, raw.uv_indices) if a is not None]
    for a in arrays:
        a.flags.writeable = False
    return LoadedMesh(vertices=vertices, face_counts=counts, face_indices=flat, triangles=tris,
                      triangle_corners=corners, quads=quads, uvs=uvs,
                      uv_values=raw.uv_values, uv_indices=raw.uv_indices,
                      groups=dict(raw.groups), maps=dict(raw.maps), loose_edges=loose,
                      meters_per_unit=mpu, up_axis=up, to_world=raw.to_world,
                      left_handed=raw.left_handed, notes=tuple(notes),
                      face_sets=dict(raw.face_sets))


def _triangulate(vertices: np.ndarray, counts: np.ndarray, flat: np.ndarray,
                 starts: np.ndarray, face_of: np.ndarray, nxt: np.ndarray,
                 tiny: float) -> np.ndarray:
    """Triangle corners (m, 3), indices into ``flat``, face after face: each face's fan
    ``(s, s + i, s + i + 1)`` where every fan triangle faces the way the polygon does by more
    than ``tiny`` (m², as the zero-area check), which every convex face passes; other faces
    (concave ones whose first corner does not see the whole face, and faces with a straight
    corner where the fan starts) by ear clipping in the plane of their Newell normal; a face
    that leaves no ear there (it crosses itself in that plane: a twisted quad) keeps its fan.
    ``face_of``, ``nxt``: each corner's face, and its successor corner in that face."""
    k = counts - 2
    tri_face = np.repeat(np.arange(len(counts)), k)
    i = np.arange(k.sum()) - np.repeat(np.cumsum(k) - k, k) + 1
    s = starts[tri_face]
    corners = np.stack([s, s + i, s + i + 1], axis=1)
    p = vertices[flat]
    # each face's Newell normal: the sum of its edges' (v_i x v_i+1), twice its vector area
    normal = np.zeros((len(counts), 3))
    np.add.at(normal, face_of, np.cross(p, p[nxt]))
    t = p[corners]
    signed = 0.5 * np.einsum("ij,ij->i", np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]),
                             normal[tri_face]) / np.maximum(
        np.linalg.norm(normal[tri_face], axis=1), 1e-300)
    bad = np.zeros(len(counts), bool)
    bad[tri_face[signed <= tiny]] = True
    bad &= counts > 3      # a triangle is its own triangulation (the area check sees it)
    if not bad.any():
        return corners
    pieces = np.split(corners, np.cumsum(k)[:-1])      # each face's fan
    for f in np.flatnonzero(bad):
        ears = _ear_clip(p[starts[f]:starts[f] + counts[f]], normal[f], tiny)
        # no ears: the face crosses itself in its plane (a twisted, far from planar quad):
        # its fan, as a scanned body's folded quads always had
        if ears is not None:
            pieces[f] = ears + starts[f]
    return np.concatenate(pieces).astype(np.int64)


def _ear_clip(p: np.ndarray, normal: np.ndarray, tiny: float) -> np.ndarray | None:
    """Ear clipping of the polygon ``p`` (k, 3) projected on the plane of ``normal``: (k - 2,
    3) corner indices of triangles that all face along ``normal`` by more than ``tiny``, or
    None where no ear is left (a polygon that crosses itself, or one without area)."""
    length = np.linalg.norm(normal)
    if length <= 0.0:
        return None
    n = normal / length
    u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    q = np.stack([p @ u, p @ np.cross(n, u)], axis=1)   # counter-clockwise about n

    def area(a, b, c):
        return 0.5 * ((q[b, 0] - q[a, 0]) * (q[c, 1] - q[a, 1])
                      - (q[b, 1] - q[a, 1]) * (q[c, 0] - q[a, 0]))

    left = list(range(len(p)))
    out = []
    while len(left) > 3:
        for t in range(len(left)):
            a, b, c = left[t - 1], left[t], left[(t + 1) % len(left)]
            if area(a, b, c) <= tiny:
                continue          # a reflex or straight corner: not an ear
            # no other corner inside the ear or on its sides (one on the new diagonal would
            # be left on an edge of the rest)
            if any(area(a, b, j) >= -tiny and area(b, c, j) >= -tiny and area(c, a, j) >= -tiny
                   and not np.array_equal(q[j], q[a]) and not np.array_equal(q[j], q[c])
                   for j in left if j not in (a, b, c)):
                continue
            out.append((a, b, c))
            del left[t]
            break
        else:
            return None
    if area(*left) <= tiny:
        return None
    out.append(tuple(left))
    return np.array(out, np.int64)


def _coincident(vertices: np.ndarray, tol: float) -> int:
    """How many vertices lie within ``tol`` (m) of another one."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(vertices).query_pairs(tol, output_type="ndarray")
    return len(np.unique(pairs)) if len(pairs) else 0


def _repeats_in_face(flat: np.ndarray, face_of: np.ndarray) -> bool:
    """Whether some face names one vertex twice."""
    key = np.stack([face_of, flat], axis=1)
    return len(np.unique(key, axis=0)) != len(key)


def _vertex_uvs(n: int, idx: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
    """Per-vertex UVs if every corner of each vertex has the same UV, else None (seams)."""
    out = np.full((n, 2), np.nan)
    out[idx] = uv
    if not np.allclose(out[idx], uv, rtol=0.0, atol=1e-9):
        return None
    return out


__all__ = ["LoadedMesh", "MeshError", "load_mesh", "y_up_to_z_up", "z_up_to_y_up"]
