"""Deforming mesh colliders: animated points from USD time samples or a PC2 cache, their
surface velocity, continuous checks against moving triangles, and garments carried by them."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from pipeline.config import ConfigError, load_config
from pipeline.io.animation import (
    PointSamples,
    read_point_cache,
    read_usd_point_samples,
    write_usd_point_samples,
)
from pipeline.io.meshes import MeshError
from pipeline.scene import build_scene
from solvers.colliders import DeformingMeshCollider
from solvers.contact import ContactProjection
from solvers.model import State


def ball(n: int = 400, radius: float = 0.25):
    """A closed triangulated sphere (outward faces): unit directions (n, 3) and triangles."""
    i = np.arange(n) + 0.5
    phi, th = np.arccos(1 - 2 * i / n), np.pi * (1 + 5**0.5) * i
    u = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
    tris = ConvexHull(u).simplices.copy()
    normal = np.cross(u[tris[:, 1]] - u[tris[:, 0]], u[tris[:, 2]] - u[tris[:, 0]])
    flip = np.einsum("ij,ij->i", normal, u[tris].mean(axis=1)) < 0
    tris[flip] = tris[flip][:, [0, 2, 1]]
    return radius * u, tris


def smooth(a):
    a = np.clip(a, 0.0, 1.0)
    return a * a * (3 - 2 * a)


def write_pc2(path, samples: PointSamples):
    header = np.zeros((), [("magic", "S12"), ("version", "<i4"), ("num_points", "<i4"),
                           ("start_frame", "<f4"), ("sample_rate", "<f4"),
                           ("num_samples", "<i4")])
    header["magic"], header["version"] = b"POINTCACHE2", 1
    header["num_points"], header["num_samples"] = samples.points.shape[1], len(samples.frames)
    header["start_frame"] = samples.frames[0]
    header["sample_rate"] = samples.frames[1] - samples.frames[0]
    path.write_bytes(header.tobytes() + samples.points.astype("<f4").tobytes())


def write_obj(path, v, tris):
    path.write_text("".join(f"v {float(a)!r} {float(b)!r} {float(c)!r}\n" for a, b, c in v)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in tris))


# --------------------------------------------------------------------------- samples
def test_point_samples_interpolate_linearly_and_hold_outside():
    frames = np.array([1.0, 3.0, 4.0])
    pts = np.array([[[0.0, 0, 0]], [[2.0, 0, 0]], [[2.0, 1.0, 0]]])
    s = PointSamples(frames, pts)
    np.testing.assert_array_equal(s.at(2.0), [[1.0, 0, 0]])
    np.testing.assert_array_equal(s.at(3.5), [[2.0, 0.5, 0]])
    np.testing.assert_array_equal(s.at(0.0), pts[0])
    np.testing.assert_array_equal(s.at(9.0), pts[-1])
    np.testing.assert_array_equal(s.rate(2.0), [[1.0, 0, 0]])      # m per frame
    np.testing.assert_array_equal(s.rate(3.0), [[0.0, 1.0, 0]])
    np.testing.assert_array_equal(s.rate(5.0), [[0.0, 0, 0]])


def test_usd_time_samples_and_pc2_read_back_exactly(tmp_path):
    v, tris = ball(60)
    frames = np.arange(1.0, 6.0)
    pts = np.stack([v + [0.1 * f, 0, 0] for f in frames]).astype(np.float32).astype(float)
    samples = PointSamples(frames, pts)
    write_usd_point_samples(tmp_path / "b.usdc", tris, samples, 24.0)
    back = read_usd_point_samples(tmp_path / "b.usdc", scale=2.0)
    np.testing.assert_array_equal(back.frames, frames)
    np.testing.assert_array_equal(back.points, 2.0 * pts)
    write_pc2(tmp_path / "b.pc2", samples)
    cache = read_point_cache(tmp_path / "b.pc2")
    np.testing.assert_array_equal(cache.frames, frames)
    np.testing.assert_array_equal(cache.points, pts)


@pytest.mark.parametrize("damage, message", [
    (lambda raw: raw[:20], "too short"),
    (lambda raw: b"POINTCACHE3" + raw[11:], "not a POINTCACHE2 version 1 file"),
    (lambda raw: raw[:-12], "fewer samples than its header says"),
    # num_samples (bytes 28-31) set to -1
    (lambda raw: raw[:28] + b"\xff\xff\xff\xff" + raw[32:], "a negative count in its header"),
])
def test_a_damaged_point_cache_is_an_error_naming_the_file(tmp_path, damage, message):
    v, _ = ball(20)
    frames = np.arange(1.0, 4.0)
    write_pc2(tmp_path / "b.pc2", PointSamples(frames, np.stack([v] * len(frames))))
    path = tmp_path / "bad.pc2"
    path.write_bytes(damage((tmp_path / "b.pc2").read_bytes()))
    with pytest.raises(MeshError, match=message) as info:
        read_point_cache(path)
    assert str(path) in str(info.value)


# --------------------------------------------------------------------------- solver side
def _translating(v, tris, velocity):
    vel = np.asarray(velocity, float)
    return DeformingMeshCollider(tris, lambda t: v + vel * t,
                                 lambda t: np.broadcast_to(vel, v.shape))


def test_surface_velocity_and_distance_of_a_translating_ball():
    v, tris = ball(400, 0.25)
    col = _translating(v, tris, [0.5, 0.0, -0.2])
    x = np.array([[0.0, 0.0, 0.4], [0.5, 0.3, -0.1]])
    t = 0.6
    q = col.query(x, t)
    np.testing.assert_allclose(q.velocity, [[0.5, 0.0, -0.2]] * 2, rtol=1e-12)
    ref = col.at(0.0).signed_distance(x - np.array([0.5, 0.0, -0.2]) * t, 0.0)
    np.testing.assert_allclose(q.phi, ref, atol=1e-12)
    assert np.all(np.abs(q.phi - (np.linalg.norm(x - [0.3, 0.0, -0.12], axis=1) - 0.25))
                  < 0.01)       # the polyhedron is within 1 cm of the round ball


def test_surface_velocity_of_a_spinning_stretching_ball_is_that_of_the_closest_point():
    """Vertex velocities that differ (a linear field: spin about z at 1 rad/s and a stretch
    along x, ``v = p Wᵀ``): the surface velocity at a query is the field at its closest point
    on the surface, ``(x - φ n) Wᵀ``, which only the right barycentric weights give (a
    translation, above, is the same for any weights that sum to 1)."""
    v, tris = ball(400, 0.25)
    W = np.array([[0.3, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    col = DeformingMeshCollider(tris, lambda t: v + t * v @ W.T, lambda t: v @ W.T)
    x = np.array([[0.0, 0.0, 0.4], [0.5, 0.3, -0.1], [0.05, -0.31, 0.12], [0.2, 0.1, 0.05]])
    q = col.query(x, 0.0)
    foot = x - q.phi[:, None] * q.normal
    np.testing.assert_allclose(q.velocity, foot @ W.T, atol=1e-12)
    assert np.ptp(q.velocity, axis=0).max() > 0.2      # the points move differently


def test_a_body_sweeping_through_a_vertex_in_one_step_carries_it_out():
    """The ball moves 0.3 m in one step (more than its radius) through a resting vertex; the
    continuous check against the moving triangles puts it on the surface it met, the layer
    outside, moving no faster into the ball than its surface."""
    v, tris = ball(400, 0.1)
    col = _translating(v, tris, [3.0, 0.0, 0.0])
    h, d = 0.1, 0.01
    proj = ContactProjection([col], np.ones(1, bool), d)
    x0 = np.array([[0.15, 0.0, 0.0]])       # 5 cm in front of the ball
    old = State(x0, np.zeros((1, 3)), 0.0)
    new = proj.project(old, State(x0.copy(), np.zeros((1, 3)), h), h)
    phi = col.signed_distance(new.x, h)
    assert phi[0] == pytest.approx(d, abs=2e-3)
    assert new.x[0, 0] > 0.3 + 0.1          # ahead of the ball's centre at 0.3 m
    q = col.query(new.x, h)
    assert (new.v - q.velocity)[0] @ q.normal[0] >= -1e-12
    # its work counter goes into a checkpoint and back (a resumed bake reports the whole
    # bake's); the state of another part, or an older checkpoint's, is refused by name
    assert proj.n_projected == 1
    fresh = ContactProjection([col], np.ones(1, bool), d)
    fresh.set_state(proj.get_state())
    assert fresh.n_projected == 1
    with pytest.raises(ValueError, match="ContactProjection: state keys"):
        fresh.set_state({})


# --------------------------------------------------------------------------- shots
SHOT = """shot: {name}
fps: 24
frames: {{start: 1, end: 40}}
substeps: 4
integrator: {{name: backward_euler}}
garments:
  - name: sheet
    grid: {{size: [0.6, 0.6], resolution: [17, 17], origin: [-0.3, -0.3, 0.78], plane: xy}}
    material: {{preset: cotton}}
colliders:
  - {{name: body, type: mesh, {body}, thickness: 0.01, friction: 0.8}}
outputs: [npz, usd]
"""


def _body_samples():
    """The ball at z = 0.5 m moving 0.3 m along x over frames 1-24 (smoothstep), then still."""
    v, tris = ball(400, 0.25)
    frames = np.arange(1.0, 41.0)
    shift = 0.3 * smooth((frames - 1) / 23)
    pts = np.stack([v + [s, 0.0, 0.5] for s in shift]).astype(np.float32).astype(float)
    return tris, PointSamples(frames, pts)


def _bake(path):
    cfg = load_config(path)
    scene = build_scene(cfg, str(path))
    col = next(c for t in scene.model.terms if t.name == "contact" for c in t.colliders)
    integ = scene.make_integrator()
    s = scene.model.initial_state()
    x0, worst, frames = s.x.copy(), np.inf, [s.x.copy()]
    for _ in range(cfg.frames.end - cfg.frames.start):
        for _ in range(cfg.substeps):
            s = integ.step(s, scene.dt)
            worst = min(worst, float(col.signed_distance(s.x, s.t).min()))
        frames.append(s.x.copy())
    return x0, np.array(frames), worst, scene


@pytest.fixture(scope="module")
def carried(tmp_path_factory):
    folder = tmp_path_factory.mktemp("carried")
    tris, samples = _body_samples()
    write_usd_point_samples(folder / "body.usda", tris, samples, 24.0)
    write_obj(folder / "body.obj", samples.points[0], tris)
    write_pc2(folder / "body.pc2", samples)
    (folder / "usd.yaml").write_text(SHOT.format(name="usd", body="path: body.usda"))
    (folder / "pc2.yaml").write_text(SHOT.format(name="pc2",
                                                 body="path: body.obj, cache: body.pc2"))
    return folder, samples, _bake(folder / "usd.yaml")


def test_a_translating_body_carries_the_garment_and_is_never_entered(carried):
    """The sheet falls on the ball and is carried with it: the ball moves 0.3 m, the sheet's
    mean x follows to within 1 cm, and no vertex ever gets inside the ball by more than the
    contact thickness (1 cm) at any substep."""
    _, _, (x0, frames, worst, _) = carried
    moved = frames[-1].mean(axis=0) - x0.mean(axis=0)
    assert moved[0] == pytest.approx(0.3, abs=0.01)
    assert abs(moved[1]) < 0.005
    assert worst > -0.01


def test_a_pc2_cache_animates_the_obj_like_the_usd_samples(carried):
    """The same animation as a PC2 cache on an OBJ bakes to the same positions bit for bit
    (both store float32 points)."""
    folder, _, (_, frames, _, _) = carried
    _, frames_pc2, _, _ = _bake(folder / "pc2.yaml")
    np.testing.assert_array_equal(frames_pc2, frames)


def test_the_moving_body_is_written_to_the_usd_stage(carried, tmp_path):
    from pxr import Usd, UsdGeom

    from pipeline.api import run_shot

    folder, samples, _ = carried
    cfg = (folder / "usd.yaml").read_text().replace("end: 40", "end: 6")
    path = folder / "short.yaml"
    path.write_text(cfg)
    run_shot(path, tmp_path)
    stage = Usd.Stage.Open(str(tmp_path / "usd" / "usd.usdc"))
    geom = next(p for p in stage.Traverse()
                if p.GetCustomDataByKey("muslin:collider_kind") == "mesh")
    attr = UsdGeom.Mesh(geom).GetPointsAttr()
    assert list(attr.GetTimeSamples()) == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    for f in (1, 4, 6):
        np.testing.assert_array_equal(np.asarray(attr.Get(f)), samples.points[f - 1])


def test_animation_config_errors_name_their_key(tmp_path):
    tris, samples = _body_samples()
    write_obj(tmp_path / "body.obj", samples.points[0], tris)
    short = PointSamples(samples.frames, samples.points[:, :-3])
    write_pc2(tmp_path / "bad.pc2", short)
    (tmp_path / "a.yaml").write_text(SHOT.format(name="a", body="path: body.obj, cache: bad.pc2"))
    with pytest.raises(ConfigError, match=r"colliders\.0\.cache.*397 points.*400 vertices"):
        build_scene(load_config(tmp_path / "a.yaml"), str(tmp_path / "a.yaml"))
    write_pc2(tmp_path / "ok.pc2", samples)
    text = SHOT.format(name="b", body="path: body.obj, cache: ok.pc2, "
                       "motion: {translate: [0, 0, 1]}")
    (tmp_path / "b.yaml").write_text(text)
    with pytest.raises(ConfigError, match=r"colliders\.0\.motion.*no rigid motion"):
        build_scene(load_config(tmp_path / "b.yaml"), str(tmp_path / "b.yaml"))


# --------------------------------------------------------------------------- studio files
def _rising(path, frames, tcps=None, up="Z"):
    """A 1 m square (two triangles) at height 0.5 m of the file's up axis, rising 0.02 m a
    time code over ``frames``; the stage says ``tcps`` time codes a second if given."""
    from pxr import Usd, UsdGeom

    flat = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    height = 0.5 + 0.02 * (np.asarray(frames, float) - frames[0])
    if up == "Z":
        pts = np.stack([np.column_stack([flat, np.full(4, z)]) for z in height])
    else:   # Y up: the square lies in x-z
        pts = np.stack([np.column_stack([flat[:, 0], np.full(4, z), -flat[:, 1]])
                        for z in height])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    write_usd_point_samples(path, tris, PointSamples(np.asarray(frames, float), pts), 24.0)
    stage = Usd.Stage.Open(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up == "Y" else UsdGeom.Tokens.z)
    if tcps is not None:
        stage.SetTimeCodesPerSecond(tcps)
    stage.GetRootLayer().Save()
    return tris, pts


BODY_SHOT = """shot: s
fps: {fps}
frames: {{start: 1, end: 24}}
garments:
  - name: sheet
    grid: {{size: [0.2, 0.2], resolution: [3, 3], origin: [-0.1, -0.1, 1.5], plane: xy}}
    material: {{preset: cotton}}
colliders:
  - {{name: body, type: mesh, {body}}}
outputs: [npz]
"""


def _body_collider(tmp_path, body, fps=24):
    (tmp_path / "s.yaml").write_text(BODY_SHOT.format(fps=fps, body=body))
    scene = build_scene(load_config(tmp_path / "s.yaml"), str(tmp_path / "s.yaml"))
    col = next(c for t in scene.model.terms if t.name == "contact" for c in t.colliders)
    return col, scene


def test_a_y_up_animated_body_stands_as_its_mesh_does(tmp_path):
    """A Y-up stage's time-sampled body, and the same body as an OBJ with ``up_axis: Y`` and
    a PC2 cache, are turned Z up like the mesh itself: the square stands 0.5 m high, not on
    its side (before, the animation's points stayed Y up: the body lay in a wall)."""
    pytest.importorskip("pxr")
    tris, pts = _rising(tmp_path / "body.usda", np.arange(1.0, 25.0), up="Y")
    col, _ = _body_collider(tmp_path, "path: body.usda")
    p = np.asarray(col.points(0.0))
    np.testing.assert_allclose(p[:, 2], 0.5, atol=1e-6)
    np.testing.assert_allclose(p[:, :2], [[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]],
                               atol=1e-6)
    write_obj(tmp_path / "body.obj", pts[0], tris)
    write_pc2(tmp_path / "body.pc2", PointSamples(np.arange(1.0, 25.0), pts))
    col2, _ = _body_collider(tmp_path, "path: body.obj, cache: body.pc2, up_axis: Y")
    np.testing.assert_allclose(np.asarray(col2.points(0.0)), p, atol=1e-6)
    np.testing.assert_allclose(np.asarray(col2.points(0.5)), np.asarray(col.points(0.5)),
                               atol=1e-6)


def test_usd_time_codes_are_seconds_at_the_stage_rate(tmp_path):
    """A body authored at 24 time codes a second (rising 0.48 m/s) in a 48 fps shot rises
    0.48 m/s: time code c is c / 24 s, shot frame f is f / 48 s. Before, time code was taken
    as shot frame and the body rose twice as fast."""
    pytest.importorskip("pxr")
    _rising(tmp_path / "body.usda", np.arange(0.0, 49.0), tcps=24.0)
    col, _ = _body_collider(tmp_path, "path: body.usda", fps=48)
    rise = np.asarray(col.points(0.25))[:, 2] - np.asarray(col.points(0.0))[:, 2]
    np.testing.assert_allclose(rise, 0.48 * 0.25, atol=1e-6)
    np.testing.assert_allclose(np.asarray(col.velocities(0.3))[:, 2], 0.48, atol=1e-6)


def test_an_animation_outside_the_shot_is_a_warning(tmp_path):
    """A body cached at frames 1001-1024 in a shot of frames 1-24 would stand still at its
    first pose all shot: a warning names the collider and both ranges; one covering part
    of the shot says where it holds."""
    pytest.importorskip("pxr")
    _rising(tmp_path / "body.usda", np.arange(1001.0, 1025.0))
    _, scene = _body_collider(tmp_path, "path: body.usda")
    (w,) = [w for w in scene.warnings if "collider body" in w]
    assert "1001" in w and "1024" in w and "1-24" in w and "still" in w
    _rising(tmp_path / "half.usda", np.arange(1.0, 13.0))
    _, scene = _body_collider(tmp_path, "path: half.usda")
    (w,) = [w for w in scene.warnings if "collider body" in w]
    assert "frames 1-12" in w and "holds" in w
    _rising(tmp_path / "full.usda", np.arange(1.0, 25.0))
    _, scene = _body_collider(tmp_path, "path: full.usda")
    assert not [w for w in scene.warnings if "collider body" in w]


def test_a_body_whose_object_transform_is_keyed_moves_with_it(tmp_path):
    """Blender exports an animated object as keyed transform ops on an Xform above a mesh
    with static points (no default value): the body was read as static, at the identity
    (50 cm below where the animation starts: the cloth never met it). Its samples are now
    the transform's, its rest the first pose."""
    pytest.importorskip("pxr")
    from pxr import Gf, Usd, UsdGeom

    from pipeline.io.meshes import load_mesh

    path = tmp_path / "body.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    xf = UsdGeom.Xform.Define(stage, "/Body")
    op = xf.AddTranslateOp()
    op.Set(Gf.Vec3d(0, 0, 0.5), 1.0)
    op.Set(Gf.Vec3d(0, 1.0, 0.5), 25.0)
    mesh = UsdGeom.Mesh.Define(stage, "/Body/geom")
    mesh.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)])
    mesh.CreateFaceVertexCountsAttr([4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    stage.GetRootLayer().Save()
    samples = read_usd_point_samples(path)
    np.testing.assert_array_equal(samples.frames, [1.0, 25.0])
    np.testing.assert_allclose(samples.points[0, :, 2], 0.5)
    np.testing.assert_allclose(samples.points[1] - samples.points[0],
                               np.broadcast_to([0, 1.0, 0], (4, 3)))
    np.testing.assert_allclose(load_mesh(path).vertices[:, 2], 0.5)
