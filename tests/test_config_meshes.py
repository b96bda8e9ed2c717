"""The config reads no mesh; the scene builder reads each mesh file once and reports what
only the mesh can tell (it loads, its pins fit) at the config's file, line and key path; grid
pins are selected on the simulation's own grid layout."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from models import edit_line, write_config
from test_layers import _graph

import pipeline.io.meshes as mesh_io
from pipeline.cli import main
from pipeline.config import ConfigError, GridConfig, PinConfig, ShotConfig, load_config
from pipeline.run.batch import ShotJob, run_job
from pipeline.scene.build import build_scene

REPO = Path(__file__).resolve().parents[1]

# Line numbers below refer to this text (line 1 = "shot: meshes").
SHOT = """\
shot: meshes
fps: 24
frames: {start: 1, end: 2}
garments:
  - name: cape
    mesh: {path: two_quads.obj}
    material: {vertex_mass: 0.01, springs: {structural: {stiffness: 100.0}}}
    pins:
      - indices: [0, 2]
      - box: {min: [-0.1, 0.9, -0.1], max: [0.1, 1.1, 0.1]}
  - name: sheet
    grid: {size: [1.0, 1.0], resolution: [3, 3], origin: [0, 0, 1]}
    material: {vertex_mass: 0.01, springs: {structural: {stiffness: 100.0}}}
    pins:
      - edge: y_max
colliders:
  - {name: floor, type: mesh, path: two_quads.obj, scale: 2.0}
  - {name: step, type: mesh, path: two_quads.obj, scale: 2.0}
outputs: [npz]
"""


def write(folder: Path, text: str = SHOT, name: str = "shot.yaml") -> Path:
    """The mesh shot (or ``text``) written beside the quad mesh fixture."""
    return write_config(folder, text, name)


def build_error(path: Path, overrides=()) -> ConfigError:
    cfg = load_config(path, overrides)   # valid as a config: only the mesh can tell
    with pytest.raises(ConfigError) as info:
        build_scene(cfg, str(path))
    return info.value


# --------------------------------------------------------------------------- read once
def test_each_mesh_file_is_read_once_per_build(tmp_path, monkeypatch):
    reads: Counter = Counter()
    read_file = mesh_io._read_meshio   # where the file's bytes are read, whoever asks

    def counting(path):
        reads[Path(path).name] += 1
        return read_file(path)

    monkeypatch.setattr(mesh_io, "_read_meshio", counting)
    path = write(tmp_path)
    cfg = load_config(path)
    assert reads == {}                  # validation reads no mesh
    scene = build_scene(cfg, str(path))
    # the garment (scale 1) once; both colliders name it at scale 2: one more read
    assert reads == {"two_quads.obj": 2}
    assert [c.name for c in scene.colliders] == ["floor", "step"]
    np.testing.assert_array_equal(scene.colliders[0].vertices[5], [4.0, 2.0, 0.0])
    assert scene.garments[0].mesh.n_vertices == 6
    build_scene(cfg, str(path))
    assert reads == {"two_quads.obj": 4}   # once per build, nothing kept between builds


def test_config_package_imports_no_mesh_reader(tmp_path):
    # Statically, counting imports inside functions ...
    graph = _graph()
    config_modules = [name for name in graph if name.split(".")[:2] == ["pipeline", "config"]]
    assert "pipeline.config.loader" in config_modules
    assert not [m for m in config_modules if "pipeline.io.meshes" in graph[m]]
    assert "pipeline.io.meshes" in graph["pipeline.scene.mesh_files"]   # the check sees it
    # ... and in a fresh interpreter loading a config with mesh garments and colliders.
    path = write(tmp_path)
    code = (f"import json, sys; sys.path.insert(0, {str(REPO)!r})\n"
            "from pipeline.config import load_config\n"
            f"load_config({str(path)!r})\n"
            "print(json.dumps(sorted(m for m in sys.modules if m in "
            "('pipeline.io.meshes', 'meshio', 'pxr') or m.startswith('pipeline.scene'))))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == []


# --------------------------------------------------------------------------- located errors
@pytest.mark.parametrize("line, new, line_wanted, key_path, fragment", [
    (9, "- indices: [0, 6]", 9, "garments.0.pins.0.indices.1",
     "vertex index 6 out of range: the garment has 6 vertices (0..5)"),
    (10, "- box: {min: [5, 5, 5], max: [6, 6, 6]}", 10, "garments.0.pins.1.box",
     "box [5.0, 5.0, 5.0]..[6.0, 6.0, 6.0] m contains no vertex of the garment"),
    (10, "- corner: [x_min, y_max]", 10, "garments.0.pins.1.corner",
     "corner pins need a grid garment; use indices or box"),
])
def test_mesh_pin_errors_name_file_line_and_key_path(tmp_path, line, new, line_wanted,
                                                     key_path, fragment):
    path = write(tmp_path, edit_line(SHOT, line, new))
    err = build_error(path)
    assert (err.file, err.line, err.key_path, err.from_override) == (
        str(path), line_wanted, key_path, False)
    assert err.message == fragment
    assert str(err) == f"{path}:{line_wanted}: {key_path}: {fragment}"


def test_mesh_problems_of_all_garments_come_together(tmp_path):
    text = edit_line(edit_line(SHOT, 9, "- indices: [7]"), 5, "- name: cape")
    text = text.replace("    pins:\n      - edge: y_max\n", "")
    text = text.replace("  - name: sheet\n    grid: {size: [1.0, 1.0], resolution: [3, 3], "
                        "origin: [0, 0, 1]}\n",
                        "  - name: sheet\n    mesh: {path: broken.obj}\n")
    (tmp_path / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 3\n")
    err = build_error(write(tmp_path, text))
    assert [(e.line, e.key_path) for e in err.errors] == [
        (9, "garments.0.pins.0.indices.0"), (12, "garments.1.mesh.path")]
    assert "face vertex index out of range" in err.errors[1].message


def test_override_gives_no_line(tmp_path):
    path = write(tmp_path)
    err = build_error(path, ["garments.0.pins.0.indices=[9]"])
    assert (err.line, err.key_path, err.from_override) == (None, "garments.0.pins.0.indices.0",
                                                           True)
    assert str(err).endswith("(from --set)")


def test_mesh_collider_that_does_not_load(tmp_path):
    (tmp_path / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 3\n")
    err = build_error(write(tmp_path, edit_line(SHOT, 18, "- {name: step, type: mesh, path: "
                                           "broken.obj}")))
    assert (err.line, err.key_path) == (18, "colliders.1.path")
    assert "out of range" in err.message


def test_config_built_in_code_names_the_given_source(tmp_path):
    cfg = load_config(write(tmp_path, edit_line(SHOT, 9, "- indices: [6]")))
    bare = ShotConfig.model_validate(json.loads(cfg.model_dump_json()))
    assert bare == cfg                  # where the values came from is not part of the config
    with pytest.raises(ConfigError) as info:
        build_scene(bare, "in-code")
    assert (info.value.file, info.value.line, info.value.key_path) == (
        "in-code", None, "garments.0.pins.0.indices.0")


def test_validate_run_and_batch_report_mesh_problems_before_simulating(tmp_path):
    good = write(tmp_path, SHOT.replace("shot: meshes", "shot: good"), "good.yaml")
    bad = write(tmp_path, edit_line(SHOT, 9, "- indices: [0, 6]"), "bad.yaml")
    want = f"{bad}:9: garments.0.pins.0.indices.1: vertex index 6 out of range"
    r = CliRunner().invoke(main, ["validate", str(bad)])
    assert r.exit_code == 2 and want in r.output, r.output
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["run", str(good), str(bad), "--out", str(out), "-q"])
    assert r.exit_code == 2 and want in r.output, r.output
    assert not out.exists()             # the good shot first did not run either
    res = run_job(ShotJob(0, str(bad), (), str(out)))
    assert res.status == "invalid" and want in res.message
    assert not out.exists()


# --------------------------------------------------------------------------- grid layout
def _selection(grid: dict, pin: dict) -> list[int]:
    return PinConfig(**pin).vertex_indices(GridConfig(**grid).rest_mesh()).tolist()


CORNERS_EDGES = [{"corner": (a, b)} for a in ("x_min", "x_max") for b in ("y_min", "y_max")] \
    + [{"edge": e} for e in ("x_min", "x_max", "y_min", "y_max")]

# Recorded from the selection before the grid was laid out in solvers.mesh only.
GRID_CASES = [
    (dict(size=(1.0, 2.0), resolution=(4, 3), origin=(0.1, -0.2, 1.0), plane="xz"),
     [[0], [8], [3], [11], [0, 4, 8], [3, 7, 11], [0, 1, 2, 3], [8, 9, 10, 11]],
     [((0.1 + 1 / 3, -1.0, 1.0), (1.1, 1.0, 2.0), [1, 2, 3, 5, 6, 7]),
      ((0.0, -0.2, 3.0), (2.0, -0.2, 3.0), [8, 9, 10, 11])]),
    (dict(size=(0.7, 0.3), resolution=(5, 4), origin=(0.0, 0.0, 0.0), plane="xy"),
     [[0], [15], [4], [19], [0, 5, 10, 15], [4, 9, 14, 19], [0, 1, 2, 3, 4],
      [15, 16, 17, 18, 19]],
     [((0.175, 0.1, 0.0), (0.35, 0.2, 0.0), [6, 7, 11, 12]),
      ((0.0, 0.0, -1.0), (0.0, 0.3, 1.0), [0, 5, 10, 15])]),
    (dict(size=(1.0, 1.0), resolution=(3, 6), origin=(0.5, 0.0, 0.0), plane="yz"),
     [[0], [15], [2], [17], [0, 3, 6, 9, 12, 15], [2, 5, 8, 11, 14, 17], [0, 1, 2],
      [15, 16, 17]],
     [((0.5, 0.5, 0.2), (0.5, 1.0, 0.6), [4, 5, 7, 8, 10, 11]),
      ((0.0, 0.0, 0.0), (1.0, 1.0, 0.0), [0, 1, 2])]),
]


@pytest.mark.parametrize("grid, corners_edges, boxes", GRID_CASES,
                         ids=[c[0]["plane"] for c in GRID_CASES])
def test_grid_pin_selections_by_index(grid, corners_edges, boxes):
    nx, ny = grid["resolution"]
    n = nx * ny
    for pin, want in zip(CORNERS_EDGES, corners_edges, strict=True):
        assert _selection(grid, pin) == want, pin
    # the same from the index rule k = j * nx + i alone
    assert corners_edges[4] == list(range(0, n, nx))             # x_min: i = 0
    assert corners_edges[5] == list(range(nx - 1, n, nx))        # x_max: i = nx - 1
    assert corners_edges[6] == list(range(nx))                   # y_min: j = 0
    assert corners_edges[7] == list(range(n - nx, n))            # y_max: j = ny - 1
    # box faces exactly on a row or column still select it (BOX_TOLERANCE)
    for lo, hi, want in boxes:
        assert _selection(grid, {"box": {"min": lo, "max": hi}}) == want


def test_scene_pins_are_the_validated_selection(tmp_path):
    scene = build_scene(load_config(write(tmp_path)))
    cape, sheet = scene.garments
    assert cape.pinned.tolist() == [0, 2, 3]     # indices [0, 2] and the box around (0, 1, 0)
    assert sheet.pinned.tolist() == [6, 7, 8]    # y_max of the 3 x 3 grid
    assert scene.model.pins.indices.tolist() == [0, 2, 3, 12, 13, 14]


def test_up_axis_is_read_in_either_case():
    """'y' as Blender's and Maya's menus write it is Y (it was refused); 'x' is still no up
    axis."""
    from pipeline.config import ConfigError, load_config

    path = Path(__file__).parent.parent / "configs" / "character_turn.yaml"
    cfg = load_config(path, ["garments.0.mesh.up_axis=y"])
    assert cfg.garments[0].mesh.up_axis == "Y"
    with pytest.raises(ConfigError, match="garments.0.mesh.up_axis"):
        load_config(path, ["garments.0.mesh.up_axis=x"])
