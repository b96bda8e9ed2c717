"""Sewing patterns in GarmentCode's JSON format (Korosteleva & Sorkine-Hornung 2023), meshed.

A specification holds ``pattern.panels.<name>`` with a flat outline (``vertices`` in the unit
``properties.units_in_meter`` names, 100 = cm), ``edges`` by ``endpoints`` with an optional
``curvature`` (quadratic or cubic Bézier control points, relative to the edge when
``properties.curvature_coords`` is ``relative``: ``start + u (end - start) + v perp`` with
``perp`` the edge turned +90°), a 3-D ``translation`` and ``rotation`` (degrees, intrinsic xyz
as Maya, ``R = Rz Ry Rx``) that place the panel around the body (y up), and
``pattern.stitches``, pairs of ``{panel, edge}``. As in GarmentCode's own mesher, a stitch
joins the end of its first edge to the start of its second (right side to right side).

Each panel's outline is sampled at the edge length (curves by arc length; a stitched pair of
edges gets the same number of segments so that their vertices pair one to one), its inside
filled with a triangular lattice of that spacing and triangulated (Delaunay of outline and
lattice, kept where inside the outline), then placed in 3-D and rotated to z up. The result is
a ``LoadedMesh`` (triangles in the winding of each panel's outline; UVs: the panels' flat
coordinates in m, laid side by side; vertex groups: each panel by name, and each of its edges
as ``<panel>.<edge index>``) and the stitches as vertex pairs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.io.meshes import LoadedMesh, MeshError, y_up_to_z_up

_DENSE = 256   # samples per curve to measure its arc length


def load_pattern(path: Path, edge_length: float
                 ) -> tuple[LoadedMesh, tuple[tuple[str, np.ndarray], ...]]:
    """Mesh a GarmentCode pattern at ``edge_length`` m.

    Returns
    -------
    mesh : LoadedMesh
        Metres, z up; panels in ``panel_order`` (else file order).
    stitches : tuple of (name, (k, 2) int64)
        Per stitch ``"<panel>.<edge>-<panel>.<edge>"``, the vertex pairs it sews.

    Raises
    ------
    MeshError
        The file is not such a pattern, or a panel cannot be meshed at this edge length.
    """
    path = Path(path)
    try:
        spec = json.loads(path.read_text(encoding="utf-8"))
        pattern = spec["pattern"]
        panels = pattern["panels"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise MeshError(f"{path}: not a GarmentCode pattern ({exc})") from exc
    props = spec.get("properties", {})
    unit = 1.0 / float(props.get("units_in_meter", 100))
    relative = props.get("curvature_coords", "relative") == "relative"
    names = [n for n in pattern.get("panel_order", panels) if n in panels]
    try:
        outlines = {n: _Panel(n, panels[n], unit, relative) for n in names}
        stitches = [((s[0]["panel"], int(s[0]["edge"])), (s[1]["panel"], int(s[1]["edge"])))
                    for s in pattern.get("stitches", [])]
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise MeshError(f"{path}: malformed panel or stitch ({exc})") from exc
    for a, b in stitches:
        for panel, edge in (a, b):
            if panel not in outlines or not 0 <= edge < len(outlines[panel].edges):
                raise MeshError(f"{path}: a stitch names {panel} edge {edge}, which the "
                                "pattern lacks")
    # segments per edge: its length over the edge length; a stitched pair agrees on the most
    segments = {(n, e): max(1, int(np.ceil(p.lengths[e] / edge_length - 1e-9)))
                for n, p in outlines.items() for e in range(len(p.edges))}
    for a, b in stitches:
        segments[a] = segments[b] = max(segments[a], segments[b])

    verts, tris, uvs, groups, edge_vertices = [], [], [], {}, {}
    offset, u_shift = 0, 0.0
    for name, panel in outlines.items():
        try:
            flat, tri, boundary = panel.mesh([segments[(name, e)] for e in
                                              range(len(panel.edges))], edge_length)
        except ValueError as exc:
            raise MeshError(f"{path}: panel {name}: {exc}") from exc
        verts.append(panel.place(flat))
        tris.append(tri + offset)
        lo = flat.min(axis=0)
        uvs.append(flat - lo + [u_shift, 0.0])
        u_shift += float(np.ptp(flat[:, 0])) + 0.05
        groups[name] = np.arange(offset, offset + len(flat))
        for e, members in enumerate(boundary):
            edge_vertices[(name, e)] = members + offset
            groups[f"{name}.{e}"] = np.unique(members + offset)
        offset += len(flat)
    pairs = []
    for a, b in stitches:
        ea, eb = edge_vertices[a], edge_vertices[b]
        pairs.append((f"{a[0]}.{a[1]}-{b[0]}.{b[1]}", np.stack([ea, eb[::-1]], axis=1)))
    vertices = y_up_to_z_up(np.concatenate(verts))
    triangles = np.concatenate(tris).astype(np.int64)
    uv = np.concatenate(uvs)
    m = len(triangles)
    corners = np.arange(3 * m).reshape(m, 3)
    arrays = dict(vertices=vertices, face_counts=np.full(m, 3, np.int64),
                  face_indices=triangles.reshape(-1), triangles=triangles,
                  triangle_corners=corners, quads=np.zeros((0, 4), np.int64), uvs=uv,
                  uv_values=uv, uv_indices=triangles.reshape(-1).copy())
    for a in arrays.values():
        a.flags.writeable = False
    mesh = LoadedMesh(**arrays, groups=groups, meters_per_unit=unit, up_axis="Y")
    return mesh, tuple(pairs)


class _Panel:
    """One panel: its edges as dense polylines in the panel plane (m), its placement."""

    def __init__(self, name: str, spec: dict, unit: float, relative: bool):
        self.name = name
        corners = np.asarray(spec["vertices"], np.float64)[:, :2] * unit
        self.translation = np.asarray(spec.get("translation", (0, 0, 0)), np.float64) * unit
        rx, ry, rz = np.radians(np.asarray(spec.get("rotation", (0, 0, 0)), np.float64))
        self.R = _rot(2, rz) @ _rot(1, ry) @ _rot(0, rx)
        self.edges = []
        for edge in spec["edges"]:
            i, j = edge["endpoints"]
            a, b = corners[i], corners[j]
            curve = edge.get("curvature")
            if curve is None:
                controls = []
            else:
                params = curve["params"] if isinstance(curve, dict) else [curve]
                controls = [np.asarray(c, np.float64) for c in params]
                if relative:
                    d = b - a
                    perp = np.array([-d[1], d[0]])
                    controls = [a + c[0] * d + c[1] * perp for c in controls]
                else:
                    controls = [c * unit for c in controls]
            self.edges.append(_bezier(np.array([a, *controls, b])))
        loop = np.concatenate([e[:-1] for e in self.edges])
        x, y = loop[:, 0], loop[:, 1]
        self.orientation = np.sign(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
        self.lengths = [float(np.linalg.norm(np.diff(e, axis=0), axis=1).sum())
                        for e in self.edges]

    def place(self, flat: np.ndarray) -> np.ndarray:
        """Panel-plane points (k, 2) m placed in the pattern's 3-D frame (y up), m."""
        return np.column_stack([flat, np.zeros(len(flat))]) @ self.R.T + self.translation

    def mesh(self, segments: list[int], h: float):
        """(points (p, 2), triangles (t, 3), per edge its outline vertex indices (s + 1,)),
        the outline sampled with ``segments[e]`` equal arc-length pieces per edge."""
        samples = [_resample(e, s) for e, s in zip(self.edges, segments, strict=True)]
        loop = np.concatenate([s[:-1] for s in samples])
        nb = len(loop)
        starts = np.concatenate([[0], np.cumsum([len(s) - 1 for s in samples])])
        boundary = [(starts[k] + np.arange(len(s))) % nb for k, s in enumerate(samples)]
        seg_a, seg_b = loop, np.roll(loop, -1, axis=0)
        lattice = _lattice(loop, h)
        inside = _inside(lattice, seg_a, seg_b)
        far = _segment_distance(lattice, seg_a, seg_b) > 0.55 * h
        points = np.concatenate([loop, lattice[inside & far]])
        from scipy.spatial import Delaunay

        tri = Delaunay(points).simplices.astype(np.int64)
        centroid = points[tri].mean(axis=1)
        tri = tri[_inside(centroid, seg_a, seg_b)]
        p = points[tri]
        area2 = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                 - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
        keep = np.abs(area2) > 1e-6 * h * h
        tri, area2 = tri[keep], area2[keep]
        flip = np.sign(area2) != self.orientation
        tri[flip] = tri[flip][:, ::-1]
        # the outline must be edges of the triangulation (each in exactly one triangle)
        e = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
        edges, count = np.unique(e, axis=0, return_counts=True)
        outline = np.sort(np.stack([np.arange(nb), (np.arange(nb) + 1) % nb], axis=1), axis=1)
        found = {tuple(r) for r, c in zip(edges, count, strict=True) if c == 1}
        missing = sum(tuple(r) not in found for r in outline)
        if missing:
            raise ValueError(f"{missing} outline segment(s) are not triangle edges at edge "
                             f"length {h} m: try a smaller edge_length")
        used = np.unique(tri)
        if len(used) != len(points):      # drop lattice points left outside every triangle
            remap = np.full(len(points), -1)
            remap[used] = np.arange(len(used))
            points, tri = points[used], remap[tri]
            boundary = [remap[b] for b in boundary]
        return points, tri, boundary


def _rot(axis: int, angle: float) -> np.ndarray:
    """The rotation by ``angle`` rad about coordinate axis ``axis`` (right-handed)."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = (axis + 1) % 3, (axis + 2) % 3
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _bezier(control: np.ndarray) -> np.ndarray:
    """A dense polyline (``_DENSE + 1``, 2) of the Bézier curve of ``control`` (k, 2); two
    points make a straight edge."""
    if len(control) == 2:
        return control
    t = np.linspace(0.0, 1.0, _DENSE + 1)[:, None]
    n = len(control) - 1
    from math import comb

    return sum(comb(n, k) * t**k * (1 - t) ** (n - k) * control[k] for k in range(n + 1))


def _resample(polyline: np.ndarray, segments: int) -> np.ndarray:
    """``segments + 1`` points at equal arc length along a polyline, both ends kept."""
    step = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])
    target = np.linspace(0.0, s[-1], segments + 1)
    out = np.column_stack([np.interp(target, s, polyline[:, k]) for k in range(2)])
    out[0], out[-1] = polyline[0], polyline[-1]
    return out


def _lattice(loop: np.ndarray, h: float) -> np.ndarray:
    """Triangular lattice points of spacing h over the outline's bounding box."""
    lo, hi = loop.min(axis=0), loop.max(axis=0)
    dy = h * np.sqrt(3.0) / 2.0
    rows = np.arange(lo[1], hi[1] + dy, dy)
    pts = [np.column_stack([np.arange(lo[0] + (k % 2) * h / 2, hi[0] + h, h),
                            np.full(len(np.arange(lo[0] + (k % 2) * h / 2, hi[0] + h, h)), y)])
           for k, y in enumerate(rows)]
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def _inside(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Even-odd test of points p (k, 2) against the closed polygon of segments a→b."""
    py = p[:, None, 1]
    crosses = (a[None, :, 1] > py) != (b[None, :, 1] > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (
            b[None, :, 1] - a[None, :, 1])
    return np.count_nonzero(crosses & (p[:, None, 0] < x), axis=1) % 2 == 1


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of each point p (k, 2) to the nearest segment a→b."""
    d = b - a
    t = np.einsum("ksj,sj->ks", p[:, None, :] - a[None], d) / np.maximum(
        np.einsum("sj,sj->s", d, d), 1e-300)
    closest = a[None] + np.clip(t, 0.0, 1.0)[:, :, None] * d[None]
    return np.linalg.norm(p[:, None, :] - closest, axis=2).min(axis=1)


__all__ = ["load_pattern"]
