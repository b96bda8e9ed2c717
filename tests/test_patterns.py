"""GarmentCode sewing patterns: panels meshed at the edge length (outline kept, curves sampled
on the curve), placed by translation and rotation, stitches paired end to start, panel names
as vertex groups."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import ConfigError, load_config
from pipeline.io.meshes import MeshError
from pipeline.io.patterns import load_pattern
from pipeline.scene.build import build_scene

SHIRT = Path(__file__).resolve().parents[1] / "configs" / "patterns" / \
    "shirt_mean_specification.json"


def _spec(tmp_path: Path, rotation=(0.0, 0.0, 0.0), curve=None, stitches=None) -> Path:
    """Two 20 x 10 cm panels (cm units, y up): ``a`` at the origin, ``b`` 30 cm behind it;
    ``a``'s top edge (2) optionally curved."""
    top = {"endpoints": [2, 3]}
    if curve is not None:
        top["curvature"] = curve
    square = [[0.0, 0.0], [20.0, 0.0], [20.0, 10.0], [0.0, 10.0]]
    edges = [{"endpoints": [0, 1]}, {"endpoints": [1, 2]}, top, {"endpoints": [3, 0]}]
    spec = {"pattern": {
        "panels": {
            "a": {"translation": [0.0, 100.0, 0.0], "rotation": list(rotation),
                  "vertices": square, "edges": edges},
            "b": {"translation": [0.0, 100.0, -30.0], "rotation": [0.0, 0.0, 0.0],
                  "vertices": square[::-1], "edges": [{"endpoints": [0, 1]},
                                                     {"endpoints": [1, 2]},
                                                     {"endpoints": [2, 3]},
                                                     {"endpoints": [3, 0]}]}},
        "stitches": stitches if stitches is not None else
        [[{"panel": "a", "edge": 1}, {"panel": "b", "edge": 1}]]},
        "properties": {"units_in_meter": 100, "curvature_coords": "relative"}}
    path = tmp_path / "p.json"
    path.write_text(json.dumps(spec))
    return path


def _area(p2):
    x, y = p2[:, 0], p2[:, 1]
    return 0.5 * abs(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def test_panels_are_meshed_whole_and_placed(tmp_path):
    mesh, stitches = load_pattern(_spec(tmp_path), 0.02)
    a, b = mesh.groups["a"], mesh.groups["b"]
    assert len(a) + len(b) == len(mesh.vertices)
    tri = mesh.triangles
    x = mesh.vertices
    area = 0.5 * np.linalg.norm(np.cross(x[tri[:, 1]] - x[tri[:, 0]],
                                         x[tri[:, 2]] - x[tri[:, 0]]), axis=1)
    assert area.sum() == pytest.approx(2 * 0.2 * 0.1, rel=1e-12)   # both panels, no holes
    # panel a in the plane y_up z = 0, i.e. z-up y = 0, 1 m up; b 30 cm behind (+y, z up)
    np.testing.assert_allclose(x[a, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(x[b, 1], 0.3, atol=1e-12)
    assert x[a, 2].min() == pytest.approx(1.0) and x[a, 2].max() == pytest.approx(1.1)
    # edges near the edge length: the outline at 2 cm exactly, the inside within 0.5-1.7 h
    e = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    length = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    assert 0.5 * 0.02 < length.min() and length.max() < 1.7 * 0.02
    # the stitch joins a's right edge (x = 20 cm, upward) to b's (x = 20 cm, downward: b's
    # outline runs the other way), end to start: straight across
    (name, pairs), = stitches
    assert name == "a.1-b.1" and len(pairs) == 6          # 10 cm at 2 cm: 5 segments
    np.testing.assert_allclose(x[pairs[:, 0], 0], 0.2)
    np.testing.assert_allclose(x[pairs[:, 0], 2], x[pairs[:, 1], 2], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1), 0.3)
    # UVs are the panels' flat coordinates (m): a's triangles keep their areas in UV space
    uv = mesh.uvs
    ta = tri[np.isin(tri[:, 0], a)]
    uv_area = sum(_area(uv[t]) for t in ta)
    assert uv_area == pytest.approx(0.02, rel=1e-12)


def test_curved_edges_are_sampled_on_the_curve_and_rotation_is_maya_xyz(tmp_path):
    # a quadratic top edge bulging 0.3 x its length outward (relative v = -0.3: the edge
    # runs from (20, 10) to (0, 10), so perp = (0, -20) points down; -0.3 lifts it)
    curve = {"type": "quadratic", "params": [[0.5, -0.3]]}
    mesh, _ = load_pattern(_spec(tmp_path, rotation=(0.0, 90.0, 0.0), curve=curve), 0.01)
    x = mesh.vertices
    top = mesh.groups["a.2"]
    # back to the panel plane: undo z-up, the translation and R = Ry(90°)
    yup = np.stack([x[:, 0], x[:, 2], -x[:, 1]], axis=1) - [0.0, 1.0, 0.0]
    Ry = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    flat = yup @ Ry                                       # R^T applied to row vectors
    np.testing.assert_allclose(flat[mesh.groups["a"], 2], 0.0, atol=1e-12)
    # B(t) = (1-t)² P0 + 2 t (1-t) C + t² P2 with P0 = (.2, .1), C = (.1, .16), P2 = (0, .1):
    # y = 0.1 + 0.12 t (1 - t) where x = 0.2 (1 - t)
    t = 1.0 - flat[top, 0] / 0.2
    np.testing.assert_allclose(flat[top, 1], 0.1 + 0.12 * t * (1 - t), atol=1e-5)
    assert flat[top, 1].max() == pytest.approx(0.13, abs=2e-4)


def test_shirt_pattern_stitches_pair_equal_counts_and_panels_are_groups():
    mesh, stitches = load_pattern(SHIRT, 0.04)
    spec = json.loads(SHIRT.read_text())
    assert set(spec["pattern"]["panels"]) <= set(mesh.groups)
    assert len(stitches) == len(spec["pattern"]["stitches"]) == 18
    for (name, pairs), s in zip(stitches, spec["pattern"]["stitches"], strict=True):
        a, b = (f"{e['panel']}.{e['edge']}" for e in s)
        assert name == f"{a}-{b}"
        assert set(pairs[:, 0]) == set(mesh.groups[a]) and set(pairs[:, 1]) == set(mesh.groups[b])
    # the front and back sleeve panels lie in parallel planes 30 cm apart: their stitches,
    # paired end to start, join vertices straight across
    sleeve = dict(stitches)["left_sleeve_f.0-left_sleeve_b.5"]
    gap = np.linalg.norm(mesh.vertices[sleeve[:, 0]] - mesh.vertices[sleeve[:, 1]], axis=1)
    np.testing.assert_allclose(gap, 0.30, atol=1e-9)


def test_bad_patterns(tmp_path):
    bad = _spec(tmp_path, stitches=[[{"panel": "a", "edge": 7}, {"panel": "b", "edge": 1}]])
    with pytest.raises(MeshError, match="names a edge 7"):
        load_pattern(bad, 0.02)
    cfg = tmp_path / "shot.yaml"
    cfg.write_text("""\
shot: bad
frames: {start: 1, end: 2}
garments:
  - name: g
    pattern: {path: p.json, edge_length: 0.02}
    material: cotton
""")
    with pytest.raises(ConfigError) as info:
        build_scene(load_config(cfg), str(cfg))
    assert info.value.key_path == "garments.0.pattern.path" and info.value.line == 5
    (tmp_path / "p.json").write_text("{}")
    with pytest.raises(ConfigError, match="not a GarmentCode pattern"):
        build_scene(load_config(cfg), str(cfg))
