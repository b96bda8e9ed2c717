"""Shot config parsing: typed values, located errors, overrides, presets, schema, meshes."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import yaml
from jsonschema import Draft202012Validator
from models import DATA, edit_line, write_config

from pipeline.config import (
    ConfigError,
    GarmentConfig,
    ShotConfig,
    config_hash,
    config_schema,
    dump_config,
    load_config,
)
from pipeline.config.curves import make_translation, make_wind
from pipeline.config.presets import PRESETS
from pipeline.config.schema import INTEGRATOR_MODELS
from pipeline.io.meshes import MeshError, load_mesh
from pipeline.scene.build import build_scene
from solvers.integrators import INTEGRATORS

# Line numbers below refer to this text (line 1 = "shot: test_shot").
BASE = """\
shot: test_shot
fps: 24
frames: {start: 1, end: 48}
garments:
  - name: sheet
    grid: {size: [1.0, 1.0], resolution: [3, 3], origin: [0, 0, 1]}
    material:
      mass: 0.2
      springs:
        structural: {stiffness: 500.0, damping: 0.1}
        bend: {stiffness: 5.0}
    pins:
      - indices: [0, 2]
"""

FULL = """\
shot: hanging_sheet
fps: 30
frames: {start: 1, end: 120}
substeps: 4
gravity: [0, 0, -9.8]
air_drag: 0.05
integrator:
  name: implicit_euler_newton
  linear_solver: cg
  tolerance: 1e-8
  max_iterations: 200
  newton_tolerance: 1.0e-5
  max_newton_iterations: 8
monitor: {max_strain: 0.5, max_speed: 40.0}
garments:
  - name: sheet
    grid: {size: [1.0, 2.0], resolution: [5, 3], origin: [0, 0, 1], plane: xz}
    material:
      density: 0.18
      springs:
        structural: {stiffness: 1000.0, damping: 0.5}
        shear: false
        bend: {stiffness: 10.0}
    pins:
      - corner: [x_min, y_max]
      - edge: y_max
        motion:
          translate: {keys: [[1, [0, 0, 0]], [31, [0.3, 0, 0]]], interpolation: linear}
      - box: {min: [-0.1, -0.1, 0.9], max: [0.3, 0.1, 1.1]}
  - name: cape
    mesh: {path: two_quads.obj, scale: 0.5}
    material: {preset: denim, moduli: {bend: 2.0e-4}}
    pins:
      - indices: [5]
wind:
  direction: [0, 2, 0]
  speed: {keys: [[1, 0.0], [25, 8.0], [121, 3.0]], interpolation: smooth}
  gusts: {amplitude: 2.0, period: 1.5, seed: 7}
  drag: 0.7
outputs: [npz, usd, pc2, rerun]
"""


def error_of(path: Path, overrides=()) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_config(path, overrides)
    return info.value


def build_error_of(path: Path) -> ConfigError:
    """The error of a config that validates but whose mesh the scene builder rejects."""
    cfg = load_config(path)
    with pytest.raises(ConfigError) as info:
        build_scene(cfg, str(path))
    return info.value


# --------------------------------------------------------------------------- valid configs
def test_full_config_round_trips_to_typed_objects(tmp_path):
    cfg = load_config(write_config(tmp_path, FULL))
    assert isinstance(cfg, ShotConfig)
    assert cfg.shot == "hanging_sheet"
    assert cfg.fps == 30.0 and cfg.substeps == 4
    assert cfg.dt == pytest.approx(1.0 / 120.0)  # s = 1 / (fps * substeps)
    assert (cfg.frames.start, cfg.frames.end, cfg.frames.count) == (1, 120, 120)
    assert cfg.gravity == (0.0, 0.0, -9.8)
    assert cfg.air_drag == 0.05
    it = cfg.integrator
    assert (it.name, it.linear_solver, it.tolerance, it.max_iterations) == (
        "implicit_euler_newton", "cg", 1e-8, 200)
    assert (it.newton_tolerance, it.max_newton_iterations, it.strain_limit) == (1e-5, 8, 0.1)
    assert not hasattr(it, "iterations")   # projective's option is not Newton's
    assert (cfg.monitor.max_strain, cfg.monitor.max_speed) == (0.5, 40.0)
    assert cfg.outputs == ("npz", "usd", "pc2", "rerun")
    assert cfg.colliders == ()

    sheet, cape = cfg.garments
    assert isinstance(sheet, GarmentConfig) and sheet.mesh is None
    assert sheet.grid.size == (1.0, 2.0) and sheet.grid.resolution == (5, 3)
    assert sheet.grid.plane == "xz" and sheet.grid.vertex_count == 15
    m = sheet.material
    assert (m.model, m.density, m.mass, m.vertex_mass, m.moduli) == (
        "springs", 0.18, None, None, None)
    assert m.springs.structural.stiffness == 1000.0 and m.springs.structural.damping == 0.5
    assert m.springs.shear is None  # `false` switches a set off
    assert m.springs.bend.stiffness == 10.0 and m.springs.bend.damping == 0.0

    # Grid vertex (i, j) is row j*nx + i at origin + i*dx*x + j*dz*z (plane xz).
    mesh = sheet.grid.rest_mesh()
    rest = mesh.rest
    assert rest.shape == (15, 3)
    np.testing.assert_allclose(rest[0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(rest[1], [0.25, 0.0, 1.0])
    np.testing.assert_allclose(rest[5], [0.0, 0.0, 2.0])
    np.testing.assert_allclose(rest[14], [1.0, 0.0, 3.0])
    corner, edge, box = sheet.pins
    # 'y' is the grid's second axis, here world z: y_max is the top row (j = 2).
    assert corner.vertex_indices(mesh).tolist() == [10]
    assert edge.vertex_indices(mesh).tolist() == [10, 11, 12, 13, 14]
    assert box.vertex_indices(mesh).tolist() == [0, 1]
    motion = make_translation(edge.motion, cfg.frames.start, cfg.fps)
    # Linear key from 0 at frame 1 to 0.3 m at frame 31, i.e. 1 s at 30 fps: 0.3 m/s.
    np.testing.assert_allclose(motion(0.5), [0.15, 0.0, 0.0])
    np.testing.assert_allclose(motion.velocity(0.5), [0.3, 0.0, 0.0])

    assert cape.grid is None
    assert cape.mesh.path == (tmp_path / "two_quads.obj").resolve()  # relative to the config
    assert cape.mesh.scale == 0.5 and cape.mesh.prim is None
    denim = PRESETS["denim"]
    assert cape.material.preset == "denim" and cape.material.density == denim.density
    assert cape.material.moduli.bend == 2.0e-4  # merged over the preset
    assert cape.material.moduli.stretch == denim.stretch
    assert cape.pins[0].indices == (5,)

    wind = make_wind(cfg)
    assert cfg.wind.drag == 0.7 and cfg.wind.gusts.seed == 7
    # Frame 25 (t = 24/30 s) is the speed key 8 m/s; direction is normalised.
    v = wind.velocity(24 / 30)
    gust = cfg.wind.gusts(24 / 30)
    np.testing.assert_allclose(v, [0.0, 8.0 + gust, 0.0])


def test_defaults(tmp_path):
    cfg = load_config(write_config(tmp_path, BASE))
    assert cfg.fps == 24.0 and cfg.substeps == 1 and cfg.air_drag == 0.0
    assert cfg.gravity == (0.0, 0.0, -9.81)
    assert cfg.integrator.name == "backward_euler" and cfg.integrator.linear_solver == "auto"
    assert cfg.monitor.max_strain == 1.0 and cfg.monitor.max_speed == 100.0
    assert cfg.outputs == ("npz",) and cfg.wind is None and make_wind(cfg) is None
    assert cfg.garments[0].grid.plane == "xy" and cfg.garments[0].material.springs.shear is None


def test_models_are_frozen(tmp_path):
    cfg = load_config(write_config(tmp_path, BASE))
    with pytest.raises(Exception, match="frozen"):
        cfg.fps = 30.0
    with pytest.raises(Exception, match="frozen"):
        cfg.garments[0].material.mass = 1.0


def test_dump_and_hash(tmp_path):
    cfg = load_config(write_config(tmp_path, FULL))
    dumped = dump_config(cfg)
    assert dumped["garments"][1]["mesh"]["path"] == str((tmp_path / "two_quads.obj").resolve())
    assert ShotConfig.model_validate(dumped, context={"base_dir": tmp_path}) == cfg
    h = config_hash(cfg)
    assert len(h) == 64 and h == config_hash(load_config(write_config(tmp_path, FULL)))
    assert h != config_hash(load_config(write_config(tmp_path, FULL), ["wind.drag=0.71"]))
    # The hash follows the mesh's content, not its location.
    other = tmp_path / "elsewhere"
    other.mkdir()
    assert config_hash(load_config(write_config(other, FULL))) == h


def test_hash_follows_collider_files_not_their_location(tmp_path):
    # a golden recorded in one checkout must not read "config changed" in another
    text = FULL + "colliders: [{name: body, type: mesh, path: two_quads.obj}]\n"
    h = config_hash(load_config(write_config(tmp_path, text)))
    other = tmp_path / "elsewhere"
    other.mkdir()
    assert config_hash(load_config(write_config(other, text))) == h
    with open(other / "two_quads.obj", "a") as fh:
        fh.write("# edited\n")
    assert config_hash(load_config(other / "shot.yaml")) != h


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_resolve(tmp_path, name):
    text = BASE.replace(
        "    material:\n      mass: 0.2\n      springs:\n"
        "        structural: {stiffness: 500.0, damping: 0.1}\n        bend: {stiffness: 5.0}\n",
        f"    material: {name}\n")
    m = load_config(write_config(tmp_path, text)).garments[0].material
    p = PRESETS[name]
    assert m.preset == name and m.springs is None
    assert (m.density, m.moduli.stretch, m.moduli.shear, m.moduli.bend, m.moduli.damping) == (
        p.density, p.stretch, p.shear, p.bend, p.damping)


def test_preset_numbers_are_plausible():
    # Areal densities from the module docstring's ranges (kg/m^2).
    ranges = {"silk": (0.05, 0.08), "cotton": (0.15, 0.25), "denim": (0.3, 0.45),
              "leather": (0.6, 1.2), "rubber": (0.9, 1.1)}
    for name, (lo, hi) in ranges.items():
        assert lo <= PRESETS[name].density <= hi
    # Stiffer fabrics bend harder: silk < cotton < denim < leather (N m).
    bends = [PRESETS[n].bend for n in ("silk", "cotton", "denim", "leather")]
    assert bends == sorted(bends)


# --------------------------------------------------------------------------- rejected configs
REJECTED = [
    # (description, line to edit, new text, expected line, key path, message fragment)
    ("unknown key", 11, "bend: {stifness: 5.0}", 11,
     "garments.0.material.springs.bend.stifness", "unknown key 'stifness' (did you mean "
     "'stiffness'?)"),
    ("negative mass", 8, "mass: -0.2", 8, "garments.0.material.mass", "greater than 0"),
    ("zero stiffness", 10, "structural: {stiffness: 0.0}", 10,
     "garments.0.material.springs.structural.stiffness", "greater than 0"),
    ("negative damping", 10, "structural: {stiffness: 1.0, damping: -0.1}", 10,
     "garments.0.material.springs.structural.damping", "greater than or equal to 0"),
    ("fps 0", 2, "fps: 0", 2, "fps", "greater than 0"),
    ("empty frame range", 3, "frames: {start: 10, end: 10}", 3, "frames.end",
     "must be greater than start"),
    ("zero-size grid", 6, "grid: {size: [0.0, 1.0], resolution: [3, 3]}", 6,
     "garments.0.grid.size.0", "greater than 0"),
    ("resolution < 2", 6, "grid: {size: [1.0, 1.0], resolution: [3, 1]}", 6,
     "garments.0.grid.resolution.1", "greater than or equal to 2"),
    ("pin index out of range", 13, "- indices: [0, 9]", 13, "garments.0.pins.0.indices.1",
     "vertex index 9 out of range"),
    ("NaN", 2, "fps: .nan", 2, "fps", "non-finite"),
    ("inf", 6, "grid: {size: [1.0, .inf], resolution: [3, 3]}", 6, "garments.0.grid.size.1",
     "non-finite"),
    ("missing mesh file", 6, "mesh: {path: missing.obj}", 6, "garments.0.mesh.path",
     "mesh file not found"),
    ("bad garment name", 5, "- name: my sheet", 5, "garments.0.name", "a name is letters, digits"),
    ("bool is not a number", 2, "fps: true", 2, "fps", "valid number"),
    ("output format", 1, "shot: s\noutputs: [npz, mp4]", 2, "outputs.1", "'npz'"),
    ("duplicate output", 1, "shot: s\noutputs: [npz, usd, npz]", 2, "outputs.2",
     "duplicate output 'npz'"),
    ("collider without type", 1, "shot: s\ncolliders: [{sphere: 1}]", 2, "colliders.0",
     "discriminator 'type'"),
    ("collider unknown key", 1, "shot: s\ncolliders: [{name: b, type: box, center: [0, 0, 0],"
     " size: [1, 1, 1], sise: 1}]", 2, "colliders.0.sise", "did you mean 'size'?"),
    ("no pin selector", 13, "- motion: {translate: [0, 0, 1]}", 13, "garments.0.pins.0",
     "exactly one of corner, edge, indices, box"),
    ("duplicate yaml key", 2, "fps: 24\nfps: 25", 3, "fps", "duplicate key 'fps'"),
    ("unknown top-level key", 2, "fsp: 24", 2, "fsp", "did you mean 'fps'?"),
    ("integrator option typo", 1, "shot: s\nintegrator:\n  name: projective\n"
     "  iteration: 4", 4, "integrator.iteration",
     "unknown key 'iteration' for projective (did you mean 'iterations'?)"),
    ("another method's option", 1, "shot: s\nintegrator:\n  name: projective\n"
     "  tolerance: 1.0e-3", 4, "integrator.tolerance",
     "unknown key 'tolerance' for projective (valid keys: name, iterations, "
     "min_relative_decrease, acceleration, compiled, strain_limit)"),
    ("explicit method with a solver option", 1, "shot: s\nintegrator: {name: rk4, "
     "strain_limit: 0.1}", 2, "integrator.strain_limit",
     "unknown key 'strain_limit' for rk4 (valid keys: name)"),
    ("default method's options", 1, "shot: s\nintegrator: {max_newton_iterations: 8}", 2,
     "integrator.max_newton_iterations", "unknown key 'max_newton_iterations' for "
     "backward_euler"),
    ("integrator option value", 1, "shot: s\nintegrator: {name: projective, acceleration: "
     "anderson}", 2, "integrator.acceleration", "'lbfgs', 'chebyshev' or 'none'"),
]


@pytest.mark.parametrize("case", REJECTED, ids=[c[0] for c in REJECTED])
def test_rejected_with_file_line_and_key_path(tmp_path, case):
    _, line, new, want_line, key_path, fragment = case
    path = write_config(tmp_path, edit_line(BASE, line, new))
    err = error_of(path)
    matching = [e for e in err.errors if e.key_path == key_path]
    assert matching, str(err)
    assert matching[0].line == want_line and fragment in matching[0].message, str(err)
    assert f"shot.yaml:{want_line}: {key_path}: " in str(err)
    assert str(path) in str(err)


def test_unknown_preset_suggests(tmp_path):
    text = BASE.split("    material:")[0] + "    material: cottn\n"
    err = error_of(write_config(tmp_path, text))
    assert (err.key_path, err.line) == ("garments.0.material", 7)
    assert "unknown material preset 'cottn' (did you mean 'cotton'?)" in str(err)
    err = error_of(write_config(tmp_path, text.replace("cottn", "{preset: dennim, mass: 1.0}")))
    assert (err.key_path, err.line) == ("garments.0.material.preset", 7)
    assert "did you mean 'denim'?" in err.message


def test_unknown_integrator_suggests(tmp_path):
    err = error_of(write_config(tmp_path, BASE + "integrator:\n  name: backward_eular\n"))
    assert err.key_path == "integrator.name" and err.line == 15
    assert "unknown integrator 'backward_eular' (did you mean 'backward_euler'?)" in str(err)


def test_integrator_options_are_the_methods_own(tmp_path):
    path = write_config(tmp_path, BASE + "integrator:\n  name: projective\n  iterations: 20\n")
    it = load_config(path).integrator
    assert (it.name, it.iterations, it.min_relative_decrease, it.strain_limit) == (
        "projective", 20, 0.0, 0.0)
    assert it.options() == {"iterations": 20, "min_relative_decrease": 0.0,
                            "acceleration": "lbfgs", "compiled": None, "strain_limit": 0.0}
    assert it.given_options() == {"iterations": 20}
    # the linear solver's tolerance is not projective's stopping rule
    err = error_of(path, ["integrator.tolerance=1e-3"])
    assert (err.key_path, err.line, err.from_override) == ("integrator.tolerance", None, True)
    assert err.message == ("unknown key 'tolerance' for projective (valid keys: name, "
                           "iterations, min_relative_decrease, acceleration, compiled, "
                           "strain_limit)")
    cfg = load_config(path, ["integrator.min_relative_decrease=1e-6"])
    assert cfg.integrator.min_relative_decrease == 1e-6
    # without a name the section is the default method's
    it = load_config(write_config(tmp_path, BASE + "integrator: {tolerance: 1.0e-8}\n")).integrator
    assert (it.name, it.tolerance, it.strain_limit) == ("backward_euler", 1e-8, 0.1)


def test_integrator_models_are_made_from_the_declarations():
    assert set(INTEGRATOR_MODELS) == set(INTEGRATORS)
    for name, model in INTEGRATOR_MODELS.items():
        declared = INTEGRATORS[name].options
        # and the error tolerance of substeps: auto, for the methods it can control
        control = ["error_tolerance"] if INTEGRATORS[name].error_control is not None else []
        assert list(model.model_fields) == ["name", *control, *declared]
        section = model(name=name)
        assert section.options() == {k: o.default for k, o in declared.items()}


def test_scene_makes_the_integrator_with_the_validated_options(tmp_path):
    text = BASE + "integrator: {name: projective, iterations: 3, strain_limit: 0.2}\n"
    scene = build_scene(load_config(write_config(tmp_path, text)))
    integ = scene.make_integrator()
    assert type(integ).name == "projective" and integ.opts["iterations"] == 3
    assert integ.limiter is not None and integ.limiter.limit == 0.2
    integ = build_scene(load_config(write_config(tmp_path, BASE))).make_integrator()
    assert integ.opts == {"linear_solver": "auto", "tolerance": 1e-6, "max_iterations": 1000,
                          "strain_limit": 0.1}


def test_yaml_syntax_error_has_line(tmp_path):
    text = edit_line(BASE, 3, "frames: {start: 1, end: 48")
    err = error_of(write_config(tmp_path, text))
    assert err.key_path == "" and "YAML syntax error" in err.message
    assert err.line in (3, 4)  # the flow mapping is reported where the parser gives up
    assert str(err).startswith(f"{tmp_path / 'shot.yaml'}:{err.line}: YAML syntax error")


def test_grid_and_mesh_both_given(tmp_path):
    text = edit_line(BASE, 6, "grid: {size: [1.0, 1.0], resolution: [3, 3]}\n"
                "    mesh: {path: two_quads.obj}")
    err = error_of(write_config(tmp_path, text))
    assert (err.key_path, err.line) == ("garments.0.mesh", 7)
    assert "exactly one of grid, mesh, pattern (got grid, mesh)" in err.message


def test_several_errors_are_collected(tmp_path):
    text = edit_line(edit_line(BASE, 2, "fps: -1"), 8, "mass: 0")
    err = error_of(write_config(tmp_path, text))
    assert [(e.line, e.key_path) for e in err.errors] == [
        (2, "fps"), (8, "garments.0.material.mass")]
    assert len(str(err).splitlines()) == 2
    clone = pickle.loads(pickle.dumps(err))  # errors cross dask worker boundaries
    assert str(clone) == str(err)


def test_duplicate_garment_names(tmp_path):
    second = BASE.split("garments:\n")[1]
    err = error_of(write_config(tmp_path, BASE + second))
    assert (err.key_path, err.line) == ("garments.1.name", 14)
    assert "duplicate garment name 'sheet' (also garments.0)" in err.message


def test_material_needs_exactly_one_mass(tmp_path):
    err = error_of(write_config(tmp_path, edit_line(BASE, 8, "mass: 0.2\n      density: 0.1")))
    assert (err.key_path, err.line) == ("garments.0.material", 7)
    assert "exactly one of mass" in err.message and "got mass, density" in err.message


def test_wind_direction_must_be_nonzero(tmp_path):
    err = error_of(write_config(tmp_path, BASE + "wind: {direction: [0, 0, 0], speed: 3.0}\n"))
    assert (err.key_path, err.line) == ("wind.direction", 14) and "nonzero" in err.message
    opposite = "wind:\n  direction: {keys: [[1, [1, 0, 0]], [9, [-2, 0, 0]]]}\n  speed: 1.0\n"
    err = error_of(write_config(tmp_path, BASE + opposite))
    assert err.key_path == "wind.direction" and "passes through zero" in err.message


def test_mesh_pins_checked_after_loading(tmp_path):
    # The scene builder checks mesh pins against the mesh it reads, at the config's lines.
    text = edit_line(BASE, 6, "mesh: {path: two_quads.obj}")
    path = write_config(tmp_path, text)
    build_scene(load_config(path), str(path))  # indices 0 and 2 exist among the 6 vertices
    err = build_error_of(write_config(tmp_path, edit_line(text, 13, "- indices: [1, 6]")))
    assert (err.key_path, err.line) == ("garments.0.pins.0.indices.1", 13)
    assert "out of range" in err.message and "6 vertices" in err.message
    err = build_error_of(write_config(tmp_path, edit_line(text, 13, "- edge: x_min")))
    assert err.key_path == "garments.0.pins.0.edge" and "need a grid" in err.message
    box = "- box: {min: [5, 5, 5], max: [6, 6, 6]}"
    err = build_error_of(write_config(tmp_path, edit_line(text, 13, box)))
    assert err.key_path == "garments.0.pins.0.box" and "contains no vertex" in err.message


def test_unreadable_mesh_becomes_config_error(tmp_path):
    (tmp_path / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 3\n")
    err = build_error_of(write_config(tmp_path, edit_line(BASE, 6, "mesh: {path: broken.obj}")))
    assert (err.key_path, err.line) == ("garments.0.mesh.path", 6)
    assert "out of range" in err.message


def test_missing_config_file(tmp_path):
    err = error_of(tmp_path / "nope.yaml")
    assert "config file not found" in str(err) and "nope.yaml" in str(err)


# --------------------------------------------------------------------------- --set overrides
def test_override_nested_mapping_and_new_keys(tmp_path):
    path = write_config(tmp_path, BASE)
    cfg = load_config(path, ["integrator.tolerance=1e-9", "monitor.max_speed=50",
                             "garments.0.material.springs.structural.stiffness=800"])
    assert cfg.integrator.tolerance == 1e-9  # `integrator` was absent: created
    assert cfg.monitor.max_speed == 50.0
    assert cfg.garments[0].material.springs.structural.stiffness == 800.0


def test_override_list_index(tmp_path):
    cfg = load_config(write_config(tmp_path, BASE), ["garments.0.grid.resolution=[65,65]",
                                              "garments.0.pins.0.indices.1=4224"])
    assert cfg.garments[0].grid.resolution == (65, 65)
    assert cfg.garments[0].pins[0].indices == (0, 4224)


def test_override_errors_are_marked(tmp_path):
    path = write_config(tmp_path, BASE)
    err = error_of(path, ["fps=0"])
    assert (err.key_path, err.line, err.from_override) == ("fps", None, True)
    assert str(err) == f"{path}: fps: Input should be greater than 0 (got 0) (from --set)"
    # A new mapping created by an override is validated like everything else.
    err = error_of(path, ["wind.drag=0.7"])
    assert {e.key_path for e in err.errors} == {"wind.direction", "wind.speed"}
    assert all(e.from_override and e.line is None for e in err.errors)
    err = error_of(path, ["integrator.tolerence=1e-8"])
    assert "did you mean 'tolerance'?" in str(err) and "(from --set)" in str(err)


def test_a_union_key_is_one_error_at_the_key_itself(tmp_path):
    """``substeps`` is an int >= 1 or 'auto': a bad value is one error at ``substeps`` saying
    both, not one per union member at ``substeps.constrained-int`` and
    ``substeps.literal['auto']`` (pydantic's names, not keys)."""
    err = error_of(write_config(tmp_path, BASE), ["substeps=-3"])
    assert [e.key_path for e in err.errors] == ["substeps"], str(err)
    assert err.message == ("Input should be greater than or equal to 1, or input should be "
                           "'auto' (got -3)")
    # 'auto' or a bool: one error at the key (pydantic's member tag there is a bare 'bool')
    err = error_of(write_config(tmp_path, BASE), ["preview.camera.follow=maybe"])
    assert [e.key_path for e in err.errors] == ["preview.camera.follow"], str(err)
    # an unknown key spelled like a type is still a key (the member names are only stripped
    # from type errors)
    for key in ("str", "int"):
        err = error_of(write_config(tmp_path, BASE), [f"{key}=1"])
        assert err.key_path == key and f"unknown key '{key}'" in err.message


@pytest.mark.parametrize("override, fragment", [
    ("fps", "expected key.path=value"),
    ("=3", "empty key"),
    ("garments..name=a", "empty key"),
    ("garments.first.name=a", "not an index"),
    ("garments.3.name=a", "index 3 out of range"),
    ("fps.x=3", "is a int, not a mapping or list"),
    ("fps=[1,", "not valid YAML"),
])
def test_malformed_overrides(tmp_path, override, fragment):
    err = error_of(write_config(tmp_path, BASE), [override])
    assert err.from_override and fragment in err.message and "bad override" in err.message


# --------------------------------------------------------------------------- schema + meshes
def test_schema_is_valid_json_schema_and_accepts_the_configs():
    schema = config_schema()
    Draft202012Validator.check_schema(schema)
    validator = Draft202012Validator(schema)
    for text in (BASE, FULL):
        errors = list(validator.iter_errors(yaml.safe_load(text.replace("1e-8", "1.0e-8"))))
        assert not errors, errors[0].message
    assert list(validator.iter_errors({"shot": "x", "frames": {"start": 1, "end": 2},
                                       "garments": [], "bogus": 1}))
    props = schema["properties"]
    assert "m/s^2" in props["gravity"]["description"]
    # the integrator section: one model per method, keyed on name, options with units
    tags = props["integrator"]["discriminator"]["mapping"]
    assert set(tags) == set(INTEGRATORS) | {"auto"}   # auto: the method substeps: auto picks
    projective = schema["$defs"]["ProjectiveOptions"]["properties"]
    assert set(projective) == {"name", *INTEGRATORS["projective"].options}
    stop = projective["min_relative_decrease"]
    assert stop["unit"] == "dimensionless" and stop["default"] == 0.0
    assert "fraction of the step's total decrease" in stop["description"]
    assert projective["strain_limit"]["default"] == 0.0
    newton = schema["$defs"]["ImplicitEulerNewtonOptions"]["properties"]
    assert newton["tolerance"]["unit"] == "dimensionless" and "iterations" not in newton
    assert newton["linear_solver"]["enum"] == ["auto", "direct", "cg", "pardiso"]
    assert schema["$defs"]["Rk4Options"]["properties"].keys() == {"name"}
    assert list(validator.iter_errors(yaml.safe_load(BASE + "integrator: {name: projective, "
                                                            "tolerance: 1.0e-6}\n")))
    assert "N/m" in schema["$defs"]["SpringSet"]["properties"]["stiffness"]["description"]


def test_obj_quads_are_kept(tmp_path):
    mesh = load_mesh(DATA / "two_quads.obj")
    assert mesh.vertices.shape == (6, 3) and mesh.vertices.dtype == np.float64
    assert mesh.quads.tolist() == [[0, 1, 4, 3], [1, 2, 5, 4]]
    assert mesh.triangles.tolist() == [[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]]
    assert mesh.triangles.dtype == np.int64
    np.testing.assert_allclose(mesh.uvs[4], [0.5, 1.0])
    scaled = load_mesh(DATA / "two_quads.obj", scale=2.0)
    np.testing.assert_allclose(scaled.vertices[5], [4.0, 2.0, 0.0])


def test_obj_ngon_fan_and_seam_uvs(tmp_path):
    path = tmp_path / "pentagon.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1.5 1 0\nv 0.5 1.5 0\nv -0.5 1 0\n"
                    "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0.5\nf 1/1 2/2 3/3 4/4 5/5\n")
    mesh = load_mesh(path)
    assert mesh.triangles.tolist() == [[0, 1, 2], [0, 2, 3], [0, 3, 4]]
    assert mesh.quads.shape == (0, 4) and mesh.uvs is not None
    seam = tmp_path / "seam.obj"  # vertex 2 carries two different UVs: no per-vertex UVs
    seam.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                    "vt 0.9 0.9\nf 1/1 2/2 3/3\nf 1/1 3/5 4/4\n")
    assert load_mesh(seam).uvs is None


def _signed_areas(mesh) -> np.ndarray:
    v, t = mesh.vertices, mesh.triangles
    return 0.5 * np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])[:, 2]


@pytest.mark.parametrize("first", range(6))
def test_concave_ngon_is_ear_clipped_wherever_its_fan_would_fold(tmp_path, first):
    """An L-shaped hexagon (0.03 m², counter-clockwise) listed from each of its corners: its
    triangles all face up and tile it exactly (the fan from a corner that does not see the
    whole face folds a triangle outside the L and covered 0.04 m²); the triangles are the
    fan's wherever the fan is valid."""
    corners = [(0.2, 0.1), (0.1, 0.1), (0.1, 0.2), (0.0, 0.2), (0.0, 0.0), (0.2, 0.0)]
    corners = corners[first:] + corners[:first]
    path = tmp_path / "l.obj"
    path.write_text("".join(f"v {x} {y} 1\n" for x, y in corners) + "f 1 2 3 4 5 6\n")
    mesh = load_mesh(path)
    areas = _signed_areas(mesh)
    assert len(areas) == 4 and np.all(areas > 0.004)
    assert areas.sum() == pytest.approx(0.03, rel=1e-12)
    fan = [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]]
    p = np.array(corners)[np.array(fan)]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    fan_folds = np.any(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] <= 0)
    assert fan_folds == (first in (0, 2, 3, 5))   # corners that do not see the whole L
    assert (mesh.triangles.tolist() == fan) == (not fan_folds)
    np.testing.assert_array_equal(np.sort(mesh.triangle_corners, axis=None),
                                  np.sort(mesh.triangles, axis=None))   # one corner a vertex


def test_ngon_with_straight_corners_loads_from_any_corner(tmp_path):
    """A 2 x 1 rectangle with a vertex in the middle of each long side (common after
    T-junction fixes): the fan from a corner has two zero-area triangles, which made the
    mesh refused; ear clipping tiles it with four triangles of positive area."""
    path = tmp_path / "rect.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 2 1 0\nv 1 1 0\nv 0 1 0\n"
                    "f 1 2 3 4 5 6\n")
    areas = _signed_areas(load_mesh(path))
    assert len(areas) == 4 and np.all(areas > 0.1) and areas.sum() == pytest.approx(2.0)


def test_mesh_errors(tmp_path):
    with pytest.raises(MeshError, match="not found"):
        load_mesh(tmp_path / "none.obj")
    bowtie = tmp_path / "fan3.obj"  # one edge (1-2) shared by three triangles
    bowtie.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 -1 0\nv 0 0 1\n"
                      "f 1 2 3\nf 1 2 4\nf 1 2 5\n")
    with pytest.raises(MeshError, match="non-manifold"):
        load_mesh(bowtie)
    stray = tmp_path / "stray.obj"
    stray.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 5 5 5\nf 1 2 3\n")
    with pytest.raises(MeshError, match="belong to no face"):
        load_mesh(stray)
    with pytest.raises(MeshError, match="only applies to USD"):
        load_mesh(DATA / "two_quads.obj", prim="/World/Cloth")


def test_usd_mesh_with_transform(tmp_path):
    pytest.importorskip("pxr")
    from pxr import Gf, Usd, UsdGeom
    path = tmp_path / "cloth.usda"
    stage = Usd.Stage.CreateNew(str(path))
    xf = UsdGeom.Xform.Define(stage, "/World")
    xf.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, 2.0))
    mesh = UsdGeom.Mesh.Define(stage, "/World/Cloth")
    mesh.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)])
    mesh.CreateFaceVertexCountsAttr([4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    stage.GetRootLayer().Save()
    loaded = load_mesh(path, prim="/World/Cloth", scale=0.5)
    np.testing.assert_allclose(loaded.vertices[2], [0.5, 0.5, 1.0])  # (p + 2 z) * 0.5
    assert loaded.quads.tolist() == [[0, 1, 2, 3]] and len(loaded.triangles) == 2
    with pytest.raises(MeshError, match="no prim"):
        load_mesh(path, prim="/World/Nope")


def test_model_dump_matches_yaml_keys(tmp_path):
    """The key paths of the YAML survive into the dump (the scene builder reads these)."""
    d = dump_config(load_config(write_config(tmp_path, FULL)))
    assert d["garments"][0]["material"]["springs"]["bend"]["stiffness"] == 10.0
    assert d["wind"]["speed"]["interpolation"] == "smooth"
