"""What a studio's mesh files hold that the loader must not lose or get wrong silently: UVs
on only some faces, primvars of the wrong length, vertices split at seams, left-handed USD
winding, faces covering one another, and errors at the key they are about."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.api import run_shot
from pipeline.config import ConfigError, load_config
from pipeline.io.meshes import MeshError, load_mesh
from pipeline.scene.build import build_scene

SQUARE = "v 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\nv 2 0 1\nv 2 1 1\n"
SHOT = """\
shot: files
fps: 24
frames: {{start: 1, end: 3}}
garments:
  - name: cloth
    mesh: {{path: {mesh}}}
    material: {{density: 0.2, springs: {{structural: {{stiffness: 100.0}}}}}}
    pins:
      - {pin}
outputs: {outputs}
"""


def shot(tmp_path: Path, mesh: str, pin: str = "indices: [2, 3]", outputs="[npz]") -> Path:
    path = tmp_path / "shot.yaml"
    path.write_text(SHOT.format(mesh=mesh, pin=pin, outputs=outputs))
    return path


def test_uvs_on_some_faces_only_are_a_warning_naming_the_file(tmp_path):
    (tmp_path / "m.obj").write_text(SQUARE + "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                                    "f 1/1 2/2 3/3 4/4\nf 2 5 6 3\n")
    mesh = load_mesh(tmp_path / "m.obj")
    assert mesh.uv_values is None
    scene = build_scene(load_config(shot(tmp_path, "m.obj")))
    (warning,) = [w for w in scene.warnings if "texture" in w]
    assert "m.obj" in warning and "1 of 2 faces" in warning and "garment cloth" in warning


def test_vertices_lying_on_one_another_are_a_warning(tmp_path):
    """Two quads side by side whose shared side is written twice (an export split at a UV
    seam): they are two pieces of cloth, and the warning says so."""
    (tmp_path / "m.obj").write_text(SQUARE + "v 1 0 1\nv 1 1 1\nf 1 2 3 4\nf 7 5 6 8\n")
    (warning,) = [w for w in build_scene(load_config(shot(tmp_path, "m.obj"))).warnings
                  if "lie on another" in w]
    assert warning.startswith("garment cloth: ") and "4 vertices" in warning
    (tmp_path / "ok.obj").write_text(SQUARE + "f 1 2 3 4\nf 2 5 6 3\n")
    assert load_mesh(tmp_path / "ok.obj").notes == ()


def test_faces_covering_one_another_are_an_error(tmp_path):
    """A quad and a triangle on three of its corners: manifold, but the triangle's cloth
    would count twice (mass, springs)."""
    (tmp_path / "m.obj").write_text(SQUARE[:SQUARE.index("v 2")] + "f 1 2 3 4\nf 1 2 3\n")
    with pytest.raises(MeshError, match=r"faces 0, 1 overlap .*vertices 0, 1, 2"):
        load_mesh(tmp_path / "m.obj")


def test_obj_index_errors_count_as_the_file_does(tmp_path):
    (tmp_path / "m.obj").write_text(SQUARE + "f 1 2 7\n")
    with pytest.raises(MeshError, match=r"out of range 1\.\.6"):
        load_mesh(tmp_path / "m.obj")


def _usd(path: Path, **extra):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    mesh = UsdGeom.Mesh.Define(stage, "/Cloth")
    mesh.CreatePointsAttr([(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1), (2, 0, 1), (2, 1, 1)])
    mesh.CreateFaceVertexCountsAttr([4, 4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 1, 4, 5, 2])
    for name, value in extra.items():
        if name == "orientation":
            mesh.CreateOrientationAttr(value)
        else:
            from pxr import Sdf
            UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
                name, Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex).Set(value)
    stage.GetRootLayer().Save()


def test_primvars_of_the_wrong_length_are_a_warning(tmp_path):
    pytest.importorskip("pxr")
    _usd(tmp_path / "m.usda", stiff=[1.0, 2.0, 3.0], soft=[0.5] * 6)
    mesh = load_mesh(tmp_path / "m.usda")
    assert set(mesh.maps) == {"soft"}
    (note,) = mesh.notes
    assert "primvar stiff has 3 values for 6 points" in note


def test_a_missing_usd_prim_is_an_error_at_the_prim_key(tmp_path):
    pytest.importorskip("pxr")
    _usd(tmp_path / "m.usda")
    path = tmp_path / "shot.yaml"
    path.write_text(SHOT.format(mesh="m.usda, prim: /Nothing", pin="indices: [2, 3]",
                                outputs="[npz]"))
    with pytest.raises(ConfigError) as info:
        build_scene(load_config(path))
    assert info.value.key_path == "garments.0.mesh.prim"
    assert "no prim at /Nothing" in info.value.message


def test_left_handed_usd_mesh_keeps_its_winding_and_its_front(tmp_path):
    """A mesh authored clockwise (orientation = leftHanded): the solver's triangles are
    turned counter-clockwise, so their normals face the artist's front (here -z: clockwise
    seen from +z); the USD cache writes the file's indices, leftHanded, and normals facing
    that front; the rest OBJ, whose faces are always counter-clockwise, reverses each."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    _usd(tmp_path / "m.usda", orientation=UsdGeom.Tokens.leftHanded)
    mesh = load_mesh(tmp_path / "m.usda")
    assert mesh.left_handed
    v, t = mesh.vertices, mesh.triangles
    normals = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    assert np.all(normals[:, 2] < 0)
    np.testing.assert_array_equal(mesh.face_indices, [0, 1, 2, 3, 1, 4, 5, 2])
    report = run_shot(shot(tmp_path, "m.usda", outputs="[usd, pc2]"), tmp_path / "out")
    assert report["status"] == "ok"
    out = Usd.Stage.Open(str(tmp_path / "out" / "files" / "files.usdc"))
    cloth = UsdGeom.Mesh(out.GetPrimAtPath("/files/cloth"))
    assert cloth.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
    assert list(cloth.GetFaceVertexIndicesAttr().Get()) == [0, 1, 2, 3, 1, 4, 5, 2]
    assert np.all(np.asarray(cloth.GetNormalsAttr().Get(1))[:, 2] < -0.99)
    rest = (tmp_path / "out" / "files" / "files_rest.obj").read_text()
    assert [line for line in rest.splitlines() if line.startswith("f ")] == \
        ["f 4 3 2 1", "f 3 6 5 2"]


# --------------------------------------------------------------------------- face sets
STRIP = "".join(f"v {x} {y} 1\n" for x in range(4) for y in (0, 1))   # 3 quads side by side
STRIP_FACES = ["f 1 3 4 2", "f 3 5 6 4", "f 5 7 8 6"]


def test_obj_materials_come_back_on_their_faces(tmp_path):
    """An OBJ whose faces carry two materials (``usemtl``; the first face none): the USD
    cache holds a ``materialBind`` face subset per material with the file's face indices,
    each bound to a Material of that name under ``/files/Looks``, and the rest OBJ says
    ``usemtl`` before the same faces (``default`` where the file had none), so that it
    loads back with the same face sets."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom, UsdShade

    (tmp_path / "m.obj").write_text(
        STRIP + "mtllib m.mtl\n" + STRIP_FACES[0] + "\nusemtl Red Silk\n" + STRIP_FACES[1]
        + "\nusemtl lining\n" + STRIP_FACES[2] + "\n")
    mesh = load_mesh(tmp_path / "m.obj")
    assert {n: (list(fs.faces), fs.family, fs.material) for n, fs in mesh.face_sets.items()} \
        == {"Red Silk": ([1], "materialBind", "Red Silk"),
            "lining": ([2], "materialBind", "lining")}
    report = run_shot(shot(tmp_path, "m.obj", outputs="[usd, pc2]"), tmp_path / "out")
    assert report["status"] == "ok"
    out = Usd.Stage.Open(str(tmp_path / "out" / "files" / "files.usdc"))
    cloth = UsdGeom.Mesh(out.GetPrimAtPath("/files/cloth"))
    subsets = {s.GetPrim().GetCustomDataByKey("muslin:faceSet"): s
               for s in UsdGeom.Subset.GetGeomSubsets(cloth, UsdGeom.Tokens.face,
                                                       "materialBind")}
    assert sorted(subsets) == ["Red Silk", "lining"]
    assert UsdGeom.Subset.GetFamilyType(cloth, "materialBind") == UsdGeom.Tokens.nonOverlapping
    for name, faces in (("Red Silk", [1]), ("lining", [2])):
        assert list(subsets[name].GetIndicesAttr().Get()) == faces
        bound = UsdShade.MaterialBindingAPI(subsets[name].GetPrim()).GetDirectBinding()
        assert bound.GetMaterial().GetPrim().IsValid()
        assert str(bound.GetMaterialPath()).startswith("/files/Looks/")
    rest = (tmp_path / "out" / "files" / "files_rest.obj").read_text().splitlines()
    body = [line for line in rest if line.startswith(("f ", "usemtl"))]
    assert body == [STRIP_FACES[0], "usemtl Red_Silk", STRIP_FACES[1], "usemtl lining",
                    STRIP_FACES[2]]
    again = load_mesh(tmp_path / "out" / "files" / "files_rest.obj")
    assert {n: list(fs.faces) for n, fs in again.face_sets.items()} == \
        {"Red_Silk": [1], "lining": [2]}
    back = load_mesh(tmp_path / "out" / "files" / "files.usdc")
    assert {n: list(fs.faces) for n, fs in back.face_sets.items()} == \
        {"Red Silk": [1], "lining": [2]}


def test_a_material_bound_to_the_usd_mesh_is_bound_in_the_cache(tmp_path):
    """Blender binds a one-material mesh at the mesh prim: the faces no bound subset covers
    become a materialBind face set bound to that material, so the cache binds them as the
    artist did (it dropped the binding: the cached skirt came back without its Denim)."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom, UsdShade

    path = tmp_path / "m.usda"
    _usd(path)
    stage = Usd.Stage.Open(str(path))
    cloth = stage.GetPrimAtPath("/Cloth")
    denim = UsdShade.Material.Define(stage, "/Looks/Denim")
    UsdShade.MaterialBindingAPI.Apply(cloth).Bind(denim)
    stage.GetRootLayer().Save()
    loaded = load_mesh(path)
    assert {n: (list(fs.faces), fs.family, fs.material) for n, fs in loaded.face_sets.items()} \
        == {"Denim": ([0, 1], "materialBind", "/Looks/Denim")}
    # a bound subset keeps its faces: the mesh's material takes the others
    velvet = UsdShade.Material.Define(stage, "/Looks/Velvet")
    trim = UsdGeom.Subset.CreateGeomSubset(UsdGeom.Mesh(cloth), "trim", UsdGeom.Tokens.face,
                                           [1], "materialBind")
    UsdShade.MaterialBindingAPI.Apply(trim.GetPrim()).Bind(velvet)
    stage.GetRootLayer().Save()
    sets = load_mesh(path).face_sets
    assert list(sets["Denim"].faces) == [0] and list(sets["trim"].faces) == [1]
    report = run_shot(shot(tmp_path, "m.usda", pin="group: trim", outputs="[usd]"),
                      tmp_path / "out")
    assert report["status"] == "ok"
    out = Usd.Stage.Open(str(tmp_path / "out" / "files" / "files.usdc"))
    mesh = UsdGeom.Mesh(out.GetPrimAtPath("/files/cloth"))
    bound = {str(UsdShade.MaterialBindingAPI(s.GetPrim()).GetDirectBindingRel().GetTargets()[0]):
             list(s.GetIndicesAttr().Get())
             for s in UsdGeom.Subset.GetGeomSubsets(mesh, UsdGeom.Tokens.face, "materialBind")}
    assert bound == {"/Looks/Denim": [0], "/Looks/Velvet": [1]}
    assert UsdGeom.Subset.GetFamilyType(mesh, "materialBind") == UsdGeom.Tokens.nonOverlapping


def test_usd_face_subsets_keep_their_family_and_material_binding(tmp_path):
    """A USD mesh with a ``materialBind`` face subset bound to ``/Looks/Velvet`` and a face
    subset of another family: the cache keeps both as face subsets with the artist's face
    indices and family, the first bound to the same material path (resolved where the cache
    is composed with the asset); the face subsets are also vertex groups for the pins, as
    before, and reading the cache back gives the same face sets and no group but the
    cache's own ``pinned``."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom, UsdShade

    path = tmp_path / "m.usda"
    _usd(path)
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Cloth"))
    velvet = UsdShade.Material.Define(stage, "/Looks/Velvet")
    trim = UsdGeom.Subset.CreateGeomSubset(mesh, "trim", UsdGeom.Tokens.face, [1],
                                           "materialBind")
    UsdShade.MaterialBindingAPI.Apply(trim.GetPrim()).Bind(velvet)
    UsdGeom.Subset.CreateGeomSubset(mesh, "hem", UsdGeom.Tokens.face, [0], "hems")
    stage.GetRootLayer().Save()
    loaded = load_mesh(path)
    assert loaded.face_sets["trim"].material == "/Looks/Velvet"
    assert list(loaded.groups["hem"]) == [0, 1, 2, 3]
    report = run_shot(shot(tmp_path, "m.usda", pin="group: hem", outputs="[usd]"),
                      tmp_path / "out")
    assert report["status"] == "ok"
    out = Usd.Stage.Open(str(tmp_path / "out" / "files" / "files.usdc"))
    cloth = UsdGeom.Mesh(out.GetPrimAtPath("/files/cloth"))
    (bound,) = UsdGeom.Subset.GetGeomSubsets(cloth, UsdGeom.Tokens.face, "materialBind")
    assert list(bound.GetIndicesAttr().Get()) == [1]
    rel = UsdShade.MaterialBindingAPI(bound.GetPrim()).GetDirectBindingRel()
    assert [str(p) for p in rel.GetTargets()] == ["/Looks/Velvet"]
    (hem,) = UsdGeom.Subset.GetGeomSubsets(cloth, UsdGeom.Tokens.face, "hems")
    assert list(hem.GetIndicesAttr().Get()) == [0]
    back = load_mesh(tmp_path / "out" / "files" / "files.usdc")
    assert {n: (list(fs.faces), fs.family, fs.material) for n, fs in back.face_sets.items()} \
        == {"trim": ([1], "materialBind", "/Looks/Velvet"), "hem": ([0], "hems", None)}
    assert sorted(back.groups) == sorted([*loaded.groups, "pinned"])


def test_a_stage_of_several_meshes_needs_the_prim(tmp_path):
    """A whole scene exported from Blender (the body and the skirt): without ``prim`` the
    first mesh in traversal order was taken, the body simulated as cloth without a word.
    Now an error at the ``prim`` key naming the meshes; with the prim it loads."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    path = tmp_path / "scene.usda"
    _usd(path)
    stage = Usd.Stage.Open(str(path))
    body = UsdGeom.Mesh.Define(stage, "/Body")
    body.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
    body.CreateFaceVertexCountsAttr([3])
    body.CreateFaceVertexIndicesAttr([0, 1, 2])
    stage.GetRootLayer().Save()
    with pytest.raises(MeshError, match=r"the stage has 2 meshes \(/Cloth, /Body\): give the "
                                        r"prim to use") as info:
        load_mesh(path)
    assert info.value.key == "prim"
    assert len(load_mesh(path, prim="/Cloth").vertices) == 6


def test_a_skinned_or_blend_shaped_mesh_is_a_note(tmp_path):
    """UsdSkel deformation (Blender's default export of shape keys and armatures) is not
    evaluated: the mesh is read at rest, with a note saying how to bake it (the body stood
    still without a word)."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdSkel

    path = tmp_path / "m.usda"
    _usd(path)
    stage = Usd.Stage.Open(str(path))
    UsdSkel.BindingAPI.Apply(stage.GetPrimAtPath("/Cloth"))
    stage.GetRootLayer().Save()
    (note,) = load_mesh(path).notes
    assert "deformed by UsdSkel" in note and "time-sampled points" in note
