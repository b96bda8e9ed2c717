"""USD backend: ``<shot>.usdc`` (binary crate) or ``<shot>.usda`` (text), via usd-core.

Layout::

    /<shot>                 Xform, the default prim
        /<garment>          Mesh: topology once; points, normals, extent time-sampled per frame
                            (in the artist's prim's frame, under its transform, where it had one)
            /pinned         GeomSubset, elementType "point": the pinned vertices
        /Looks              Material per OBJ ``usemtl`` name, bound by the garments' face sets
        /colliders          Scope, when the shot has colliders
            /<collider>     Xform with one xformOp:transform (time-sampled when it moves)
                /geom       Sphere, Cube (scaled), Capsule, Plane or Mesh in the collider frame
                            (a deforming mesh: time-sampled points, in the world)

The faces are the artist's (quads and n-gons) where the garment came from a file, its vertex
groups ``GeomSubset``s of family ``muslin:group``, its face sets (USD face subsets, OBJ
``usemtl`` runs) face ``GeomSubset``s of their own family (``materialBind``) binding their
material, and its weight maps float primvars, plus
``primvars:st`` (texCoord2f: face-varying and indexed, seams kept, for a file's UVs; vertex
for a grid's) when the garment has UVs and ``primvars:pinned``
(int 0/1 per vertex) so that importers which ignore point subsets (Blender turns primvars into
attributes) still see the pins. Positions arrive in metres and are written in stage units,
``p / meters_per_unit``, so that ``metersPerUnit`` metadata and values agree. Time code ``t``
is frame ``t``; timeCodesPerSecond and framesPerSecond are both the shot's fps, so viewers play
the cache in real time.

``pxr`` is imported inside the methods: importing this module stays cheap.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.exporters.base import FileExporter, FrameData, unique_names, vertex_normals
from pipeline.scene.info import ShotInfo

if TYPE_CHECKING:
    from pxr import Usd, UsdGeom

# What the exporter writes under a garment's mesh besides the artist's groups and maps: a
# group or map of one of these names is written as group_<name> or map_<name> (normals: a
# primvars:normals would replace the mesh's own normals in every reader)
_SUBSET_NAMES = ("pinned",)
_PRIMVAR_NAMES = ("st", "pinned", "normals", "displayColor", "displayOpacity")

# A soft palette so that several garments are told apart in usdview (displayColor).
_COLORS = ((0.80, 0.45, 0.35), (0.35, 0.55, 0.80), (0.45, 0.70, 0.40), (0.85, 0.75, 0.35))


def usd_identifier(name: str) -> str:
    """A valid USD prim name for ``name`` (letters, digits, underscores; not digit-first)."""
    ident = re.sub(r"[^A-Za-z0-9_]", "_", name)
    if not ident or ident[0].isdigit():
        ident = "_" + ident
    return ident


def unique_identifiers(names: list[str], reserved: tuple[str, ...] = (),
                       prefix: str = "") -> list[str]:
    """Sanitize ``names`` and make them unique (``a-b`` and ``a_b`` must not share a prim).

    A name whose identifier is one of ``reserved`` (what the exporter itself writes beside
    them) gets ``prefix`` in front; none of the results is reserved."""
    return unique_names(names, usd_identifier, reserved, prefix)


class UsdExporter(FileExporter):
    """Writes ``<out_dir>/<shot>.usdc``; see the module docstring for the prim layout."""

    extension = ".usdc"

    def __init__(self, out_dir: Path) -> None:
        super().__init__(out_dir)
        self._stage: Usd.Stage | None = None
        self._meshes: list[UsdGeom.Mesh] = []
        self._collider_ops: list = []
        self._collider_points: list = []
        self._scale = 1.0

    def _outputs(self, info: ShotInfo) -> list[Path]:
        return [self.out_dir / f"{info.shot}{self.extension}"]

    def _begin(self, info: ShotInfo) -> None:
        from pxr import Sdf, Usd, UsdGeom, Vt

        # The temporary name keeps the extension: CreateNew picks crate or text from it.
        stage = Usd.Stage.CreateNew(str(self.temp(self._finals[0])))
        self._stage = stage
        stage.SetStartTimeCode(info.frame_start)
        stage.SetEndTimeCode(info.frame_end)
        stage.SetTimeCodesPerSecond(info.fps)
        stage.SetFramesPerSecond(info.fps)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if info.up_axis == "Z" else UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, info.meters_per_unit)
        root = UsdGeom.Xform.Define(stage, "/" + usd_identifier(info.shot))
        stage.SetDefaultPrim(root.GetPrim())
        self._scale = 1.0 / info.meters_per_unit  # metres -> stage units
        root.GetPrim().SetCustomDataByKey("muslin:shot", info.shot)

        idents = unique_identifiers([g.name for g in info.garments])
        self._meshes = []
        self._looks = {}
        for i, (g, ident) in enumerate(zip(info.garments, idents)):
            mesh = UsdGeom.Mesh.Define(stage, root.GetPath().AppendChild(ident))
            mesh.GetPrim().SetCustomDataByKey("muslin:garment", g.name)
            counts, indices = g.polygons()
            n = len(g.rest_positions)
            mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts.astype(np.int32)))
            mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(indices.astype(np.int32)))
            # Cloth is shown as simulated, never Catmull-Clark smoothed.
            mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            mesh.CreateDoubleSidedAttr(True)
            if g.left_handed:    # the artist's winding; the normals below face the front
                mesh.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
            # Rest state as the default (untimed) value: what a reader sees without a time code.
            # points in the garment's own frame under its transform (the artist's prim's)
            if g.transform is not None:
                mesh.AddTransformOp().Set(self._affine(g.transform))
            rest = (g.local(g.rest_positions) * self._scale).astype(np.float32)
            mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(rest))
            mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([rest.min(0), rest.max(0)])))
            mesh.CreateNormalsAttr()
            mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
            mesh.CreateDisplayColorAttr([_COLORS[i % len(_COLORS)]])

            primvars = UsdGeom.PrimvarsAPI(mesh)
            if g.uv_values is not None and g.face_counts is not None:
                # face-varying, indexed: the artist's UV table and each corner's row (seams)
                st = primvars.CreatePrimvar(
                    "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying
                )
                st.Set(Vt.Vec2fArray.FromNumpy(np.asarray(g.uv_values, np.float32)))
                st.SetIndices(Vt.IntArray.FromNumpy(np.asarray(g.uv_indices, np.int32)))
            elif g.uvs is not None:
                st = primvars.CreatePrimvar(
                    "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex
                )
                st.Set(Vt.Vec2fArray.FromNumpy(np.asarray(g.uvs, np.float32)))
            # groups and maps keep their own names in customData: a USD identifier cannot
            # hold every name ("left_btorso.0"), and two names may sanitize alike
            groups = sorted(g.groups.items())
            group_idents = unique_identifiers([name for name, _ in groups], _SUBSET_NAMES,
                                              "group_")
            for (name, members), ident in zip(groups, group_idents):
                subset = UsdGeom.Subset.CreateGeomSubset(
                    mesh, ident, UsdGeom.Tokens.point,
                    Vt.IntArray.FromNumpy(np.asarray(members, np.int32)), "muslin:group")
                subset.GetPrim().SetCustomDataByKey("muslin:group", name)
            self._face_sets(stage, root.GetPath(), mesh, g, group_idents)
            maps = sorted(g.maps.items())
            for (name, values), ident in zip(maps, unique_identifiers(
                    [name for name, _ in maps], _PRIMVAR_NAMES, "map_")):
                primvar = primvars.CreatePrimvar(
                    ident, Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
                primvar.Set(Vt.FloatArray.FromNumpy(np.asarray(values, np.float32)))
                primvar.GetAttr().SetCustomDataByKey("muslin:map", name)
            pinned = np.asarray(g.pinned, np.int32).reshape(-1)
            UsdGeom.Subset.CreateGeomSubset(
                mesh, "pinned", UsdGeom.Tokens.point, Vt.IntArray.FromNumpy(pinned), "pinned"
            )
            flags = np.zeros(n, np.int32)
            flags[pinned] = 1
            primvars.CreatePrimvar(
                "pinned", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.vertex
            ).Set(Vt.IntArray.FromNumpy(flags))
            self._meshes.append(mesh)
        self._collider_ops = []
        self._collider_points = []
        if info.colliders:
            self._define_colliders(stage, root.GetPath().AppendChild("colliders"), info)

    def _matrix(self, R: np.ndarray, p: np.ndarray):
        """Gf.Matrix4d of ``x -> R x + p`` in stage units (USD multiplies row vectors)."""
        M = np.eye(4)
        M[:3, :3] = np.asarray(R).T
        M[3, :3] = p
        return self._affine(M)

    def _affine(self, m: np.ndarray):
        """Gf.Matrix4d of a row-vector affine ``m`` (translation in m) in stage units."""
        from pxr import Gf

        m = np.array(m, np.float64)
        m[3, :3] *= self._scale
        return Gf.Matrix4d(m.tolist())

    def _face_sets(self, stage, root, mesh, g, taken) -> None:
        """The artist's face sets as face ``GeomSubset``s of their family, their own names in
        ``customData`` (``muslin:faceSet``). A material the artist's stage bound (a prim path)
        is bound again by that path, which resolves where the cache is composed with the
        asset; an OBJ ``usemtl`` name gets an empty ``Material`` under ``<shot>/Looks`` to
        assign a look to."""
        from pxr import Sdf, UsdGeom, UsdShade, Vt

        sets = sorted(g.face_sets.items())
        idents = unique_identifiers([name for name, _ in sets],
                                    (*_SUBSET_NAMES, *taken), "faces_")
        families = set()
        for (name, fs), ident in zip(sets, idents):
            subset = UsdGeom.Subset.CreateGeomSubset(
                mesh, ident, UsdGeom.Tokens.face,
                Vt.IntArray.FromNumpy(np.asarray(fs.faces, np.int32)), fs.family)
            prim = subset.GetPrim()
            prim.SetCustomDataByKey("muslin:faceSet", name)
            if fs.family:
                families.add(fs.family)
            if not fs.material:
                continue
            prim.SetCustomDataByKey("muslin:material", fs.material)
            if fs.material.startswith("/"):
                path = Sdf.Path(fs.material)
            else:   # one Material per name in the shot (names that sanitize alike differ)
                path = self._looks.get(fs.material)
                if path is None:
                    ident = unique_identifiers([fs.material],
                                               tuple(p.name for p in self._looks.values()))[0]
                    path = root.AppendChild("Looks").AppendChild(ident)
                    UsdShade.Material.Define(stage, path)
                    self._looks[fs.material] = path
            UsdShade.MaterialBindingAPI.Apply(prim)
            prim.CreateRelationship("material:binding", False).SetTargets([path])
        for family in sorted(families):   # disjoint sets: say so (materialBind needs it)
            faces = [fs.faces for fs in g.face_sets.values() if fs.family == family]
            total = np.concatenate(faces)
            if len(np.unique(total)) == len(total):
                UsdGeom.Subset.SetFamilyType(mesh, family, UsdGeom.Tokens.nonOverlapping)

    def _define_colliders(self, stage, path, info: ShotInfo) -> None:
        from pxr import UsdGeom, Vt

        UsdGeom.Scope.Define(stage, path)
        s = self._scale
        for c, ident in zip(info.colliders, unique_identifiers([c.name for c in info.colliders])):
            xf = UsdGeom.Xform.Define(stage, path.AppendChild(ident))
            xf.GetPrim().SetCustomDataByKey("muslin:collider", c.name)
            op = xf.AddTransformOp()
            op.Set(self._matrix(*c.pose(0.0)))
            if c.transform is not None:
                self._collider_ops.append((c, op))
            gpath = xf.GetPath().AppendChild("geom")
            pr = c.params
            local = np.eye(4)   # geometry placement inside the collider frame (row vectors)
            if c.kind == "sphere":
                g = UsdGeom.Sphere.Define(stage, gpath)
                g.CreateRadiusAttr(pr["radius"] * s)
                local[3, :3] = np.asarray(pr["center"]) * s
            elif c.kind == "box":
                g = UsdGeom.Cube.Define(stage, gpath)
                g.CreateSizeAttr(1.0)
                local[:3, :3] = (np.asarray(pr["rotation"]) * 2 * np.asarray(pr["half_extents"])
                                 * s).T
                local[3, :3] = np.asarray(pr["center"]) * s
            elif c.kind == "capsule":
                a, b = np.asarray(pr["a"]), np.asarray(pr["b"])
                axis = (b - a) / np.linalg.norm(b - a)
                g = UsdGeom.Capsule.Define(stage, gpath)
                g.CreateRadiusAttr(pr["radius"] * s)
                g.CreateHeightAttr(float(np.linalg.norm(b - a)) * s)
                g.CreateAxisAttr(UsdGeom.Tokens.z)
                helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
                e1 = np.cross(helper, axis)
                e1 /= np.linalg.norm(e1)
                local[:3, :3] = np.stack([e1, np.cross(axis, e1), axis])   # rows: images of x, y, z
                local[3, :3] = 0.5 * (a + b) * s
            else:   # plane (its finite display square) and mesh: a Mesh
                g = UsdGeom.Mesh.Define(stage, gpath)
                faces = np.asarray(c.faces, np.int32)
                pts = (np.asarray(c.vertices, np.float64) * s).astype(np.float32)
                g.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3,
                                                                           np.int32)))
                g.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1)))
                g.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
                g.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
                if c.points is not None:   # a deforming mesh: time-sampled points
                    self._collider_points.append((c, g))
            if not np.array_equal(local, np.eye(4)):
                from pxr import Gf

                g.AddTransformOp().Set(Gf.Matrix4d(local.tolist()))
            g.GetPrim().SetCustomDataByKey("muslin:collider_kind", c.kind)
            g.CreateDisplayColorAttr([(0.6, 0.6, 0.62)])

    def _write(self, data: FrameData) -> None:
        from pxr import Usd, Vt

        assert self.info is not None
        t = Usd.TimeCode(data.frame)
        for g, mesh, p in zip(self.info.garments, self._meshes, data.positions):
            p32 = (g.local(p) * self._scale).astype(np.float32)
            mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(p32), t)
            # Normals from the stored float32 points so they match what a reader sees.
            nrm = vertex_normals(p32, np.asarray(g.faces)).astype(np.float32)
            mesh.GetNormalsAttr().Set(Vt.Vec3fArray.FromNumpy(nrm), t)
            extent = np.stack([p32.min(axis=0), p32.max(axis=0)])
            mesh.GetExtentAttr().Set(Vt.Vec3fArray.FromNumpy(extent), t)
        for c, op in self._collider_ops:
            op.Set(self._matrix(*c.pose(self.info.time_of(data.frame))), t)
        for c, g in self._collider_points:
            pts = (c.world_vertices(self.info.time_of(data.frame)) * self._scale)
            g.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)), t)

    def _finish(self) -> None:
        assert self._stage is not None
        self._stage.GetRootLayer().Save()
        self._release()

    def _release(self) -> None:
        # Dropping the last reference unloads the layer from the registry, so a later CreateNew
        # on the same temporary name (same process, same shot) does not find a stale layer.
        self._meshes = []
        self._collider_ops = []
        self._collider_points = []
        self._stage = None


class UsdaExporter(UsdExporter):
    """Writes ``<out_dir>/<shot>.usda`` (human-readable; larger and slower than ``.usdc``)."""

    extension = ".usda"
