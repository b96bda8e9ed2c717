"""Attachments: garment vertices bound to a collider's surface at the first frame and carried
by its motion or animation, hard (as pins) or weighted (springs)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.config import ConfigError, load_config
from pipeline.io.animation import PointSamples, write_usd_point_samples
from pipeline.scene import build_scene
from solvers.attachments import SurfaceBinding
from solvers.colliders import DeformingMeshCollider, Sphere
from solvers.mesh import grid


def affine(f):
    """The body's deformation at frame f: stretched along x by up to 30 %, turned about z by
    up to 40°, raised and moved (A (3, 3), b (3,))."""
    s = (f - 1) / 23.0
    A = Rotation.from_euler("z", 40.0 * s, degrees=True).as_matrix() @ np.diag([1 + 0.3 * s,
                                                                               1.0, 1.0])
    return A, np.array([0.1 * s, -0.05 * s, 0.05 * s])


def body(still=False):
    """An open sheet of triangles 0.8 m square at z = 0.5 m (normals up), deformed by
    ``affine`` at each of frames 1-24 (or held as at frame 1)."""
    m = grid((0.8, 0.8), (9, 9), origin=(-0.4, -0.4, 0.5), plane="xy")
    frames = np.arange(1.0, 25.0)
    pts = np.stack([m.rest @ A.T + b for A, b in map(affine, np.ones(24) if still else frames)])
    return m.triangles, PointSamples(frames, pts.astype(np.float32).astype(float))


SHOT = """shot: attached
fps: 24
frames: {{start: 1, end: 24}}
substeps: 2
integrator: {{name: backward_euler}}
garments:
  - name: patch
    grid: {{size: [0.4, 0.3], resolution: [9, 7], origin: [-0.2, -0.15, {z}], plane: xy}}
    material: {{preset: cotton}}
    attachments:
      - {{collider: body, {sel}}}
colliders:
  - {{name: body, type: mesh, path: body.usda, thickness: 0.005}}
outputs: [npz]
"""


def _shot(tmp_path, z=0.5, sel="box: {min: [-0.2, -0.15, 0], max: [0.2, -0.1, 1]}",
          still=False):
    tris, samples = body(still)
    write_usd_point_samples(tmp_path / "body.usda", tris, samples, 24.0)
    (tmp_path / "shot.yaml").write_text(SHOT.format(z=z, sel=sel))
    return tmp_path / "shot.yaml", samples


def _frames(path):
    cfg = load_config(path)
    scene = build_scene(cfg, str(path))
    integ = scene.make_integrator()
    s = scene.model.initial_state()
    out = [s.x.copy()]
    for _ in range(cfg.frames.end - cfg.frames.start):
        for _ in range(cfg.substeps):
            s = integ.step(s, scene.dt)
        out.append(s.x.copy())
    return scene, np.array(out)


@pytest.mark.parametrize("lift", [0.0, 0.01])
def test_hard_attachments_follow_the_deforming_surface(tmp_path, lift):
    """Two rows of the patch lie on (or 1 cm over) the body's top, which stretches, turns and
    moves: each attached vertex stays on the same material point of the surface (plus the
    offset along its normal), ``A(f) p + b(f)``, to within 1e-6 m at every frame, while the
    rest of the patch is simulated."""
    path, _ = _shot(tmp_path, z=0.5 + lift)
    scene, frames = _frames(path)
    idx = scene.model.pins.indices
    assert len(idx) == 18                           # the two rows y <= -0.1 of 9 columns
    rest = scene.model.mesh.rest[idx]
    foot = rest - [0.0, 0.0, lift]
    worst = 0.0
    for k, f in enumerate(range(1, 25)):
        A, b = affine(f)
        expected = foot @ A.T + b + [0.0, 0.0, lift]  # the top stays horizontal
        worst = max(worst, float(np.abs(frames[k][idx] - expected).max()))
    assert worst < 1e-6
    free = np.setdiff1d(np.arange(scene.model.n), idx)
    assert np.abs(frames[-1][free] - frames[0][free]).max() > 0.05   # the rest moved too


def test_hard_attachments_move_at_the_surfaces_rate():
    """The attached vertices' velocities are the body's at their material points: in the
    middle of frame f to f + 1 (the first of the two substeps), the slope of ``A p + b``
    between the frames, ``(A(f+1) - A(f)) p + b(f+1) - b(f)`` per frame, times the fps (the
    samples are linear between frames). A pin moving at the wrong rate would drag the
    cloth beside it in an implicit step even where its positions are right. At a sample
    (the start, each frame's end) the rate is the segment's that starts there, as the
    collider's own surface velocity (a central difference averaged two segments, and gave
    half the body's speed at the start)."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        path, _ = _shot(Path(tmp), z=0.5)
        cfg = load_config(path)
        scene = build_scene(cfg, str(path))
    idx = scene.model.pins.indices
    foot = scene.model.mesh.rest[idx]
    integ = scene.make_integrator()
    s = scene.model.initial_state()

    def segment(f):   # m/s of the attached points from frame f to f + 1 (0 after the last)
        if f >= 24:
            return np.zeros_like(foot)
        (A0, b0), (A1, b1) = affine(f), affine(f + 1)
        return (foot @ (A1 - A0).T + (b1 - b0)) * cfg.fps

    worst = float(np.abs(s.v[idx] - segment(1)).max())
    fastest = 0.0
    for f in range(1, 24):
        s = integ.step(s, scene.dt)              # to the middle of frame f to f + 1
        worst = max(worst, float(np.abs(s.v[idx] - segment(f)).max()))
        fastest = max(fastest, float(np.abs(segment(f)).max()))
        s = integ.step(s, scene.dt)              # to frame f + 1, a sample
        worst = max(worst, float(np.abs(s.v[idx] - segment(f + 1)).max()))
    assert fastest > 0.25 and worst < 1e-4 * fastest, (worst, fastest)


def test_points_bound_to_a_deforming_body_are_not_a_rigid_pin_group(tmp_path):
    """The body stretches, so its attached rows spread: the pins are not rigid, and XPBD
    builds no tethers from them (they would hold the cloth to the rows' rest distances)."""
    from solvers.integrators import make_integrator

    path, _ = _shot(tmp_path, z=0.5)
    scene = build_scene(load_config(path), str(path))
    assert len(scene.model.pins.groups) == 1 and scene.model.pins.moving
    assert not scene.model.pins.rigid
    assert len(make_integrator("xpbd", scene.model)._tethers[0]) == 0


BALL = """shot: held
fps: 24
frames: {{start: 1, end: 6}}
integrator: {{name: xpbd}}
garments:
  - name: patch
    grid: {{size: [0.4, 0.4], resolution: [5, 5], origin: [-0.2, -0.2, 0.3], plane: xy}}
    material: {{preset: cotton}}
    attachments:
      - {{collider: ball, indices: [0]}}
      - {{collider: ball, indices: [4]}}
colliders:
  - {{name: ball, type: sphere, center: [0, 0, 0], radius: 0.29{motion}}}
outputs: [npz]
"""


@pytest.mark.parametrize("motion", ["", ", motion: {translate: {keys: [[1, [0, 0, 0]], "
                                        "[6, [0.1, 0, 0]]]}}"])
def test_attachments_to_one_rigid_body_are_one_rigid_pin_group(tmp_path, motion):
    """Two hard attachments to one sphere are one pin group: fixed where the sphere stands
    still, moved by its transform where it moves; either way the pins keep their distances,
    so XPBD ties the cloth to them and the shot has no tether warning."""
    from solvers.integrators import make_integrator

    path = tmp_path / "held.yaml"
    path.write_text(BALL.format(motion=motion))
    scene = build_scene(load_config(path), str(path))
    pins = scene.model.pins
    assert len(pins.groups) == 1 and sorted(pins.indices) == [0, 4]
    assert pins.moving is bool(motion) and pins.rigid
    assert len(make_integrator("xpbd", scene.model)._tethers[0]) == 23
    assert not any("no tethers" in w for w in scene.warnings)
    if motion:
        np.testing.assert_allclose(pins.positions(5 / 24) - pins.rest, [[0.1, 0, 0]] * 2,
                                   atol=1e-12)


def test_binding_on_a_rigid_collider_follows_its_transform():
    """On a rigid collider a point keeps its coordinates in the collider's frame."""
    def motion(t):
        return Rotation.from_rotvec([0, 0, t]).as_matrix(), np.array([t, 0.0, 0.0])

    ball = Sphere([0, 0, 0], 0.3, transform=motion)
    x = np.array([[0.3, 0.0, 0.0], [0.0, 0.31, 0.0]])
    b = SurfaceBinding(ball, x, 0.0)
    R, p = motion(0.7)
    np.testing.assert_allclose(b.positions(0.7), x @ R.T + p, atol=1e-15)
    np.testing.assert_allclose(b.velocities(0.7), np.cross([0, 0, 1.0], x @ R.T) + [1, 0, 0],
                               atol=1e-8)


def test_binding_offsets_turn_with_their_triangle():
    """A point 2 cm over a triangle that rotates by 90° about x stays 2 cm along its normal."""
    tri = np.array([[0, 1, 2]])
    p0 = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    R = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    col = DeformingMeshCollider(tri, lambda t: p0 if t < 0.5 else p0 @ R.T,
                                lambda t: np.zeros((3, 3)))
    b = SurfaceBinding(col, np.array([[0.2, 0.3, 0.02]]), 0.0)
    np.testing.assert_allclose(b.positions(0.0), [[0.2, 0.3, 0.02]], atol=1e-15)
    np.testing.assert_allclose(b.positions(1.0), [[0.2, -0.02, 0.3]], atol=1e-15)


@pytest.mark.parametrize("integrator", ["backward_euler", "xpbd"])
def test_a_weighted_attachment_sags_by_weight_over_stiffness(tmp_path, integrator):
    """Every vertex (equal masses m) on a weighted attachment (k) to a still body: the patch
    settles ``m g / k`` below its anchors, a uniform shift that stretches none of its own
    springs (it hangs 10 cm over the body, out of contact). Under xpbd the attachment is a
    compliant constraint (explicit, at k h² / m = 87 a step, far past the stability limit's
    4, it diverged)."""
    k, m = 200.0, 0.001
    path, _ = _shot(tmp_path, z=0.6, sel=f"box: {{min: [-1, -1, 0], max: [1, 1, 1]}}, "
                    f"stiffness: {k}", still=True)
    text = path.read_text().replace("end: 24", "end: 72").replace(
        "name: backward_euler", f"name: {integrator}")
    path.write_text(text.replace("{preset: cotton}", f"{{preset: cotton, vertex_mass: {m}}}"))
    scene, frames = _frames(path)
    spring = next(t for t in scene.model.terms if t.name == "attachment")
    assert len(spring.indices) == scene.model.n and len(scene.model.pins) == 0
    sag = scene.model.mesh.rest - frames[-1]
    np.testing.assert_allclose(sag[:, 2], m * 9.81 / k, rtol=1e-6)
    np.testing.assert_allclose(sag[:, :2], 0.0, atol=1e-12)


def test_attachment_config_errors(tmp_path):
    path, _ = _shot(tmp_path, sel="box: {min: [-1, -1, 0], max: [1, 1, 1]}")
    path.write_text(path.read_text().replace("collider: body,", "collider: bdy,"))
    with pytest.raises(ConfigError, match=r"attachments\.0\.collider.*unknown collider 'bdy'"
                                          r".*did you mean 'body'"):
        load_config(path)
    path, _ = _shot(tmp_path, sel="box: {min: [5, 5, 5], max: [6, 6, 6]}")
    with pytest.raises(ConfigError, match=r"attachments\.0\.box.*contains no vertex"):
        load_config(path)
    path, _ = _shot(tmp_path, sel="indices: [0], motion: {translate: [0, 0, 1]}")
    # an attachment moves with its collider: motion is not one of its keys
    with pytest.raises(ConfigError, match=r"attachments\.0\.motion: unknown key 'motion'"):
        load_config(path)


def test_an_attachment_that_loses_vertices_to_pins_says_so(tmp_path):
    """A pinned vertex follows its pin, not an attachment that also names it: an attachment
    whose every vertex is pinned attaches nothing, and one that loses some keeps the rest;
    both are warnings naming the entry (before, the first was dropped in silence)."""
    text = BALL.format(motion="").replace(
        "    attachments:\n", "    pins:\n      - {indices: [0, 1]}\n    attachments:\n"
    ).replace("indices: [4]}", "indices: [1, 4]}")
    path = tmp_path / "held.yaml"
    path.write_text(text)
    scene = build_scene(load_config(path), str(path))
    w0, w1 = [w for w in scene.warnings if "attachments." in w]
    assert w0.startswith("garment patch: attachments.0 (to ball): 1 of its 1 vertices")
    assert "attaches nothing" in w0
    assert w1.startswith("garment patch: attachments.1 (to ball): 1 of its 2 vertices")
    assert "attaches nothing" not in w1
    assert sorted(scene.model.pins.indices) == [0, 1, 4]


def test_an_attachment_far_from_its_surface_is_a_warning(tmp_path):
    """The binding keeps each vertex's offset from the surface at the first frame, so a patch
    placed 0.3 m above the body is carried 0.3 m above it: a warning saying how many and how
    far (there was none). 1 cm over the surface is an attachment, and gets none."""
    path, _ = _shot(tmp_path, z=0.8)
    (warning,) = [w for w in build_scene(load_config(path), str(path)).warnings
                  if "attachment to" in w]
    assert "18 of its 18 vertices are over 0.05 m from the surface" in warning
    assert "up to 0.3 m" in warning
    path, _ = _shot(tmp_path, z=0.51)
    assert not [w for w in build_scene(load_config(path), str(path)).warnings
                if "attachment to" in w]
