"""Sewing: stitches between vertex groups or along loose edges close the seams (gap measured
on every stitch), hold them closed while the garment drapes, and the closed seam bends like
the cloth around it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.api import load_shot, run_shot
from pipeline.config import ConfigError, load_config
from pipeline.scene.build import build_scene
from solvers.fem import dihedral_angles
from solvers.tethers import Stitches

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _terms(scene, name):
    return [t for t in scene.model.terms if t.name == name]


def test_sewn_tube_closes_and_hangs_on_the_bar_without_tearing(tmp_path):
    shot = load_shot(CONFIGS / "sewn_tube.yaml")
    (stitches,) = _terms(shot.scene, "sewing")
    assert len(stitches.pairs) == 18                      # two seams of 9 loose edges
    report = run_shot(shot, tmp_path)
    assert report["status"] == "ok"
    x = np.load(tmp_path / "sewn_tube" / "sewn_tube.npz")["positions"]
    gaps = np.array([stitches.gaps(p) for p in x])         # (frames, stitches), m
    assert gaps[0].min() == pytest.approx(0.30)            # the panels start 30 cm apart
    closed = int(np.argmax(gaps.max(axis=1) < 1e-3))
    assert 0 < closed <= 12                                # every stitch < 1 mm by frame 13
    # and stays so: no stitch reopens while the tube settles on the bar, and none pulls at
    # its cap (gap < F / k = 0.1 mm): the seam holds as a stiff spring, not by sliding
    assert gaps[closed:].max() < 1e-4
    # the rest OBJ gives the artist's sewing edges back
    from pipeline.io.meshes import load_mesh

    source = load_mesh(CONFIGS / "meshes" / "sewn_tube_panels.obj")
    written = load_mesh(tmp_path / "sewn_tube" / "sewn_tube_rest.obj")
    np.testing.assert_array_equal(written.loose_edges, source.loose_edges)
    np.testing.assert_array_equal(written.face_indices, source.face_indices)
    # hanging on the bar: nothing inside it, the top resting on it, the tube around it
    bar_r, thickness = 0.08, 0.005
    axis_dist = np.hypot(x[-1, :, 1], x[-1, :, 2] - 1.0)
    assert axis_dist.min() > bar_r + 0.5 * thickness
    assert x[-1, :, 2].max() == pytest.approx(1.0 + bar_r + thickness, abs=2e-3)
    assert x[-1, :, 2].min() < 1.0 - bar_r - thickness
    # the closed seam bends like the panels: its hinges fold the same way as the panels'
    # hinges along the tube (x) and no more than the most folded of them
    panel, seam = _terms(shot.scene, "hinge_bending")
    theta_seam = np.abs(dihedral_angles(x[-1], seam.hinges))
    rest = shot.scene.model.mesh.rest
    e = rest[panel.hinges[:, 1]] - rest[panel.hinges[:, 0]]
    along = np.abs(e[:, 0]) > 0.9 * np.linalg.norm(e, axis=1)
    theta_panel = np.abs(dihedral_angles(x[-1], panel.hinges[along]))
    assert len(theta_seam) == 16                           # 8 edges on each seam
    assert theta_panel.min() < theta_seam.min() and theta_seam.max() < theta_panel.max()


def _two_panels_usd(path: Path, shuffle_b: bool) -> tuple[np.ndarray, np.ndarray]:
    """Two 5 x 4 panels side by side in the xy plane with a 4 cm gap between x = 0.2 and
    x = 0.24, point GeomSubsets ``a_right`` and ``b_left`` on the facing edges (``b_left``
    listed in scrambled order, which must not matter). Returns the two edges' vertices in
    matching order along y."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    mesh = UsdGeom.Mesh.Define(stage, "/Panels")
    nx, ny = 5, 4
    pts, faces = [], []
    for p, x0 in enumerate((0.0, 0.24)):
        o = p * nx * ny
        pts += [[x0 + 0.05 * i, 0.05 * j, 1.0] for j in range(ny) for i in range(nx)]
        faces += [[o + j * nx + i, o + j * nx + i + 1, o + (j + 1) * nx + i + 1,
                   o + (j + 1) * nx + i] for j in range(ny - 1) for i in range(nx - 1)]
    mesh.CreatePointsAttr(pts)
    mesh.CreateFaceVertexCountsAttr([4] * len(faces))
    mesh.CreateFaceVertexIndicesAttr([i for f in faces for i in f])
    a = np.array([j * nx + nx - 1 for j in range(ny)])
    b = np.array([nx * ny + j * nx for j in range(ny)])
    listed = b[[2, 0, 3, 1]] if shuffle_b else b
    UsdGeom.Subset.CreateGeomSubset(mesh, "a_right", UsdGeom.Tokens.point, a.tolist())
    UsdGeom.Subset.CreateGeomSubset(mesh, "b_left", UsdGeom.Tokens.point, listed.tolist())
    UsdGeom.Subset.CreateGeomSubset(mesh, "a_corner", UsdGeom.Tokens.point, [0, 1, nx])
    stage.GetRootLayer().Save()
    return a, b


SEAM_SHOT = """\
shot: flat_seam
frames: {{start: 1, end: 25}}
gravity: [0, 0, 0]
garments:
  - name: panels
    mesh: {{path: panels.usda}}
    material: {{preset: cotton}}
    sewing:
      stiffness: 5000
      max_force: 0.5
      damping: 0.5
      seams: [{{groups: [{a}, {b}]}}]
outputs: [npz]
"""


def test_group_seam_pairs_along_the_edges_and_closes_flat(tmp_path):
    a, b = _two_panels_usd(tmp_path / "panels.usda", shuffle_b=True)
    path = tmp_path / "shot.yaml"
    path.write_text(SEAM_SHOT.format(a="a_right", b="b_left"))
    shot = load_shot(path)
    (stitches,) = _terms(shot.scene, "sewing")
    np.testing.assert_array_equal(stitches.pairs, np.stack([a, b], axis=1))
    report = run_shot(shot, tmp_path / "out")
    assert report["status"] == "ok"
    x = np.load(tmp_path / "out" / "flat_seam" / "flat_seam.npz")["positions"]
    assert stitches.gaps(x[0]).min() == pytest.approx(0.04)
    assert stitches.gaps(x[-1]).max() < 1e-4
    # sewn flat: the two 0.2 m panels make one flat sheet 0.4 m wide (stitches pull them
    # together symmetrically, in the plane)
    np.testing.assert_allclose(x[-1, :, 2], 1.0, atol=1e-9)
    width = x[-1, :, 0].max() - x[-1, :, 0].min()
    assert width == pytest.approx(0.4, abs=2e-3)


def test_seam_groups_that_are_not_panel_edges_are_config_errors(tmp_path):
    _two_panels_usd(tmp_path / "panels.usda", shuffle_b=False)
    path = tmp_path / "shot.yaml"
    path.write_text(SEAM_SHOT.format(a="a_corner", b="b_left"))
    with pytest.raises(ConfigError) as info:
        build_scene(load_config(path), str(path))
    assert info.value.key_path == "garments.0.sewing.seams.0.groups"
    assert "differ in size" in info.value.message
    path.write_text(SEAM_SHOT.format(a="a_corner", b="a_right").replace(
        "seams: [{groups: [a_corner, a_right]}]", "seams: [{groups: [a_corner, a_corner]}]"))
    with pytest.raises(ConfigError, match="share vertices"):
        build_scene(load_config(path), str(path))


def test_stitches_hold_a_load_with_gap_f_over_k_and_cap_it():
    """One stitch from a fixed vertex to a particle pulled by a force P (static): the
    gap is P / k below the cap and the force never exceeds it."""
    x = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.002]])
    s = Stitches([[0, 1]], 1000.0, 5.0, 2)
    f = s.forces(x, np.zeros_like(x))
    np.testing.assert_allclose(f[1], [0.0, 0.0, 2.0])       # k r = 2 N < 5 N, toward 0
    x[1, 2] = -0.5
    np.testing.assert_allclose(s.forces(x, np.zeros_like(x))[1], [0.0, 0.0, 5.0])
    assert s.energy(x) == pytest.approx(5.0 * 0.5 - 5.0**2 / 2000.0)


def test_garmentcode_shirt_sews_closed_around_the_body_and_hangs_on_it(tmp_path):
    """configs/shirt.yaml: the 18 stitches of GarmentCode's shirt pattern, 8-45 cm open at
    rest, each closed to < 2 mm; the shirt hangs on the shoulders (its top at the body's
    shoulder height, settled), outside the body."""
    from pipeline.io.patterns import load_pattern

    shot = load_shot(CONFIGS / "shirt.yaml")
    (stitches,) = _terms(shot.scene, "sewing")
    _, seams = load_pattern(CONFIGS / "patterns" / "shirt_mean_specification.json", 0.04)
    assert len(seams) == 18
    report = run_shot(shot, tmp_path)
    assert report["status"] == "ok"
    x = np.load(tmp_path / "shirt" / "shirt.npz")["positions"]
    assert stitches.gaps(x[0]).max() > 0.4
    opened = 0
    for name, pairs in seams:                            # every stitch of every seam
        gap = np.linalg.norm(x[:, pairs[:, 0]] - x[:, pairs[:, 1]], axis=2)
        # < 2 mm: which stitch carries most of the sleeves' weight at the end depends on
        # round-off (the shirt amplifies it, README: Golden frames): 1.7 mm at most on one CPU,
        # 0.9 mm with numpy's sums on the same CPU, under 1 mm on the CPU it was written on
        assert gap[-1].max() < 2e-3, name
        opened += gap[0].max() > 0.05                    # the centre seams start closed
    assert opened == 16
    (contact,) = _terms(shot.scene, "contact")
    body = contact.colliders[0]
    assert body.signed_distance(x[-1], 1.0).min() > 0.0   # outside the body everywhere
    # hanging on the shoulders: it fell from its placement (top 1.41 m) onto them, the top
    # of the body's shoulders (|x| 12-18 cm from its axis) just below the shirt's neckline,
    # and stays there
    v = body.vertices
    shoulders = v[(np.abs(v[:, 0]) > 0.12) & (np.abs(v[:, 0]) < 0.18), 2].max()
    top = x[:, :, 2].max(axis=1)
    assert top[0] - top[-1] > 0.03
    assert 0.0 < top[-1] - shoulders < 0.04
    assert abs(top[-1] - top[-6]) < 2e-3
