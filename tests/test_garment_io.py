"""The artist's mesh comes back as it went in: vertex order, faces with their sizes, UVs with
seams (face-varying), units and axes, in the USD and PC2 caches and the rest OBJ; and the
continuum weave follows the UVs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.api import load_shot, run_shot
from pipeline.io.meshes import load_mesh, y_up_to_z_up
from pipeline.io.pc2 import read_pc2


# A 3 x 2 quad panel in centimetres (4 x 3 vertices, 40 x 20 cm) and a pentagon beside it,
# the panel's vertex order scrambled on purpose. Its UV layout is cut along the column
# x = 20 cm: the corners on that column carry two UVs (15 + 2 vt rows for 12 + 2 vertices).
def _panel_obj() -> tuple[str, np.ndarray, list[list[int]], np.ndarray, list[list[int]]]:
    xs, zs = [0.0, 10.0, 20.0, 40.0], [0.0, 10.0, 20.0]
    grid = [(i, j) for j in range(3) for i in range(4)]
    order = [5, 0, 11, 3, 8, 1, 10, 6, 2, 9, 4, 7]          # file vertex k is grid[order[k]]
    where = {g: k for k, g in enumerate(order)}
    v = [[xs[grid[g][0]], 0.0, 100.0 + zs[grid[g][1]]] for g in order]
    v += [[50.0, 0.0, 100.0], [50.0, 0.0, 120.0]]            # the pentagon's far corners
    vt, vt_of = [], {}
    for side in (0, 1):                                       # left island, right island
        for j in range(3):
            for i in ((0, 1, 2) if side == 0 else (2, 3)):
                vt_of[(side, i, j)] = len(vt)
                vt.append([0.1 * i + 0.2 * side, 0.3 * j])
    faces, uv_faces = [], []
    for j in range(2):
        for i in range(3):
            side = 0 if i < 2 else 1
            cell = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)]
            faces.append([where[c[1] * 4 + c[0]] for c in cell])
            uv_faces.append([vt_of[(side, *c)] for c in cell])
    # a pentagon on the right edge (x = 40): three vertices of the panel, two of its own
    vt += [[0.7, 0.0], [0.7, 0.6]]
    faces.append([where[7], where[3], 12, 13, where[11]])
    uv_faces.append([vt_of[(1, 3, 1)], vt_of[(1, 3, 0)], 15, 16, vt_of[(1, 3, 2)]])
    lines = ["# test panel, cm"] + [f"v {x:g} {y:g} {z:g}" for x, y, z in v]
    lines += [f"vt {u:g} {w:g}" for u, w in vt]
    lines += ["g panel"]
    lines += ["f " + " ".join(f"{a + 1}/{t + 1}" for a, t in zip(f, ft))
              for f, ft in zip(faces, uv_faces)]
    return "\n".join(lines) + "\n", np.array(v), faces, np.array(vt), uv_faces


SHOT = """\
shot: cm_panel
fps: 24
frames: {{start: 1, end: 4}}
garments:
  - name: panel
    mesh: {{path: panel.obj{mesh_extra}}}
    material: {{density: 0.2, springs: {{structural: {{stiffness: 200.0}},
                                        shear: {{stiffness: 20.0}}}}}}
    pins:
      - {pin}
outputs: [npz, usd, pc2]
"""


def _write(tmp_path: Path, mesh_extra=", scale: 0.01", pin="box: {min: [-1, -1, 1.19], "
           "max: [1, 1, 1.21]}") -> Path:
    text, *_ = _panel_obj()
    (tmp_path / "panel.obj").write_text(text)
    path = tmp_path / "shot.yaml"
    path.write_text(SHOT.format(mesh_extra=mesh_extra, pin=pin))
    return path


def test_cm_quad_mesh_with_uv_seams_comes_back_in_usd_pc2_and_obj(tmp_path):
    from pxr import Usd, UsdGeom

    _, v, faces, vt, uv_faces = _panel_obj()
    report = run_shot(_write(tmp_path), tmp_path / "out")
    assert report["status"] == "ok" and report["warnings"] == []
    out = tmp_path / "out" / "cm_panel"
    counts = [len(f) for f in faces]
    flat = [i for f in faces for i in f]
    npz = np.load(out / "cm_panel.npz")
    pos_cm = npz["positions"] / 0.01                       # NPZ is in metres

    stage = Usd.Stage.Open(str(out / "cm_panel.usdc"))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/cm_panel/panel"))
    assert list(mesh.GetFaceVertexCountsAttr().Get()) == counts          # quads kept
    assert list(mesh.GetFaceVertexIndicesAttr().Get()) == flat            # order kept
    # the rest shape and frame 1 are the artist's centimetre coordinates (float32)
    np.testing.assert_allclose(np.asarray(mesh.GetPointsAttr().Get()), v, rtol=0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(mesh.GetPointsAttr().Get(1)), v, rtol=0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(mesh.GetPointsAttr().Get(4)), pos_cm[-1],
                               rtol=1e-6, atol=1e-5)
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying
    np.testing.assert_array_equal(np.asarray(st.GetIndices()), [t for f in uv_faces for t in f])
    np.testing.assert_allclose(np.asarray(st.Get()), vt, rtol=0, atol=1e-7)
    # seams kept: the cut column's corners carry two different UVs
    corner_uv = np.asarray(st.ComputeFlattened())
    per_vertex = {}
    for vid, uv in zip(flat, corner_uv):
        per_vertex.setdefault(vid, set()).add(tuple(np.round(uv, 6)))
    assert sum(len(s) > 1 for s in per_vertex.values()) == 3
    assert {s.GetPrim().GetName() for s in UsdGeom.Subset.GetAllGeomSubsets(mesh)} == \
        {"pinned", "panel"}

    header, samples = read_pc2(out / "cm_panel.pc2")
    assert header["num_points"] == len(v) and header["num_samples"] == 4
    np.testing.assert_allclose(samples[0], v, rtol=0, atol=1e-5)           # cm, unchanged
    np.testing.assert_allclose(samples[-1], pos_cm[-1], rtol=1e-6, atol=1e-5)
    assert np.ptp(samples[-1][:, 2]) > 5.0    # it moved (by cm, not by 1e-2 cm)

    rest = load_mesh(out / "cm_panel_rest.obj")       # read back as the file says: cm units
    np.testing.assert_array_equal(rest.face_counts, counts)
    np.testing.assert_array_equal(rest.face_indices, flat)
    np.testing.assert_allclose(rest.vertices, v, rtol=1e-9)
    np.testing.assert_allclose(rest.uv_values, vt, rtol=1e-9)
    np.testing.assert_array_equal(rest.uv_indices, [t for f in uv_faces for t in f])


def test_usd_source_units_and_y_up_are_read_and_written_back(tmp_path):
    from pxr import Usd, UsdGeom

    src = tmp_path / "cloth.usda"
    stage = Usd.Stage.CreateNew(str(src))
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    mesh = UsdGeom.Mesh.Define(stage, "/Cloth")
    # a 60 x 60 cm square hanging in the file's x-y plane (y up), 1.5 m high
    pts = np.array([[x, 150.0 + y, 0.0] for y in (0.0, 30.0, 60.0) for x in (0.0, 30.0, 60.0)])
    mesh.CreatePointsAttr(pts.tolist())
    mesh.CreateFaceVertexCountsAttr([4] * 4)
    mesh.CreateFaceVertexIndicesAttr([0, 1, 4, 3, 1, 2, 5, 4, 3, 4, 7, 6, 4, 5, 8, 7])
    top = UsdGeom.Subset.CreateGeomSubset(mesh, "top", UsdGeom.Tokens.point, [6, 7, 8])
    assert top
    stage.GetRootLayer().Save()
    loaded = load_mesh(src)
    assert (loaded.meters_per_unit, loaded.up_axis) == (0.01, "Y")
    np.testing.assert_allclose(loaded.vertices, y_up_to_z_up(pts * 0.01))
    assert loaded.groups["top"].tolist() == [6, 7, 8]

    cfg = tmp_path / "shot.yaml"
    cfg.write_text(SHOT.replace("panel.obj{mesh_extra}", "cloth.usda").format(
        pin="group: top").replace("cm_panel", "yup").replace("name: panel", "name: cloth"))
    report = run_shot(cfg, tmp_path / "out")
    assert report["status"] == "ok"
    out = Usd.Stage.Open(str(tmp_path / "out" / "yup" / "yup.usdc"))
    assert UsdGeom.GetStageUpAxis(out) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(out) == 0.01
    cloth = UsdGeom.Mesh(out.GetPrimAtPath("/yup/cloth"))
    subsets = {s.GetPrim().GetName(): list(s.GetIndicesAttr().Get())
               for s in UsdGeom.Subset.GetAllGeomSubsets(cloth)}
    assert subsets == {"pinned": [6, 7, 8], "top": [6, 7, 8]}     # the group comes back
    assert list(cloth.GetFaceVertexCountsAttr().Get()) == [4] * 4
    p = np.asarray(cloth.GetPointsAttr().Get(4))
    np.testing.assert_allclose(p[[6, 7, 8]], pts[[6, 7, 8]], atol=1e-4)   # pinned, exactly
    # gravity pulls down the file's y axis, in the sheet's plane: the free rows sag, and
    # nothing leaves the plane z = 0
    assert np.all(p[:6, 1] < pts[:6, 1] - 0.05)
    assert np.abs(p[:, 2]).max() < 1e-6
    header, samples = read_pc2(tmp_path / "out" / "yup" / "yup.pc2")
    np.testing.assert_allclose(samples[0], pts, atol=1e-4)


def test_centimetre_mesh_read_as_metres_warns(tmp_path):
    path = _write(tmp_path, mesh_extra="", pin="box: {min: [-100, -1, 119], max: [100, 1, 121]}")
    shot = load_shot(path)
    assert len(shot.scene.warnings) == 1
    assert "panel is 50 m across" in shot.scene.warnings[0]
    assert "mesh.scale: 0.01" in shot.scene.warnings[0]
    # and the other way: at a scale of 1e-4 m per unit the 50 cm panel is 5 mm across
    path = _write(tmp_path, mesh_extra=", scale: 0.0001",
                  pin="box: {min: [-1, -1, 0.0119], max: [1, 1, 0.0121]}")
    (warning,) = load_shot(path).scene.warnings
    assert warning.startswith("garment panel is 0.005 m across") and "scale" in warning
    # the scale that fixes it, from the one it was read at (it said 0.01 whatever the scale,
    # so a Blender cm export whose root also scales by 100 stayed 60 m with 0.01 set)
    assert "read at 0.0001 m per unit; mesh.scale: 0.01 makes it 0.5 m" in warning
    assert load_shot(_write(tmp_path)).scene.warnings == ()      # 50 cm: no warning


def test_continuum_weave_follows_uvs_across_seams(tmp_path):
    """Warp 4000 N/m, weft 1000 N/m, poisson 0: stretching by ε along the texture's u
    stores ½ warp E² A (E = ε + ε²/2), along v ½ weft E² A. The UV islands are rotated a
    quarter turn against the world, and differently on the two sides of the seam."""
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0]], float)
    # left cell: u along world y; right cell: u along world y too, but as its own island
    vt = [[0, 0], [0, 1], [1, 0], [1, 1], [5, 5], [5, 6], [6, 5], [6, 6]]
    lines = [f"v {a:g} {b:g} {c:g}" for a, b, c in v] + [f"vt {a} {b}" for a, b in vt]
    lines += ["f 1/3 2/4 5/2 4/1", "f 2/7 3/8 6/6 5/5"]
    (tmp_path / "rot.obj").write_text("\n".join(lines) + "\n")
    cfg = tmp_path / "shot.yaml"
    cfg.write_text("""\
shot: weave
frames: {start: 1, end: 2}
gravity: [0, 0, 0]
garments:
  - name: panel
    mesh: {path: rot.obj}
    material:
      density: 0.1
      model: continuum
      moduli: {stretch: 1000, shear: 10, bend: 1.0e-6}
      continuum: {warp: 4000, weft: 1000}
""")
    shot = load_shot(cfg)
    assert shot.scene.garments[0].mesh.uvs is None          # seams: no per-vertex UVs
    membrane = next(t for t in shot.scene.model.terms if t.name == "membrane")
    eps, area = 1e-3, 2.0
    E = eps + eps**2 / 2
    along_y = v * [1, 1 + eps, 1]
    along_x = v * [1 + eps, 1, 1]
    assert membrane.energy(along_y) == pytest.approx(0.5 * 4000 * E**2 * area, rel=1e-9)
    assert membrane.energy(along_x) == pytest.approx(0.5 * 1000 * E**2 * area, rel=1e-9)


def test_usd_prim_under_a_moved_parent_comes_back_in_its_own_frame(tmp_path):
    """A mesh under a transformed Xform is simulated in the world but cached in its own
    frame: the PC2, the rest OBJ and the USD mesh's points are the artist's points, and the
    USD mesh carries the transform, so that a DCC applying the object's transform (or a USD
    reader) sees the cloth where it was simulated, falling down the world's axis."""
    from pxr import Gf, Usd, UsdGeom

    src = tmp_path / "cloth.usda"
    stage = Usd.Stage.CreateNew(str(src))
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    world = UsdGeom.Xform.Define(stage, "/World")
    world.AddTranslateOp().Set(Gf.Vec3d(10.0, 150.0, -20.0))
    world.AddRotateXOp().Set(90.0)          # the file's local z is the world's -y
    mesh = UsdGeom.Mesh.Define(stage, "/World/Cloth")
    # a 60 x 60 cm square in its local x-z plane: upright in the world after the rotation
    pts = np.array([[x, 0.0, z] for z in (0.0, -30.0, -60.0) for x in (0.0, 30.0, 60.0)])
    mesh.CreatePointsAttr(pts.tolist())
    mesh.CreateFaceVertexCountsAttr([4] * 4)
    mesh.CreateFaceVertexIndicesAttr([0, 1, 4, 3, 1, 2, 5, 4, 3, 4, 7, 6, 4, 5, 8, 7])
    UsdGeom.Subset.CreateGeomSubset(mesh, "top", UsdGeom.Tokens.point, [6, 7, 8])
    stage.GetRootLayer().Save()
    m = np.asarray(UsdGeom.Xformable(mesh.GetPrim()).ComputeLocalToWorldTransform(
        Usd.TimeCode.Default()))
    in_world = pts @ m[:3, :3] + m[3, :3]                     # file units, y up
    np.testing.assert_allclose(in_world[:, 1], [150, 150, 150, 180, 180, 180, 210, 210, 210],
                               atol=1e-9)
    loaded = load_mesh(src)
    np.testing.assert_allclose(loaded.vertices, y_up_to_z_up(in_world * 0.01), atol=1e-12)

    cfg = tmp_path / "shot.yaml"
    cfg.write_text(SHOT.replace("panel.obj{mesh_extra}", "cloth.usda").format(
        pin="group: top").replace("cm_panel", "moved").replace("name: panel", "name: cloth"))
    report = run_shot(cfg, tmp_path / "out")
    assert report["status"] == "ok"
    out = tmp_path / "out" / "moved"
    header, samples = read_pc2(out / "moved.pc2")
    np.testing.assert_allclose(samples[0], pts, atol=1e-4)          # the artist's points
    np.testing.assert_allclose(load_mesh(out / "moved_rest.obj").vertices, pts, atol=1e-6)
    usd = Usd.Stage.Open(str(out / "moved.usdc"))
    cloth = UsdGeom.Mesh(usd.GetPrimAtPath("/moved/cloth"))
    np.testing.assert_allclose(np.asarray(cloth.GetPointsAttr().Get(1)), pts, atol=1e-4)
    xf = np.asarray(UsdGeom.Xformable(cloth.GetPrim()).ComputeLocalToWorldTransform(4))
    np.testing.assert_allclose(xf, m, atol=1e-9)
    local4 = np.asarray(cloth.GetPointsAttr().Get(4), np.float64)
    np.testing.assert_allclose(local4, samples[-1], atol=1e-4)     # PC2 and USD agree
    world4 = local4 @ xf[:3, :3] + xf[3, :3]
    npz = np.load(out / "moved.npz")["positions"][-1] / 0.01       # cache axes (y up), m
    np.testing.assert_allclose(world4, npz, atol=1e-3)
    # pinned at the top, the free rows fall down the world's y (the mesh's local +z, not
    # its local -y, which the rotation turned horizontal)
    np.testing.assert_allclose(world4[[6, 7, 8]], in_world[[6, 7, 8]], atol=1e-3)
    assert np.all(world4[:6, 1] < in_world[:6, 1] - 0.05)
    np.testing.assert_allclose(world4[:, 2], in_world[:, 2], atol=1e-3)   # stays in its plane
