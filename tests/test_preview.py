"""Previews: depth-correct drawing (closed-form blending), framing, the preview config section,
and the example shots filling their panels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.config import ConfigError, load_config
from pipeline.config.schema import PreviewConfig
from pipeline.exporters import FrameData, GarmentTopology, ShotInfo, make_exporter
from pipeline.exporters.base import vertex_normals
from pipeline.exporters.preview import COLLIDER_ALPHA
from pipeline.exporters.render import Camera, Renderer, Surface, frame_camera
from pipeline.scene.colliders import _uv_sphere

ROOT = Path(__file__).resolve().parents[1]
WHITE = (1.0, 1.0, 1.0)
SIZE = (160, 120)


def square(z: float, half: float = 1.0, n: int = 9):
    """A flat n-by-n vertex square in the plane ``z``, facing +z: (vertices, faces)."""
    u = np.linspace(-half, half, n)
    x, y = np.meshgrid(u, u, indexing="xy")
    v = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), \
        idx[1:, :-1].ravel()
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def sphere(center, radius: float):
    v, f = _uv_sphere(16, 32)
    return v * radius + np.asarray(center, float), f


@pytest.fixture(scope="module")
def renderer():
    r = Renderer()
    yield r
    r.release()


# The camera looks down the z axis at the origin: z = +3 is in front of the cloth at z = 0.
CAMERA = Camera(np.array([0.0, 0.0, 3.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]), 40.0)


def cloth_surface():
    v, f = square(0.0)
    return Surface(v, vertex_normals(v, f), f, (0.85, 0.45, 0.35), (0.5, 0.3, 0.2))


def collider_surface(z: float):
    v, f = sphere((0.0, 0.0, z), 0.3)
    return Surface(v, vertex_normals(v, f), f, (0.6, 0.65, 0.75), (0.5, 0.5, 0.6),
                   COLLIDER_ALPHA, two_sided=False)


def test_collider_in_front_blends_over_the_cloth(renderer):
    cloth, ball = cloth_surface(), collider_surface(1.0)
    A = renderer.render(SIZE, CAMERA, [cloth], samples=0).astype(int)        # cloth alone
    B = renderer.render(SIZE, CAMERA, [ball], samples=0).astype(int)         # ball over white
    C = renderer.render(SIZE, CAMERA, [cloth, ball], samples=0).astype(int)  # both
    # Over-blending: B = a S + (1 - a) W and C = a S + (1 - a) A, so C - B = (1 - a)(A - W);
    # each side is rounded to 8 bits once, hence the 2-level tolerance.
    centre = (slice(55, 65), slice(75, 85))
    expected = (1 - COLLIDER_ALPHA) * (A[centre] - 255)
    np.testing.assert_allclose(C[centre] - B[centre], expected, atol=2)
    # ... and the cloth does show: the blend differs from the ball over white by tens of levels
    assert np.abs(C[centre] - B[centre]).max() > 30


def test_collider_behind_the_cloth_is_hidden(renderer):
    cloth, ball = cloth_surface(), collider_surface(-1.0)
    A = renderer.render(SIZE, CAMERA, [cloth])
    C = renderer.render(SIZE, CAMERA, [cloth, ball])
    assert np.array_equal(A, C)   # the square covers the ball's whole silhouette
    # the ball alone would be seen there: the test would fail if depth were ignored
    B = renderer.render(SIZE, CAMERA, [ball])
    assert (np.abs(B.astype(int) - 255).max(axis=2) > 8).sum() > 100


def test_frame_camera_holds_the_points_tightly():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(200, 3)) * [2.0, 0.5, 1.0] + [1.0, -2.0, 0.5]
    up = np.array([0.0, 0.0, 1.0])
    for azimuth, elevation, aspect in ((-75, 30, 4 / 3), (20, 5, 0.75), (150, 60, 16 / 9)):
        cam = frame_camera(pts, up, azimuth, elevation, 30.0, aspect, margin=0.05)
        near, far = cam.depth_range(pts)
        q = np.hstack([pts, np.ones((len(pts), 1))]) @ cam.matrix(aspect, near, far).T
        ndc = np.abs(q[:, :2] / q[:, 3:4])
        assert ndc.max() <= 0.95 + 1e-9
        # tight: the farthest point touches the margin along x or y
        assert ndc.max() == pytest.approx(0.95, abs=1e-6)


def moving_shot(travel: float, n: int = 48) -> tuple[ShotInfo, list[FrameData]]:
    """A small square moving ``travel`` m along +x at constant speed over ``n`` frames."""
    v, f = square(1.0, half=0.3, n=5)
    g = GarmentTopology("cloth", f.astype(np.int32), v, None, np.array([0]))
    info = ShotInfo("moving", 24.0, 1, n, (g,))
    frames = [FrameData(k + 1, (v + [travel * k / (n - 1), 0, 0],), 0, 0, 0, 0, None)
              for k in range(n)]
    return info, frames


def test_camera_follows_travelling_cloth_only(tmp_path):
    for travel, follows in ((3.0, True), (0.1, False)):
        info, frames = moving_shot(travel)
        ex = make_exporter("preview", tmp_path / str(travel),
                           settings=PreviewConfig(video_fps=None))
        ex.begin(info)
        for fd in frames:
            ex.write_frame(fd)
        assert ex.follows() is follows
        cams = ex._cameras(ex._framed_points())
        if follows:
            # away from the ends the smoothing window is symmetric, so on a constant-speed
            # path the target moves exactly as the cloth does; the view stays the same
            moved = cams[30].target - cams[15].target
            np.testing.assert_allclose(moved, [travel * 15 / 47, 0, 0], atol=1e-9)
            np.testing.assert_allclose(cams[47].eye - cams[47].target,
                                       cams[0].eye - cams[0].target)
        else:
            assert np.array_equal(cams[0].eye, cams[47].eye)
        ex.abort()


# ---- config --------------------------------------------------------------------------------

SHOT = """\
shot: s
frames: {start: 1, end: 10}
garments:
  - name: g
    grid: {size: [1, 1], resolution: [3, 3]}
    material: {preset: cotton}
colliders:
  - {name: ball, type: sphere, center: [0, 0, 0], radius: 0.1}
preview:
  camera: {azimuth: 10}
"""


@pytest.mark.parametrize("line, key, message", [
    ("camera: {azimut: 10}", "preview.camera.azimut", "did you mean 'azimuth'?"),
    ("frames: [1, 11]", "preview.frames.1", "outside the shot's range 1..10"),
    ("colliders: [ball, bal]", "preview.colliders.1", "no collider named 'bal'"),
    ("resolution: [32, 100]", "preview.resolution.0", "greater than or equal to 64"),
    ("camera: {elevation: 95}", "preview.camera.elevation", "less than or equal to 89"),
    ("background: [1, 1, 2]", "preview.background.2", "less than or equal to 1"),
])
def test_preview_config_errors_name_the_key(tmp_path, line, key, message):
    path = tmp_path / "s.yaml"
    path.write_text(SHOT.replace("camera: {azimuth: 10}", line))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    err = info.value
    assert err.key_path == key and message in err.message and err.line == 10, str(err)


def test_preview_defaults_and_hash(tmp_path):
    from pipeline.config import config_hash

    path = tmp_path / "s.yaml"
    path.write_text(SHOT)
    cfg = load_config(path)
    pv = cfg.preview
    assert (pv.camera.azimuth, pv.camera.elevation, pv.camera.fov) == (10.0, 30.0, 30.0)
    assert pv.resolution is None and pv.frames == 9 and pv.colliders == "all" and pv.grid
    # how a bake is drawn is not what it computes: the hash ignores the preview section
    other = load_config(path, ["preview.camera.azimuth=45", "preview.grid=false"])
    assert config_hash(other) == config_hash(cfg)
    assert config_hash(load_config(path, ["fps=25"])) != config_hash(cfg)


# ---- the example shots ---------------------------------------------------------------------

def panels(img: np.ndarray, rows: int, cols: int):
    h, w = img.shape[0] // rows, img.shape[1] // cols
    for r in range(rows):
        for c in range(cols):
            yield img[r * h:(r + 1) * h, c * w:(c + 1) * w][1:, 1:]   # less the separators


@pytest.mark.slow
@pytest.mark.parametrize("shot", ["cape", "tablecloth", "sphere_drape"])
def test_example_shots_fill_a_quarter_of_every_panel(shot, tmp_path):
    """Cloth and colliders (no grid, no labels: the scene alone) cover at least a quarter
    of every contact-sheet panel, each frame under the one camera of the shot."""
    import imageio.v3 as iio

    from pipeline.api import run_shot

    report = run_shot(ROOT / "configs" / f"{shot}.yaml", tmp_path, overrides=[
        "outputs=[preview]", "preview.grid=false", "preview.labels=false",
        "preview.video=false"])
    assert report["status"] == "ok"
    img = iio.imread(tmp_path / shot / f"{shot}_preview.png")[..., :3].astype(int)
    fill = [float((np.abs(p - 255).max(axis=2) > 8).mean()) for p in panels(img, 3, 3)]
    assert min(fill) >= 0.25, fill


def test_body_behind_the_shirt_is_hidden_and_its_head_is_drawn(tmp_path):
    """On the dressed mannequin of the README's benchmark, one frame seen by a fixed camera
    with and without the body: where the shirt covers the chest the pixels are identical
    (the body behind it is hidden per pixel), where only the head is they are not."""
    import imageio.v3 as iio
    from models import shirt_on_body

    from pipeline.api import run_shot
    from pipeline.exporters.preview import project

    cfg = shirt_on_body(tmp_path, frames=2)
    eye, target, size = (1.0, -2.6, 1.5), (0.0, 0.0, 1.3), (240, 320)
    view = [f"preview.camera.position={list(eye)}", f"preview.camera.target={list(target)}",
            f"preview.resolution={list(size)}", "preview.frames=[1]", "preview.video=false",
            "preview.grid=false", "preview.labels=false", "outputs=[preview]"]
    images = {}
    for drawn in ("all", "none"):
        run_shot(cfg, tmp_path / drawn, overrides=view + [f"preview.colliders={drawn}"])
        images[drawn] = iio.imread(tmp_path / drawn / "shirt_on_body" /
                                   "shirt_on_body_preview.png")[..., :3]
    cam = Camera(np.array(eye), np.array(target), np.array([0.0, 0.0, 1.0]), 30.0)
    (cx, cy), (hx, hy) = project(cam, np.array([[0.0, -0.14, 1.25], [0.0, -0.05, 1.70]]),
                                 *size).round().astype(int)
    chest = (slice(cy - 4, cy + 5), slice(cx - 4, cx + 5))
    head = (slice(hy - 3, hy + 4), slice(hx - 3, hx + 4))
    assert np.array_equal(images["all"][chest], images["none"][chest])
    assert (images["none"][chest].astype(int).sum(axis=2) < 600).all()   # the shirt is there
    assert (images["none"][head] == 255).all()                           # nothing without it
    assert (images["all"][head].astype(int).sum(axis=2) < 700).all()     # the head, drawn


def test_sheet_frames_fall_on_movie_frames():
    """Evenly spaced panels, first and last frame included, the others on the movie's step
    so that the movie reuses their drawings."""
    from pipeline.exporters.preview import sheet_indices

    assert sheet_indices(48, 9, 1, 2) == [0, 6, 12, 18, 24, 30, 36, 42, 47]
    assert sheet_indices(60, 9, 1, 2) == [0, 8, 14, 22, 30, 36, 44, 52, 59]
    assert sheet_indices(6, 9, 1) == [0, 1, 2, 3, 4, 5]          # fewer frames than panels
    assert sheet_indices(60, (1, 30, 60), 1, 2) == [0, 29, 59]   # frame numbers as given
    # the movie's step would put two panels on one frame: the nearest frames instead, so the
    # sheet has the panels asked for (it had 6 of 9 and 5 of 9)
    assert sheet_indices(10, 9, 1, 2) == [0, 1, 2, 3, 4, 6, 7, 8, 9]
    assert sheet_indices(48, 9, 1, 12) == [0, 6, 12, 18, 24, 29, 35, 41, 47]
