"""The shot pipeline end to end: CLI exit codes, overrides, the leave-out rule, atomic
outputs, the reference scene's physics, and every example config."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from models import sheet_shot

from pipeline.config import load_config
from pipeline.run.runner import run_shot, simulate
from pipeline.scene.build import build_scene

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))

SMALL = sheet_shot("small", 9)


def muslin(*args, cwd=ROOT, timeout=300):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def small(tmp_path):
    p = tmp_path / "small.yaml"
    p.write_text(SMALL)
    return p


@pytest.mark.parametrize("override, key", [
    ("garments.0.material.mass=-1", "garments.0.material.mass"),
    ("fps=0", "fps"),
    ("frames.end=1", "frames.end"),
    ("garments.0.grid.size=[0,1]", "garments.0.grid.size"),
    ("garments.0.material.springs.bend.stiffness=0", "garments.0.material.springs.bend.stiffness"),
    ("garments.0.pins.0={indices: [81]}", "garments.0.pins.0"),
    ("garments.0.material.springs.shear.stifness=3", "stifness"),
    ("gravity=[0, 0, .nan]", "gravity"),
])
def test_bad_input_exits_2_names_key_and_writes_nothing(small, tmp_path, override, key):
    out = tmp_path / "out"
    r = muslin("run", str(small), "--out", str(out), "--set", override)
    assert r.returncode == 2, r.stderr
    assert str(small) in r.stderr and key in r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()


def test_integrator_that_cannot_run_the_scene_is_a_config_error(tmp_path):
    """projective has no plastic bending: refused by validate and by run (exit 2, the key
    named, nothing written), not a traceback mid-shot."""
    cfg = str(ROOT / "configs" / "draped_fem.yaml")
    out = tmp_path / "out"
    for args in (("validate", cfg), ("run", cfg, "--out", str(out))):
        r = muslin(*args, "--set", "integrator.name=projective", "--set", "frames.end=3")
        assert r.returncode == 2, r.stderr
        assert "integrator.name" in r.stderr and "plasticity" in r.stderr
        assert "Traceback" not in r.stderr
    assert not out.exists()
    # after a shot that can run it, too: found before the first shot bakes (it was found
    # when the bake reached it, the shots before it baked and those after it not)
    good = tmp_path / "good.yaml"
    good.write_text(SMALL)
    r = muslin("run", str(good), cfg, "--out", str(out), "--set", "integrator.name=projective",
               "--set", "frames.end=3")
    assert r.returncode == 2 and "plasticity" in r.stderr, r.stderr
    assert not out.exists()


def test_missing_mesh_file_is_a_config_error(tmp_path):
    p = tmp_path / "m.yaml"
    corners = "      - corner: [x_min, y_min]\n      - corner: [x_max, y_min]\n"
    p.write_text(SMALL.replace("grid: {size: [1.0, 1.0], resolution: [9, 9], origin: [0, 0, 1]}",
                               "mesh: {path: nowhere.obj}").replace(corners,
                                                                    "      - indices: [0]\n"))
    r = muslin("validate", str(p))
    assert r.returncode == 2 and "garments.0.mesh.path" in r.stderr and "Traceback" not in r.stderr


def test_set_overrides_reach_the_model(small):
    cfg = load_config(small, ["garments.0.grid.resolution=[5,7]", "integrator.name=rk4"])
    scene = build_scene(cfg)
    assert scene.model.n == 35
    assert type(scene.make_integrator()).name == "rk4"


def test_leave_out_what_the_scene_does_not_need(small):
    cfg = load_config(small)
    scene = build_scene(cfg)
    assert scene.term_names == ["structural", "shear", "bend", "gravity"]   # no wind, no drag
    # the structural set alone is the one whose stretch is measured and limited
    assert [t.name for t in scene.model.strain_terms] == ["structural"]
    cfg = load_config(small, ["garments.0.material.springs.bend=false", "air_drag=0.1",
                              "wind={direction: [0, 1, 0], speed: 3}"])
    assert build_scene(cfg).term_names == ["structural", "shear", "gravity", "wind", "air_drag"]
    # an explicit integrator never builds an assembler: no Jacobian is assembled
    cfg = load_config(small, ["integrator.name=symplectic_euler", "substeps=200"])
    integ = simulate(build_scene(cfg))
    assert not hasattr(integ, "assembler") and integ.n_steps == 5 * 200
    # the implicit one does, once per step
    integ = simulate(build_scene(load_config(small)))
    assert integ.assembler.n_assemblies == 5


def test_moduli_bending_rigidity_holds_for_a_flat_sheet(tmp_path):
    """A cotton sheet from moduli, rolled onto a cylinder of radius R about a grid axis (an
    isometry up to the chords' O(h²/R²) shortening), stores ½ B A / R², B = moduli.bend: the
    flat sheet has linear bending stiffness. The hinges of one boundary cell row are missing,
    a 1/(N - 1) deficit (as in test_fem's cylinder); the membrane's share is O(h⁴/R⁴)."""
    from pipeline.config.presets import PRESETS

    N, R = 9, 500.0
    p = tmp_path / "roll.yaml"
    p.write_text(SMALL)
    cfg = load_config(p, ["garments.0.material=cotton", "gravity=[0, 0, 0]",
                          f"garments.0.grid.resolution=[{N},{N}]"])
    model = build_scene(cfg).model
    rest = model.mesh.rest
    x = rest.copy()
    u = rest[:, 0]
    x[:, 0], x[:, 2] = R * np.sin(u / R), rest[:, 2] + R * (1 - np.cos(u / R))
    expected = 0.5 * PRESETS["cotton"].bend * 1.0 / R**2 * (1 - 1 / (N - 1))
    assert model.potential_energy(x) == pytest.approx(expected, rel=1e-3, abs=0)


@pytest.mark.parametrize("resolution", [[6, 11], [11, 11], [11, 6]])
def test_moduli_give_the_stretch_and_shear_moduli_on_cells_of_any_aspect(tmp_path,
                                                                         resolution):
    """Springs from moduli on a 1 x 0.4 m grid (cells 5x, 2.5x and 1.25x as wide as tall): a
    small uniaxial stretch along either axis stores ½ stretch ε² A, a small shear ½ shear
    γ² A (the lattice's plane moduli, exact on the whole grid: its boundary edges carry half
    a row). The square-cell constants gave the 5x cells 0.385x the material's shear modulus
    and 1.23x its stretch across the cells' length (the 2.5x cells 0.69x and 1.09x)."""
    from pipeline.config.presets import PRESETS

    p = tmp_path / "cells.yaml"
    p.write_text(SMALL)
    cfg = load_config(p, ["garments.0.material=cotton", "gravity=[0, 0, 0]",
                          "garments.0.grid.size=[1.0, 0.4]",
                          f"garments.0.grid.resolution={resolution}"])
    model = build_scene(cfg).model
    rest = model.mesh.rest
    mod = PRESETS["cotton"]
    area, eps = 0.4, 1e-5
    for axis in (0, 1):
        x = rest.copy()
        x[:, axis] *= 1 + eps
        assert model.potential_energy(x) == pytest.approx(0.5 * mod.stretch * eps**2 * area,
                                                          rel=1e-3), axis
    x = rest.copy()
    x[:, 0] += eps * rest[:, 1]
    assert model.potential_energy(x) == pytest.approx(0.5 * mod.shear * eps**2 * area,
                                                      rel=1e-3)


def test_springs_from_moduli_on_triangles_only_warn_of_their_shear(tmp_path):
    """A mesh of triangles (no quads) has no shear springs: its edge springs shear at about
    3/8 of what they give in stretch, the isotropic mean the warning quotes (cotton: 14x
    its shear) and names the continuum model, which does not warn. This mesh, a grid with
    one diagonal a cell, is sheared along its axes by the diagonals alone (k = (stretch -
    shear)/2 each): C44 = (stretch - shear)/4 exactly, still 9x cotton's."""
    from pipeline.config.presets import PRESETS

    n = 6
    lines = [f"v {i / (n - 1)} {j / (n - 1)} 0" for j in range(n) for i in range(n)]
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i + 1
            lines += [f"f {a} {a + 1} {a + n + 1}", f"f {a} {a + n + 1} {a + n}"]
    (tmp_path / "tri.obj").write_text("\n".join(lines) + "\n")
    p = tmp_path / "tri.yaml"
    p.write_text(SMALL)
    cfg = load_config(p, ["garments.0={name: tri, mesh: {path: tri.obj}, material: cotton}",
                          "gravity=[0, 0, 0]"])
    scene = build_scene(cfg, str(p))
    (warning,) = [w for w in scene.warnings if "shear" in w]
    mod = PRESETS["cotton"]
    own = 0.375 * (mod.stretch - mod.shear)
    assert f"{own / mod.shear:.0f}x the material's shear" in warning and "continuum" in warning
    x = scene.model.mesh.rest.copy()
    x[:, 0] += 1e-5 * x[:, 1]
    shear = scene.model.potential_energy(x) / (0.5 * 1e-10)
    assert shear == pytest.approx(0.25 * (mod.stretch - mod.shear), rel=1e-3)
    cfg = load_config(p, ["garments.0={name: tri, mesh: {path: tri.obj}, "
                          "material: {preset: cotton, model: continuum}}"])
    assert not [w for w in build_scene(cfg, str(p)).warnings if "shear" in w]


def test_springs_from_moduli_warn_where_the_cells_cannot_give_them(tmp_path):
    """One quad in a triangle mesh no longer silences the shear warning (the check looked
    at the whole mesh's shear springs); leather on 8:1 cells would need negative side
    springs (floored: stiffer than the material, silently); skewed quads couple shear and
    stretch. Each is a warning naming the continuum model; cotton on square cells has none."""
    n = 6
    v = [f"v {i / (n - 1)} {j / (n - 1)} 0" for j in range(n) for i in range(n)]
    faces = []
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i + 1
            faces += ([f"f {a} {a + 1} {a + n + 1} {a + n}"] if (i, j) == (0, 0) else
                      [f"f {a} {a + 1} {a + n + 1}", f"f {a} {a + n + 1} {a + n}"])
    (tmp_path / "mixed.obj").write_text("\n".join(v + faces) + "\n")
    skew = [f"v {i / (n - 1) + 0.6 * j / (n - 1)} {j / (n - 1)} 0" for j in range(n)
            for i in range(n)]
    quads = [f"f {j * n + i + 1} {j * n + i + 2} {j * n + i + n + 2} {j * n + i + n + 1}"
             for j in range(n - 1) for i in range(n - 1)]
    (tmp_path / "skew.obj").write_text("\n".join(skew + quads) + "\n")
    p = tmp_path / "cells.yaml"
    p.write_text(SMALL)

    def warned(garment):
        cfg = load_config(p, [f"garments.0={garment}", "gravity=[0, 0, 0]"])
        return [w for w in build_scene(cfg, str(p)).warnings if "continuum" in w]

    (w,) = warned("{name: m, mesh: {path: mixed.obj}, material: cotton}")
    assert "48 of its 50 triangles are in no quad" in w
    (w,) = warned("{name: l, grid: {size: [1.0, 0.4], resolution: [4, 11]}, material: leather}")
    assert "too long for springs" in w
    (w,) = warned("{name: s, mesh: {path: skew.obj}, material: cotton}")
    assert "25 of its 25 quads are skewed" in w
    assert warned("{name: c, grid: {size: [1.0, 1.0], resolution: [9, 9]}, material: cotton}") \
        == []


def test_an_anisotropic_panel_without_uvs_facing_x_is_a_warning(tmp_path):
    """A continuum panel in the y-z plane with no UVs: its warp cannot be x; it is y, which
    the build says (an isotropic material needs no warp and gets no warning)."""
    n = 4
    lines = [f"v 0 {i / (n - 1)} {j / (n - 1)}" for j in range(n) for i in range(n)]
    lines += [f"f {a} {a + 1} {a + n + 1} {a + n}" for j in range(n - 1) for i in range(n - 1)
              for a in [j * n + i + 1]]
    (tmp_path / "panel.obj").write_text("\n".join(lines) + "\n")
    p = tmp_path / "panel.yaml"
    p.write_text(SMALL)
    garment = ("garments.0={name: panel, mesh: {path: panel.obj}, material: {preset: cotton, "
               "model: continuum%s}}")
    cfg = load_config(p, [garment % ", continuum: {warp: 4000, weft: 1000}"])
    (warning,) = [w for w in build_scene(cfg, str(p)).warnings if "UVs" in w]
    assert warning.startswith("garment panel: 18 triangles have no UVs and face the x axis")
    cfg = load_config(p, [garment % ""])
    assert not [w for w in build_scene(cfg, str(p)).warnings if "UVs" in w]


def test_a_body_in_the_wrong_units_is_a_warning(tmp_path):
    """A body mesh in cm read as m (110 m tall) was taken silently, as garments were not:
    the warning names the collider and the scale that fixes it."""
    (tmp_path / "body.obj").write_text("v 0 0 0\nv 40 0 0\nv 0 40 0\nv 0 0 110\n"
                                       "f 1 3 2\nf 1 2 4\nf 2 3 4\nf 3 1 4\n")
    p = tmp_path / "shot.yaml"
    p.write_text(SMALL)
    cfg = load_config(p, ["colliders=[{name: body, type: mesh, path: body.obj}]"])
    (warning,) = [w for w in build_scene(cfg, str(p)).warnings if "collider body" in w]
    assert warning == ("collider body is 110 m across: a file in cm read as m? it is read at "
                       "1 m per unit; scale: 0.01 makes it 1.1 m")


def test_reference_scene_hangs_below_its_pins(tmp_path):
    cfg = load_config(ROOT / "configs" / "hanging_sheet.yaml", ["outputs=[npz]"])
    res = run_shot(cfg, tmp_path)
    assert res.status == "ok"
    d = np.load(tmp_path / "hanging_sheet" / "hanging_sheet.npz")
    pos = d["positions"]
    assert pos.shape == (120, 33 * 33, 3) and list(d["frames"]) == list(range(1, 121))
    # pinned corners are exactly at rest in every frame
    np.testing.assert_array_equal(pos[:, [0, 32]], np.broadcast_to(d["rest_positions"][[0, 32]],
                                                                   (120, 2, 3)))
    final = pos[-1]
    # after 5 s of damped swinging the sheet hangs below its pins: nothing above the pin line
    # and the free edge about one sheet length (1 m, springs stretch a little) below it
    assert final[:, 2].max() <= 1.0 + 1e-6
    sag = 1.0 - final[-33:, 2].mean()
    assert 0.9 < sag < 1.15, sag
    rep = json.loads((tmp_path / "hanging_sheet" / "report.json").read_text())
    assert rep["status"] == "ok" and rep["force_terms"] == ["structural", "shear", "bend",
                                                            "gravity"]
    assert len(rep["per_frame"]) == 120 and rep["work"]["n_assemblies"] == 119


def test_diverged_shot_exits_nonzero_with_diagnostic_and_no_cache(small, tmp_path):
    out = tmp_path / "out"
    r = muslin("run", str(small), "--out", str(out), "--set", "integrator.name=explicit_euler",
               "--set", "garments.0.material.springs.structural.stiffness=1e6")
    assert r.returncode == 1
    assert "diverged" in r.stderr and "frame" in r.stderr and "try a step" in r.stderr
    assert " s, or use an implicit integrator (backward_euler)" in r.stderr   # one sentence
    rep = json.loads((out / "small" / "report.json").read_text())
    assert rep["status"] == "diverged" and rep["divergence"]["suggested_dt"] < 1 / 24
    assert not (out / "small" / "small.npz").exists()


@pytest.mark.parametrize("substeps", ["1", "auto"])
def test_pins_pulled_apart_are_blamed_not_the_step(tmp_path, substeps):
    """A corner pin pulled 3 m away from the other over 2 s stretches the 1 m of cloth
    between them past the monitor's limit (100 %) whatever the step: the diagnostic names
    the two pins and the ratio and suggests no step (it suggested a quarter step), and
    substeps: auto does not redo the frame with more substeps (it doubled them up to its
    cap, 79 s). Pins are blamed where they force half the limit on average (1.5x the cloth
    between them), not below."""
    text = sheet_shot("pulled", 9, end=48, integrator="leapfrog" if substeps == "auto"
                      else "backward_euler").replace(
        "      - corner: [x_max, y_min]\n",
        "      - corner: [x_max, y_min]\n        motion: {translate: {keys: [[1, [0, 0, 0]], "
        "[48, [3, 0, 0]]], interpolation: linear}}\n") + f"substeps: {substeps}\n"
    path = tmp_path / "pulled.yaml"
    path.write_text(text)
    run_shot(load_config(path), tmp_path / "out")
    result = json.loads((tmp_path / "out" / "pulled" / "report.json").read_text())
    d = result["divergence"]
    assert result["status"] == "diverged" and d["cause"] == "pins" and d["suggested_dt"] is None
    assert "pinned vertices 0 and 8 are" in d["advice"] and "check the pins' motion" in d["advice"]
    ratio = float(d["advice"].split(" apart, ")[1].split("x the ")[0])
    assert 1.5 < ratio < 2.5
    assert not any("redone at" in w for w in result["warnings"])
    from solvers.monitor import pins_pulled_apart

    model = build_scene(load_config(path)).model
    # the pin is 1 + 3 (t fps) / 47 m from the other at t: 1.49x at 0.318 s, 1.54x at 0.352 s
    assert pins_pulled_apart(model, 0.318, 1.0) is None
    assert pins_pulled_apart(model, 0.352, 1.0)[:2] == (0, 8)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_interrupted_run_leaves_no_final_file(tmp_path, sig):
    cfg = tmp_path / "long.yaml"
    cfg.write_text(SMALL.replace("shot: small", "shot: long").replace("end: 6", "end: 100000")
                   .replace("[9, 9]", "[17, 17]").replace("outputs: [npz]",
                                                          "outputs: [npz, pc2, usd]"))
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "run", str(cfg), "--out",
                          str(out), "-q"], cwd=ROOT, env=env, stderr=subprocess.PIPE)
    shot_dir = out / "long"
    deadline = time.time() + 120
    while time.time() < deadline and not (shot_dir.exists() and any(shot_dir.iterdir())):
        time.sleep(0.1)
    assert shot_dir.exists(), "the shot never started"
    time.sleep(1.0)           # well into the shot, exporters streaming to temporaries
    assert p.poll() is None and [f.name for f in shot_dir.iterdir()]
    p.send_signal(sig)
    p.wait(timeout=60)
    assert p.returncode == {signal.SIGINT: 130, signal.SIGTERM: 143,
                            signal.SIGKILL: -signal.SIGKILL}[sig]
    left = sorted(f.name for f in shot_dir.iterdir())
    # no final-named file (the checkpoint folder is no cache)
    assert not [f for f in left if not f.startswith(".") and f != "checkpoint"], left
    if sig != signal.SIGKILL:   # a handled interrupt removes its temporaries, keeps a checkpoint
        assert left == ["checkpoint"], left


@pytest.mark.parametrize("config", CONFIGS, ids=[c.stem for c in CONFIGS])
def test_every_example_config_runs(config, tmp_path):
    r = muslin("run", str(config), "--out", str(tmp_path), "-q")
    assert r.returncode == 0, r.stderr
    cfg = load_config(config)
    rep = json.loads((tmp_path / cfg.shot / "report.json").read_text())
    assert rep["status"] == "ok"
    assert rep["frames_simulated"] == cfg.frames.end - cfg.frames.start
    for kind in cfg.outputs:
        assert rep["written"], kind
    d = np.load(tmp_path / cfg.shot / f"{cfg.shot}.npz") if "npz" in cfg.outputs else None
    if d is not None:
        assert np.all(np.isfinite(d["positions"]))


def test_schema_and_version():
    r = muslin("schema")
    assert r.returncode == 0 and json.loads(r.stdout)["title"] == "ShotConfig"
    r = muslin("--version")
    assert r.returncode == 0 and "muslin" in r.stdout


def test_readme_config_reference_is_a_valid_config(tmp_path):
    """The config reference in README.md validates as it stands (docs that cannot rot)."""
    text = (ROOT / "README.md").read_text()
    block = text.split("## Shot configs", 1)[1].split("```yaml", 1)[1].split("```", 1)[0]
    p = tmp_path / "readme.yaml"
    p.write_text(block)
    cfg = load_config(p)
    scene = build_scene(cfg)
    assert scene.term_names == ["structural", "shear", "bend", "gravity", "wind"]


def test_unconverged_solves_are_reported_never_silent(small, tmp_path):
    out = tmp_path / "out"
    r = muslin("run", str(small), "--out", str(out), "--set",
               "integrator={name: implicit_euler_newton, max_newton_iterations: 1, "
               "newton_tolerance: 1.0e-12}")
    assert r.returncode == 0, r.stderr
    assert "warning: small: 5 of 5 steps did not reach the solver tolerance" in r.stderr
    rep = json.loads((out / "small" / "report.json").read_text())
    assert rep["work"]["n_unconverged"] == 5 and rep["warnings"]


INSIDE = """shot: inside
fps: 24
frames: {{start: 1, end: 3}}
integrator: {{name: backward_euler}}
garments:
  - name: sheet
    grid: {{size: [1.0, 1.0], resolution: [11, 11], origin: [-0.5, -0.5, 0.0], plane: xy}}
    material: {{preset: cotton}}
    pins:
      - corner: [x_min, y_min]
colliders:
  - {{name: ball, type: sphere, center: [0, 0, {z}], radius: 0.15}}
outputs: [npz]
"""


def test_cloth_that_starts_inside_a_collider_is_a_warning_before_the_bake(tmp_path):
    """A sheet through a ball: the free vertices closer than its radius to its centre start
    inside, the deepest the radius less its centre's height above the sheet (130 mm); the
    warning says how many and how deep. Why it warns: the first step puts them back on the
    surface however short it is. As the step shrinks, the strain after it tends to that of
    the push alone (each inside vertex moved radially onto the sphere: 0.90), not to 0, so
    no substep count avoids it: so under leapfrog; backward Euler's strain limit runs again
    on what the check moved and spreads some of it (0.52 after a 10 µs step), still five
    times its 10 % limit. A ball clear of the sheet gives no warning."""
    from solvers.integrators import make_integrator

    path = tmp_path / "inside.yaml"
    path.write_text(INSIDE.format(z=0.02))
    scene = build_scene(load_config(path), str(path))
    model = scene.model
    centre, radius = np.array([0.0, 0.0, 0.02]), 0.15
    d = model.mesh.rest - centre
    r = np.linalg.norm(d, axis=1)
    inside = (r < radius) & model.free
    assert np.count_nonzero(inside) == 9               # the centre and its eight neighbours
    assert any(w.startswith("9 cloth vertices start inside collider 'ball' (up to 130 mm "
                            "deep)") for w in scene.warnings), scene.warnings
    pushed = model.mesh.rest.copy()
    pushed[inside] = centre + radius * d[inside] / r[inside, None]
    push = model.max_strain(pushed)
    assert push > 0.85
    s = make_integrator("leapfrog", model).step(model.initial_state(), 1e-5)
    assert abs(model.max_strain(s.x) - push) < 1e-3 * push
    s = make_integrator("backward_euler", model).step(model.initial_state(), 1e-5)
    assert 0.4 < model.max_strain(s.x) < push
    path.write_text(INSIDE.format(z=0.2))
    assert not any("inside collider" in w for w in build_scene(load_config(path),
                                                                 str(path)).warnings)


def test_a_first_step_divergence_from_cloth_inside_a_collider_blames_it_not_the_step(tmp_path):
    """A ball of 0.25 m through the sheet: 21 free vertices start inside, and the push that
    puts them on its surface strains the springs at the patch's rim by 2.17 on its own (each
    moved radially onto the sphere), above the monitor's limit of 1, so the first step
    diverges at 4 and at 256 substeps a frame (measured: strain 1.48 and 1.64, rising towards
    the push's as the step shrinks; one backward-Euler step of a whole frame spreads the push,
    0.74, and goes on). The diagnostic names the collider and suggests no step; a stiff
    explicit step's divergence keeps its suggested step
    (``test_diverged_shot_exits_nonzero_with_diagnostic_and_no_cache``)."""
    path = tmp_path / "inside.yaml"
    path.write_text(INSIDE.format(z=0.02).replace("radius: 0.15", "radius: 0.25"))
    scene = build_scene(load_config(path), str(path))
    assert [(c, n) for c, n, _ in scene.starts_inside] == [("ball", 21)]
    assert abs(scene.starts_inside[0][2] - 0.23) < 1e-9
    model = scene.model
    centre, radius = np.array([0.0, 0.0, 0.02]), 0.25
    d = model.mesh.rest - centre
    r = np.linalg.norm(d, axis=1)
    inside = (r < radius) & model.free
    pushed = model.mesh.rest.copy()
    pushed[inside] = centre + radius * d[inside] / r[inside, None]
    assert model.max_strain(pushed) > 2.0
    # the scene's own estimate of the push (along the distance's gradient) is the same
    assert abs(scene.start_push_strain - model.max_strain(pushed)) < 1e-6
    for substeps in (4, 16, 256):
        cfg = load_config(path, overrides=[f"substeps={substeps}"])
        res = run_shot(cfg, tmp_path / f"out{substeps}", str(path))
        rep = json.loads(Path(res.report).read_text())
        div = rep["divergence"]
        assert rep["status"] == "diverged" and (div["frame"], div["substep"]) == (2, 0)
        assert div["cause"] == "starts_inside" and div["suggested_dt"] is None
        assert "collider 'ball' (up to 230 mm deep)" in div["advice"]
        assert "try a step" not in rep["message"] and "place the garment outside" in \
            rep["message"]


def test_a_first_step_divergence_the_step_caused_keeps_its_suggested_step(tmp_path):
    """The corner pin jumps 3 m in the first step (symplectic Euler, one step a frame), which
    diverges; a ball that one vertex starts 0.1 mm inside cannot explain that (its push
    strains nothing), so the diagnostic still suggests a shorter step (a review found the
    collider blamed)."""
    path = tmp_path / "inside.yaml"
    path.write_text(INSIDE.format(z=0.1499).replace("{name: backward_euler}",
                                                    "{name: symplectic_euler}"))
    cfg = load_config(path, overrides=[
        "garments.0.pins.0={corner: [x_min, y_min], motion: {translate: {keys: "
        "[[1, [0, 0, 0]], [2, [3, 0, 0]]]}}}"])
    scene = build_scene(cfg, str(path))
    assert [n for _, n, _ in scene.starts_inside] == [1]
    assert scene.start_push_strain < 1e-6
    rep = json.loads(Path(run_shot(cfg, tmp_path / "out", str(path)).report).read_text())
    div = rep["divergence"]
    assert rep["status"] == "diverged" and (div["frame"], div["substep"]) == (2, 0)
    assert div["cause"] is None and div["suggested_dt"] > 0 and "try a step" in rep["message"]
    # the pin 3 m away from the start already: the start is strained (29), the push adds
    # nothing, and the collider is still not to blame
    cfg = load_config(path, overrides=[
        "garments.0.pins.0={corner: [x_min, y_min], motion: {translate: {keys: "
        "[[1, [3, 0, 0]]]}}}"])
    scene = build_scene(cfg, str(path))
    assert scene.model.max_strain(scene.model.initial_state().x) > 10
    assert scene.start_push_strain < 1e-6
    rep = json.loads(Path(run_shot(cfg, tmp_path / "out2", str(path)).report).read_text())
    assert rep["status"] == "diverged" and rep["divergence"]["cause"] is None
