"""Vertex groups and weight maps from the mesh: pins by group with weights (soft below one,
exact at one), material maps scaling stiffness and mass per vertex, and bad names as config
errors listing what the mesh has."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.api import load_shot, run_shot
from pipeline.cli import main
from pipeline.config import ConfigError, load_config
from pipeline.scene.build import build_scene
from solvers.tethers import SoftPins

N = 4   # the test sheet's vertices per side


def _usd_sheet(path: Path, weights: np.ndarray, stretch: np.ndarray | None = None) -> None:
    """An N x N quad sheet of 0.3 m in the xz plane (z up, m), with a point GeomSubset
    ``top`` (the top row), a face GeomSubset ``hem`` (the bottom row of faces) and float
    primvars ``pin_weight`` and (optionally) ``stiff``."""
    from pxr import Sdf, Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    mesh = UsdGeom.Mesh.Define(stage, "/Sheet")
    s = np.linspace(0.0, 0.3, N)
    pts = np.array([[x, 0.0, 1.0 + z] for z in s for x in s])
    faces = [[j * N + i, j * N + i + 1, (j + 1) * N + i + 1, (j + 1) * N + i]
             for j in range(N - 1) for i in range(N - 1)]
    mesh.CreatePointsAttr(pts.tolist())
    mesh.CreateFaceVertexCountsAttr([4] * len(faces))
    mesh.CreateFaceVertexIndicesAttr([i for f in faces for i in f])
    UsdGeom.Subset.CreateGeomSubset(mesh, "top", UsdGeom.Tokens.point,
                                    list(range(N * (N - 1), N * N)))
    UsdGeom.Subset.CreateGeomSubset(mesh, "hem", UsdGeom.Tokens.face, list(range(N - 1)))
    pv = UsdGeom.PrimvarsAPI(mesh)
    pv.CreatePrimvar("pin_weight", Sdf.ValueTypeNames.FloatArray,
                     UsdGeom.Tokens.vertex).Set(weights.astype(np.float32).tolist())
    if stretch is not None:
        pv.CreatePrimvar("stiff", Sdf.ValueTypeNames.FloatArray,
                         UsdGeom.Tokens.vertex).Set(stretch.astype(np.float32).tolist())
    stage.GetRootLayer().Save()


SHOT = """\
shot: weighted
fps: 24
frames: {start: 1, end: 25}
integrator: {strain_limit: 0.0}    # the sheet below falls away, unprojected
monitor: null
garments:
  - name: sheet
    mesh: {path: sheet.usda}
    material:
      vertex_mass: 0.01
      springs: {structural: {stiffness: 1.0e-6}}
    pins:
      - {group: top, weights: pin_weight, stiffness: 50.0, damping: 1.0}
outputs: [npz]
"""


def test_weighted_pin_group_holds_soft_vertices_softly_and_weight_one_exactly(tmp_path):
    """Each soft vertex (weight w) is a damped oscillator on a spring w k under its weight:
    at rest it hangs ``m g / (w k)`` below its target (the rest of the sheet falls away on
    springs of 1e-6 N/m, which pull with < 1e-4 of that weight after 1 s). Weight-1 vertices
    never leave their rest position: they are not in the solve."""
    top = np.arange(N * (N - 1), N * N)
    w = np.zeros(N * N)
    w[top] = [1.0, 0.25, 0.5, 1.0]
    w[N] = 0.7           # outside the group: not pinned whatever its weight
    _usd_sheet(tmp_path / "sheet.usda", w)
    (tmp_path / "shot.yaml").write_text(SHOT)
    shot = load_shot(tmp_path / "shot.yaml")
    model = shot.scene.model
    hard = np.flatnonzero(~model.free)
    assert hard.tolist() == [top[0], top[3]]
    # the built garment keeps what later selections resolve on (its groups and maps)
    selectable = shot.scene.garments[0].selectable
    assert selectable.groups["top"].tolist() == top.tolist()
    np.testing.assert_array_equal(selectable.maps["pin_weight"], w.astype(np.float32))
    (soft,) = [t for t in model.terms if isinstance(t, SoftPins)]
    assert soft.idx.tolist() == [top[1], top[2]]
    np.testing.assert_allclose(soft.ks, [12.5, 25.0])          # w * 50 N/m
    np.testing.assert_allclose(soft.kd, [0.25, 0.5])            # w * 1 N s/m

    report = run_shot(shot, tmp_path / "out")
    assert report["status"] == "ok"
    x = np.load(tmp_path / "out" / "weighted" / "weighted.npz")["positions"]
    rest = x[0]
    for f in range(len(x)):
        np.testing.assert_array_equal(x[f, hard], rest[hard])   # exact, every frame
    # backward Euler at w k / m = 1250-2500 1/s² damps the oscillation by ~4x a step: settled
    sag = rest[soft.idx, 2] - x[-1, soft.idx, 2]
    g = 9.81
    np.testing.assert_allclose(sag, 0.01 * g / soft.ks, rtol=2e-3)


def _sheet_config(tmp_path: Path, pins: str, material_extra: str = "",
                  sewing: str = "") -> Path:
    path = tmp_path / "shot.yaml"
    path.write_text(f"""\
shot: names
frames: {{start: 1, end: 3}}
garments:
  - name: sheet
    mesh: {{path: sheet.usda}}
    material:
      vertex_mass: 0.01
      springs: {{structural: {{stiffness: 100.0}}, shear: {{stiffness: 10.0}}}}
{material_extra}    pins:
      - {pins}
{sewing}outputs: [npz]
""")
    return path


def test_material_maps_scale_spring_stiffness_and_mass(tmp_path):
    stretch = np.linspace(0.5, 2.0, N * N)
    _usd_sheet(tmp_path / "sheet.usda", np.zeros(N * N), stretch)
    path = _sheet_config(tmp_path, "group: top",
                         "      maps: {stretch: stiff, shear: stiff, mass: stiff}\n")
    path.write_text(path.read_text().replace("vertex_mass: 0.01", "mass: 0.2"))
    scene = build_scene(load_config(path), str(path))
    springs = {t.name: t for t in scene.model.springs}
    for name, k in (("structural", 100.0), ("shear", 10.0)):
        e = springs[name].edges
        np.testing.assert_allclose(springs[name].ks, k * stretch[e].mean(axis=1), rtol=1e-7)
    # density scaled per vertex by the map, the total mass kept
    from solvers.mesh import vertex_areas

    area = vertex_areas(scene.model.mesh)
    np.testing.assert_allclose(scene.model.mass, 0.2 * area * stretch / (area * stretch).sum(),
                               rtol=1e-7)


def test_membrane_maps_scale_stretch_and_shear_per_triangle():
    """A stretch factor a on a triangle stores a times the energy of the same strain; shear
    factors act on the shear term only: ``U = ½ A (a (C11 E00² + C22 E11² + 2 C12 E00 E11)
    + b 4 G E01²)``."""
    from solvers.fem import Membrane

    rng = np.random.default_rng(3)
    tri = np.array([[0, 1, 2]])
    rest = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    uv = rest[:, :2]
    args = dict(warp=400.0, weft=300.0, shear=20.0, poisson=0.3, uvs=uv)
    plain = Membrane(tri, rest, **args)
    stretched = Membrane(tri, rest, **args, stretch_scale=[3.0])
    sheared = Membrane(tri, rest, **args, shear_scale=[5.0])
    x = rest * [1.02, 0.99, 1.0]                                 # no shear
    assert stretched.energy(x) == pytest.approx(3.0 * plain.energy(x), rel=1e-12)
    assert sheared.energy(x) == pytest.approx(plain.energy(x), rel=1e-12)
    both = Membrane(tri, rest, **args, stretch_scale=[2.0], shear_scale=[7.0])
    y = rest + rng.normal(scale=0.01, size=rest.shape)
    E = plain.green_strain(y)[0]
    C11, C22, C12, G = 400.0, 300.0, 0.3 * np.sqrt(400.0 * 300.0), 20.0
    area = 0.5
    want = 0.5 * area * (2.0 * (C11 * E[0, 0]**2 + C22 * E[1, 1]**2 + 2 * C12 * E[0, 0] * E[1, 1])
                  + 7.0 * 4 * G * E[0, 1]**2)
    assert both.energy(y) == pytest.approx(want, rel=1e-10)


def test_a_weight_map_serves_as_the_group_of_its_weighted_vertices(tmp_path):
    """Blender writes a vertex group to USD as a float vertex primvar of weights, no subset:
    ``group: pin_weight`` takes the vertices it weighs above 0 (it was "no vertex group"),
    and says so where some weigh less than 1 (pinned fully: ``weights:`` pins them softly).
    A map of other values (a 0.5-2 stiffness map) is no group; the mesh's groups and the
    cache are as before (no subset is added for a map)."""
    w = np.zeros(N * N)
    w[[0, 1, 5]] = [1.0, 0.4, 1.0]
    _usd_sheet(tmp_path / "sheet.usda", w, np.linspace(0.5, 2.0, N * N))
    path = _sheet_config(tmp_path, "group: pin_weight")
    scene = build_scene(load_config(path), str(path))
    np.testing.assert_array_equal(np.sort(scene.model.pins.indices), [0, 1, 5])
    (note,) = [x for x in scene.warnings if "pin_weight" in x]
    assert "1 of its 3 vertices weigh less than 1" in note and "weights: pin_weight" in note
    path = _sheet_config(tmp_path, "{group: pin_weight, weights: pin_weight, stiffness: 50.0}")
    assert not [x for x in build_scene(load_config(path), str(path)).warnings
                if "pin_weight" in x]
    path = _sheet_config(tmp_path, "group: pin_wieght")      # a typo gets the nearest name
    with pytest.raises(ConfigError, match=r"no vertex group 'pin_wieght' in the garment's mesh "
                                          r"\(did you mean 'pin_weight'\?\)"):
        build_scene(load_config(path), str(path))
    path = _sheet_config(tmp_path, "group: stiff")
    with pytest.raises(ConfigError, match=r"no vertex group 'stiff' .*\(the mesh has: hem, "
                                          r"pin_weight \(weights\), top\)"):
        build_scene(load_config(path), str(path))


@pytest.mark.parametrize("entry, material_extra, sewing, key, listed", [
    ("group: waistband", "", "", "garments.0.pins.0.group",
     "no vertex group 'waistband' in the garment's mesh "
     "(the mesh has: hem, pin_weight (weights), stiff (weights), top)"),
    ("{group: top, weights: pinw, stiffness: 10.0}", "", "", "garments.0.pins.0.weights",
     "no weight map 'pinw' in the garment's mesh (the mesh has: pin_weight, stiff)"),
    ("group: top", "      maps: {bend: softness}\n", "", "garments.0.material.maps.bend",
     "no weight map 'softness' in the garment's mesh (the mesh has: pin_weight, stiff)"),
    ("group: top", "", "    sewing: {seams: [{groups: [top, side]}]}\n",
     "garments.0.sewing.seams.0.groups.1",
     "no vertex group 'side' in the garment's mesh "
     "(the mesh has: hem, pin_weight (weights), stiff (weights), top)"),
])
def test_names_the_mesh_lacks_are_config_errors(tmp_path, entry, material_extra, sewing,
                                                key, listed):
    _usd_sheet(tmp_path / "sheet.usda", np.zeros(N * N), np.ones(N * N))
    path = _sheet_config(tmp_path, entry, material_extra, sewing)
    with pytest.raises(ConfigError) as info:
        build_scene(load_config(path), str(path))
    assert info.value.key_path == key and listed in info.value.message
    assert info.value.file == str(path) and info.value.line is not None
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["run", str(path), "--out", str(out), "-q"])
    assert r.exit_code == 2, r.output
    assert f"{path}:{info.value.line}: {key}: {listed}" in r.output
    assert not out.exists()


def test_bend_map_scales_each_hinge_by_its_edge_mean(tmp_path):
    stretch = np.linspace(0.5, 2.0, N * N)
    _usd_sheet(tmp_path / "sheet.usda", np.zeros(N * N), stretch)
    path = _sheet_config(tmp_path, "group: top", "      maps: {bend: stiff}\n")
    path.write_text(path.read_text().replace(
        "springs: {structural: {stiffness: 100.0}, shear: {stiffness: 10.0}}",
        "moduli: {stretch: 100.0, shear: 10.0, bend: 1.0e-4}"))
    scene = build_scene(load_config(path), str(path))
    (hinges,) = [t for t in scene.model.terms if t.name == "hinge_bending"]
    path.write_text(path.read_text().replace("      maps: {bend: stiff}\n", ""))
    (plain,) = [t for t in build_scene(load_config(path), str(path)).model.terms
                if t.name == "hinge_bending"]
    np.testing.assert_array_equal(hinges.hinges, plain.hinges)
    np.testing.assert_allclose(hinges.k, plain.k * stretch[hinges.hinges[:, :2]].mean(axis=1),
                               rtol=1e-6)
