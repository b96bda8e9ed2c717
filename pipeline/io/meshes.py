"""Loading garment rest meshes from OBJ (via meshio) or USD (via usd-core).

The result is a ``LoadedMesh`` of plain read-only numpy arrays. Loading also checks that the
mesh is usable as cloth: at least one face, finite coordinates, face indices in range, no
repeated vertex within a face, no edge shared by more than two faces, no zero-area triangle and
no vertex that belongs to no face (it would get no mass). Anything else raises ``MeshError``.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.io.formats import USD_SUFFIXES


class MeshError(Exception):
    """A mesh file is missing, unreadable, or not a usable cloth mesh."""


@dataclass(frozen=True)
class LoadedMesh:
    """A garment rest mesh.

    Attributes
    ----------
    vertices : ndarray, shape (n, 3), float64
        Rest positions in m (world space for USD; ``scale`` applied).
    triangles : ndarray, shape (m, 3), int64
        All faces triangulated, in face order: a triangle as is, a quad ``(a, b, c, d)`` as
        ``(a, b, c), (a, c, d)``, an n-gon as the fan ``(v0, vi, vi+1)``.
    quads : ndarray, shape (q, 4), int64
        The faces that were quads in the file (possibly ``(0, 4)``).
    uvs : ndarray, shape (n, 2), float64, or None
        Per-vertex texture coordinates, only when every face corner of a vertex carries the
        same UV (otherwise UVs are seams-split and cannot be stored per vertex).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    quads: np.ndarray
    uvs: np.ndarray | None = None


def load_mesh(path: Path, prim: str | None = None, scale: float = 1.0) -> LoadedMesh:
    """Load and check a garment mesh.

    Parameters
    ----------
    path : Path
        An OBJ (or any other polygon format meshio reads) or USD file (``.usd``, ``.usda``,
        ``.usdc``, ``.usdz``).
    prim : str, optional
        USD only: path of the ``UsdGeom.Mesh`` prim; default the first mesh prim in traversal
        order.
    scale : float
        Uniform scale applied to the vertices (after the USD local-to-world transform), e.g.
        0.01 for a file authored in cm.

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
    if is_usd:
        vertices, faces, corner_uvs = _read_usd(path, prim)
    else:
        vertices, faces, corner_uvs = _read_meshio(path)
    return _build(path, vertices * float(scale), faces, corner_uvs)


# --------------------------------------------------------------------------- readers
def _read_meshio(path: Path) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray] | None]:
    """Vertices, polygon blocks ``(k, s)`` and (OBJ only) per-corner UV blocks."""
    import meshio

    obj = _scan_obj(path) if path.suffix.lower() == ".obj" else None
    try:
        if obj is not None and obj.n_vt not in (0, obj.n_v):
            # meshio stores ``vt`` as point data and refuses a table whose length differs from
            # the vertex count (UV seams), so it reads a copy without ``vt`` lines.
            with tempfile.TemporaryDirectory() as tmp:
                copy = Path(tmp) / path.name
                copy.write_text("".join(obj.lines_without_vt), encoding="utf-8")
                mesh = meshio.read(copy)
        else:
            mesh = meshio.read(path)
    except Exception as exc:  # meshio raises many types; all mean "cannot read this file"
        raise MeshError(f"cannot read mesh {path}: {exc}") from exc
    points = np.asarray(mesh.points)
    if points.size == 0:
        raise MeshError(f"{path}: no vertices found")
    if points.ndim != 2 or points.shape[1] < 3 or points.dtype == object:
        raise MeshError(f"{path}: vertices must have 3 coordinates")
    faces = [
        np.asarray(block.data, dtype=np.int64)
        for block in mesh.cells
        if block.type in ("triangle", "quad") or block.type.startswith("polygon")
    ]
    corner_uvs = obj.corner_uvs(faces) if obj is not None else None
    return points[:, :3].astype(np.float64), faces, corner_uvs


@dataclass(frozen=True)
class _ObjScan:
    """What meshio drops from an OBJ: the ``vt`` table and each face corner's ``vt`` index."""

    n_v: int
    n_vt: int
    vt: np.ndarray  # (n_vt, 2)
    face_vt: list[list[int]] | None  # per face, 0-based; None if some corner has no vt
    lines_without_vt: list[str]

    def corner_uvs(self, faces: list[np.ndarray]) -> list[np.ndarray] | None:
        """UVs per face corner in meshio's face order (file order), or None."""
        if self.face_vt is None or self.n_vt == 0:
            return None
        if len(self.face_vt) != sum(len(f) for f in faces):
            return None
        out, start = [], 0
        for block in faces:
            idx = np.array(self.face_vt[start:start + len(block)], dtype=np.int64)
            start += len(block)
            if idx.shape != block.shape or idx.min() < 0 or idx.max() >= self.n_vt:
                return None
            out.append(self.vt[idx])
        return out


def _scan_obj(path: Path) -> _ObjScan:
    n_v = 0
    vt: list[list[float]] = []
    face_vt: list[list[int]] | None = []
    kept: list[str] = []
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            for line in fh:
                parts = line.split()
                tag = parts[0] if parts else ""
                if tag == "vt":
                    vt.append([float(x) for x in parts[1:3]])
                    continue
                kept.append(line)
                if tag == "v":
                    n_v += 1
                elif tag == "f" and face_vt is not None:
                    corners = [c.split("/") for c in parts[1:]]
                    if any(len(c) < 2 or not c[1] for c in corners):
                        face_vt = None
                    else:
                        face_vt.append([int(c[1]) - 1 for c in corners])
    except (OSError, ValueError) as exc:
        raise MeshError(f"cannot read mesh {path}: {exc}") from exc
    if vt and any(len(t) != 2 for t in vt):
        raise MeshError(f"{path}: texture coordinates need at least u and v")
    table = np.array(vt, dtype=np.float64).reshape(-1, 2)
    return _ObjScan(n_v, len(vt), table, face_vt, kept)


def _read_usd(
    path: Path, prim_path: str | None
) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray] | None]:
    """Points (world space), faces and per-corner UVs of a ``UsdGeom.Mesh`` at default time
    (at its first time sample where its points have only time samples)."""
    from pxr import Usd, UsdGeom

    try:
        stage = Usd.Stage.Open(str(path))
    except Exception as exc:  # pxr raises Tf.ErrorException; it means "cannot read this file"
        raise MeshError(f"cannot open USD stage {path}: {exc}") from exc
    if stage is None:
        raise MeshError(f"cannot open USD stage {path}")
    if prim_path is not None:
        prim = stage.GetPrimAtPath(prim_path)
        if not prim.IsValid():
            raise MeshError(f"{path}: no prim at {prim_path}")
        if not prim.IsA(UsdGeom.Mesh):
            raise MeshError(f"{path}: prim {prim_path} is a {prim.GetTypeName()}, not a Mesh")
    else:
        prim = next((p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)), None)
        if prim is None:
            raise MeshError(f"{path}: the stage contains no UsdGeom.Mesh prim")
    mesh = UsdGeom.Mesh(prim)
    time = Usd.TimeCode.Default()
    samples = mesh.GetPointsAttr().GetTimeSamples()
    if mesh.GetPointsAttr().Get(time) is None and samples:
        time = Usd.TimeCode(samples[0])   # animated points without a default: the first sample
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
    homo = np.hstack([points, np.ones((len(points), 1))]) @ m
    points = homo[:, :3] / homo[:, 3:4]

    corner_uv = _usd_corner_uvs(mesh, time, len(points), indices)
    faces: list[np.ndarray] = []
    corner_uvs: list[np.ndarray] | None = [] if corner_uv is not None else None
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    for size in np.unique(counts):
        sel = starts[counts == size][:, None] + np.arange(size)
        faces.append(indices[sel])
        if corner_uvs is not None:
            corner_uvs.append(corner_uv[sel])
    return points, faces, corner_uvs


def _usd_corner_uvs(mesh, time, n_points: int, indices: np.ndarray) -> np.ndarray | None:
    """UVs per face corner from the ``st`` primvar (vertex/varying/faceVarying), else None."""
    from pxr import UsdGeom

    primvar = UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar("st")
    if not primvar or not primvar.HasValue():
        return None
    values = primvar.ComputeFlattened(time)
    if values is None:
        return None
    values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)[:, :2]
    interp = primvar.GetInterpolation()
    if interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(values) == n_points:
        return values[indices]
    if interp == UsdGeom.Tokens.faceVarying and len(values) == len(indices):
        return values
    return None


# --------------------------------------------------------------------------- checks
def _build(
    path: Path,
    vertices: np.ndarray,
    faces: list[np.ndarray],
    corner_uvs: list[np.ndarray] | None,
) -> LoadedMesh:
    n = len(vertices)
    faces = [f for f in faces if len(f)]
    if n == 0 or not faces:
        raise MeshError(f"{path}: no faces found")
    if not np.all(np.isfinite(vertices)):
        raise MeshError(f"{path}: vertex coordinates contain NaN or inf")
    for f in faces:
        if f.min() < 0 or f.max() >= n:
            raise MeshError(
                f"{path}: face vertex index out of range 0..{n - 1} "
                "(relative/negative OBJ indices are not supported)"
            )
        s = np.sort(f, axis=1)
        if np.any(s[:, 1:] == s[:, :-1]):
            raise MeshError(f"{path}: a face repeats a vertex (degenerate face)")

    # Manifoldness on the polygon edges (quad diagonals are interior, not counted).
    edges = np.concatenate(
        [np.stack([f, np.roll(f, -1, axis=1)], axis=-1).reshape(-1, 2) for f in faces]
    )
    edges.sort(axis=1)
    _, edge_count = np.unique(edges, axis=0, return_counts=True)
    if np.any(edge_count > 2):
        raise MeshError(
            f"{path}: non-manifold mesh, {int(np.sum(edge_count > 2))} edge(s) shared by more "
            "than two faces"
        )
    used = np.zeros(n, dtype=bool)
    for f in faces:
        used[f.ravel()] = True
    if not used.all():
        raise MeshError(f"{path}: {int(n - used.sum())} vertex/vertices belong to no face")

    tris = np.concatenate([_fan(f) for f in faces])
    e1 = vertices[tris[:, 1]] - vertices[tris[:, 0]]
    e2 = vertices[tris[:, 2]] - vertices[tris[:, 0]]
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    extent = float(np.ptp(vertices, axis=0).max())
    if np.any(area <= 1e-12 * extent**2):
        raise MeshError(f"{path}: {int(np.sum(area <= 1e-12 * extent**2))} zero-area triangle(s)")

    quads = np.concatenate([f for f in faces if f.shape[1] == 4] or [np.empty((0, 4), np.int64)])
    uvs = _vertex_uvs(n, faces, corner_uvs) if corner_uvs is not None else None
    for a in (vertices, tris, quads) + ((uvs,) if uvs is not None else ()):
        a.flags.writeable = False
    return LoadedMesh(vertices=vertices, triangles=tris, quads=quads, uvs=uvs)


def _fan(faces: np.ndarray) -> np.ndarray:
    """Fan-triangulate polygons ``(k, s)`` into ``(k * (s - 2), 3)`` triangles, face by face."""
    s = faces.shape[1]
    i = np.arange(1, s - 1)
    tri = np.stack([np.zeros_like(i), i, i + 1], axis=1)  # (s-2, 3) corner indices
    return faces[:, tri].reshape(-1, 3).astype(np.int64)


def _vertex_uvs(n: int, faces: list[np.ndarray], corner_uvs: list[np.ndarray]) -> np.ndarray | None:
    """Per-vertex UVs if every corner of each vertex has the same UV, else None (seams)."""
    idx = np.concatenate([f.ravel() for f in faces])
    uv = np.concatenate([c.reshape(-1, 2) for c in corner_uvs])
    out = np.full((n, 2), np.nan)
    out[idx] = uv
    if not np.allclose(out[idx], uv, rtol=0.0, atol=1e-9):
        return None
    return out


__all__ = ["LoadedMesh", "MeshError", "load_mesh"]
