"""Preview backend: ``<shot>_preview.png`` contact sheet and ``<shot>_preview.mp4`` (or ``.gif``).

A quick look at a shot without a DCC, drawn by :mod:`pipeline.exporters.render` (OpenGL,
headless): lit two-sided cloth, colliders semi-transparent and depth-tested against it (one in
front lets the cloth show through, one behind is hidden by it), pins as red dots, a ground
grid, and the shot name and frame number on each panel. What is drawn is set by the shot's
``preview`` section (``ShotInfo.preview``): camera, panel size, which frames, which
colliders, background, grid, movie.

The default camera looks from the configured azimuth and elevation and stands just far
enough away to hold the cloth over every frame and the drawn colliders at every kept frame
(infinite planes are not framed: a horizontal one becomes the ground grid), so nothing leaves
the picture and motion is not hidden by re-framing. Framing needs the whole shot, so drawing
happens in ``close``; until then only the frames to be drawn are kept (float32).

The movie is an MP4 (H.264) through imageio-ffmpeg; without it a GIF through Pillow. Output
is not byte-deterministic (encoders); the tests check what the pictures show instead.

``moderngl``, ``PIL`` and ``imageio`` are imported inside the methods: importing this module
stays cheap.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import math
import queue
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from pipeline.exporters.base import FileExporter, FrameData, merge_topology, vertex_normals
from pipeline.exporters.render import (
    Camera,
    Renderer,
    Surface,
    flat_mesh,
    frame_camera,
    horizontal_axes,
    view_direction,
)
from pipeline.scene.info import ColliderInfo, ShotInfo

_GARMENT_RGB = np.array(
    [(0.86, 0.45, 0.33), (0.30, 0.52, 0.85), (0.42, 0.70, 0.38), (0.90, 0.74, 0.30)]
)
_COLLIDER_RGB = (0.62, 0.66, 0.74)
COLLIDER_ALPHA = 0.55
_PIN_RGB = (220, 25, 25)
# multisampling of the movie's frames: the H.264 encoding softens the edges anyway, so they
# are drawn without (the contact sheet has four samples)
VIDEO_SAMPLES = 0
# cloth vertices per frame that the default camera frames (the box corners are added)
FRAMED_VERTICES = 2000
# the default panel: this wide [px], its height from the scene's shape within these aspects
AUTO_WIDTH = 480
AUTO_ASPECT = (0.75, 16 / 9)
# shapes shaded facet by facet (their edges are real); the others get smooth normals
_FLAT_KINDS = ("box", "plane")


def ffmpeg_available() -> bool:
    """True if imageio-ffmpeg is installed and finds an ffmpeg binary."""
    if importlib.util.find_spec("imageio_ffmpeg") is None:
        return False
    import imageio_ffmpeg

    try:
        imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError:  # its documented "no binary found" error: fall back to GIF
        return False
    return True


def sheet_indices(n_frames: int, frames, frame_start: int, stride: int = 1) -> list[int]:
    """Frame indices (0-based in the shot) of the contact-sheet panels.

    ``frames`` is a count (evenly spaced, first and last included, the others on the
    nearest multiple of ``stride``, the movie's step, so that the movie reuses those panels,
    unless two would land on one: then on the nearest frame, so that the sheet has as many
    panels as asked, or as the shot has frames) or a tuple of frame numbers.
    """
    if isinstance(frames, int):
        count = min(frames, n_frames)
        k = np.linspace(0, n_frames - 1, count)
        snapped = k.copy()
        snapped[1:-1] = np.round(k[1:-1] / stride) * stride
        for pick in (snapped, k):   # rounding k itself never merges two (spacing >= 1)
            out = sorted(set(np.clip(pick.round().astype(int), 0, n_frames - 1).tolist()))
            if len(out) == count:
                return out
        return out
    return [f - frame_start for f in frames]


def nice_step(length: float) -> float:
    """A round grid spacing (1, 2 or 5 times a power of ten) giving about 8 cells over
    ``length`` [m]."""
    raw = max(length, 1e-6) / 8
    p = 10 ** math.floor(math.log10(raw))
    return p * min((1, 2, 5, 10), key=lambda m: abs(m * p - raw))


class PreviewExporter(FileExporter):
    """Writes ``<shot>_preview.png`` and ``<shot>_preview.mp4`` (``.gif`` without ffmpeg).

    Parameters
    ----------
    out_dir : Path
        Output directory.
    settings : PreviewConfig, optional
        Overrides the shot's own ``ShotInfo.preview``.
    """

    def __init__(self, out_dir: Path, *, settings=None) -> None:
        super().__init__(out_dir)
        self._settings = settings
        self._video_ext = ".mp4"

    @property
    def settings(self):
        """The preview settings in force: the constructor's, else the shot's, else the
        defaults."""
        return _settings(self._settings, self.info)

    @property
    def layout(self) -> tuple[int, int]:
        """Contact sheet (rows, columns)."""
        n = len(self._sheet)
        cols = self.settings.columns or math.ceil(math.sqrt(n))
        cols = min(cols, n)
        return math.ceil(n / cols), cols

    @property
    def sheet_size(self) -> tuple[int, int]:
        """Contact sheet (width, height) [px]; known once ``close`` has framed the shot."""
        rows, cols = self.layout
        w, h = self.size
        return cols * w, rows * h

    def _outputs(self, info: ShotInfo) -> list[Path]:
        outs = [self.out_dir / f"{info.shot}_preview.png"]
        pv = _settings(self._settings, info)
        if pv.video:
            self._video_ext = ".mp4" if ffmpeg_available() else ".gif"
            outs.append(self.out_dir / f"{info.shot}_preview{self._video_ext}")
        return outs

    def _begin(self, info: ShotInfo) -> None:
        pv = self.settings
        self._topo = merge_topology(info.garments)
        n = self.n_frames
        self._stride = 1 if pv.video_fps is None else max(1, round(info.fps / pv.video_fps))
        self._sheet = sheet_indices(n, pv.frames, info.frame_start,
                                    self._stride if pv.video else 1)
        self._panels: dict[int, np.ndarray] = {}   # the sheet's panels, for the movie too
        self._kept: dict[int, np.ndarray] = {}  # frame index in shot -> (N, 3) float32
        self._static: dict[str, object] = {}    # static collider name -> its Surface
        names = None if isinstance(pv.colliders, str) else set(pv.colliders)
        self._colliders: list[ColliderInfo] = [
            c for c in info.colliders
            if pv.colliders != "none" and (names is None or c.name in names)]
        self.size = pv.resolution
        # Fail before the bake, not after it, where no OpenGL context can be had.
        self._renderer = Renderer()

    def _write(self, data: FrameData) -> None:
        assert self.info is not None
        p = np.concatenate(data.positions)
        k = data.frame - self.info.frame_start
        if k in self._sheet or (self.settings.video and k % self._stride == 0):
            self._kept[k] = p.astype(np.float32)

    # ---- scene ---------------------------------------------------------------------------

    @property
    def up(self) -> np.ndarray:
        assert self.info is not None
        return np.array([0.0, 0.0, 1.0]) if self.info.up_axis == "Z" else np.array([0, 1.0, 0])

    def _framed_points(self) -> dict[int, np.ndarray]:
        """Per kept frame, the points the default camera must hold there: the cloth's
        vertices (at most ``FRAMED_VERTICES`` of them, evenly picked) and the bounded
        colliders' display vertices (infinite planes are left out)."""
        assert self.info is not None
        out = {}
        for k, p in self._kept.items():
            step = max(1, len(p) // FRAMED_VERTICES)
            pts = [np.asarray(p[::step], float), p.min(axis=0)[None], p.max(axis=0)[None]]
            pts += [c.world_vertices(k / self.info.fps) for c in self._colliders
                    if c.kind != "plane"]
            out[k] = np.concatenate(pts)
        return out

    def _cloth_centres(self) -> dict[int, np.ndarray]:
        return {k: 0.5 * (p.min(axis=0) + p.max(axis=0)) for k, p in self._kept.items()}

    def follows(self) -> bool:
        """Whether the camera moves with the cloth (``camera.follow``; ``auto``: when the
        cloth's bounding-box centre travels farther than half its largest extent)."""
        cam = self.settings.camera
        if cam.position is not None or cam.target is not None:
            return False
        if cam.follow != "auto":
            return bool(cam.follow)
        centres = np.array(list(self._cloth_centres().values()))
        size = max(float(np.linalg.norm(np.ptp(p, axis=0))) for p in self._kept.values())
        travel = float(np.linalg.norm(centres - centres[0], axis=1).max())
        return travel > 0.5 * size

    def _auto_size(self, framed: dict[int, np.ndarray], follow: bool) -> tuple[int, int]:
        """``AUTO_WIDTH`` wide, as high as the scene's projected shape asks (its extents across
        the view, of each frame when the camera follows, else of the whole shot)."""
        cam = self.settings.camera
        if cam.position is not None:
            eye = np.asarray(cam.position, float)
            target = np.asarray(cam.target, float) if cam.target is not None else \
                np.concatenate(list(framed.values())).mean(axis=0)
            d = eye - target
        else:
            d = view_direction(self.up, cam.azimuth, cam.elevation)
        right, vup, _ = Camera(d, np.zeros(3), self.up, cam.fov).basis()
        groups = framed.values() if follow else [np.concatenate(list(framed.values()))]
        wide = max(float(np.ptp(p @ right)) for p in groups)
        high = max(float(np.ptp(p @ vup)) for p in groups)
        aspect = float(np.clip(wide / max(high, 1e-9), *AUTO_ASPECT))
        return AUTO_WIDTH, 2 * round(AUTO_WIDTH / aspect / 2)

    def _cameras(self, framed: dict[int, np.ndarray]) -> dict[int, Camera]:
        """The camera of every kept frame (one and the same unless it follows the cloth)."""
        assert self.info is not None
        cam = self.settings.camera
        follow = self.follows()
        if self.size is None:
            self.size = self._auto_size(framed, follow)
        w, h = self.size
        keys = sorted(framed)
        everything = np.concatenate([framed[k] for k in keys])
        target = None if cam.target is None else np.asarray(cam.target, float)
        if cam.position is not None:
            if target is None:
                target = 0.5 * (everything.min(axis=0) + everything.max(axis=0))
            fixed = Camera(np.asarray(cam.position, float), target, self.up, cam.fov)
            return dict.fromkeys(keys, fixed)
        args = (self.up, cam.azimuth, cam.elevation, cam.fov, w / h)
        if not follow:
            fixed = frame_camera(everything, *args, target=target)
            return dict.fromkeys(keys, fixed)
        # each frame centred on its own content, the targets smoothed so that the camera
        # glides, and one distance for all: the farthest any frame needs
        centres = np.array([frame_camera(framed[k], *args).target for k in keys])
        # mean over the kept frames within a quarter second either side
        ks = np.asarray(keys, float)
        near = np.abs(ks[:, None] - ks[None, :]) <= 0.25 * self.info.fps
        smooth = (near @ centres) / near.sum(axis=1, keepdims=True)
        dist = max(float(np.linalg.norm(frame_camera(framed[k], *args, target=c).eye - c))
                   for k, c in zip(keys, smooth))
        d = view_direction(self.up, cam.azimuth, cam.elevation)
        return {k: Camera(c + dist * d, c, self.up, cam.fov) for k, c in zip(keys, smooth)}

    def _ground(self, framed: np.ndarray):
        """(ground height along up [m], the horizontal plane collider drawn as it, or None).

        A horizontal plane collider is the ground; without one the grid lies under the
        lowest framed point."""
        up = self.up
        for c in self._colliders:
            if c.kind == "plane" and abs(float(np.dot(c.params["normal"], up))) > 0.999:
                R, p = c.pose(0.0)
                return float(np.dot(R @ np.asarray(c.params["point"]) + p, up)), c
        return float((framed @ up).min()), None

    def _grid_lines(self, framed: np.ndarray, height: float) -> np.ndarray:
        """Ground-grid segments (s, 2, 3) [m] around the framed scene."""
        up = self.up
        e1, e2 = horizontal_axes(up)
        u, v = framed @ e1, framed @ e2
        half = 0.75 * max(float(np.ptp(u)), float(np.ptp(v)), 1e-3) + 1e-9
        step = nice_step(2 * half)
        cu, cv = 0.5 * (u.min() + u.max()), 0.5 * (v.min() + v.max())
        us = np.arange(math.floor((cu - half) / step), math.ceil((cu + half) / step) + 1) * step
        vs = np.arange(math.floor((cv - half) / step), math.ceil((cv + half) / step) + 1) * step
        base = height * up
        segs = [[base + a * e1 + vs[0] * e2, base + a * e1 + vs[-1] * e2] for a in us]
        segs += [[base + us[0] * e1 + b * e2, base + us[-1] * e1 + b * e2] for b in vs]
        return np.asarray(segs, float)

    def _collider_surfaces(self, k: int, framed: np.ndarray, ground) -> list[Surface]:
        """The drawn colliders at shot frame index ``k``: rigid ones in their own frame,
        placed by their pose (so their buffers are uploaded once), deforming ones as they
        are at that time."""
        assert self.info is not None
        t = k / self.info.fps
        out = []
        for c in self._colliders:
            if c is ground:
                continue
            if c.points is None and c.name in self._static:
                out.append(dataclasses.replace(self._static[c.name], pose=c.pose(t)))
                continue
            if c.kind == "plane":
                # a finite square of an infinite plane, centred below the scene
                n = np.asarray(c.params["normal"], float)
                n = n / np.linalg.norm(n)
                q = np.asarray(c.params["point"], float)
                center, size = self._extent
                foot = center - np.dot(center - q, n) * n
                e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
                e1 /= np.linalg.norm(e1)
                e2 = np.cross(n, e1)
                v = foot + 0.75 * size * np.array([-e1 - e2, e1 - e2, e1 + e2, -e1 + e2])
                f = np.array([[0, 1, 2], [0, 2, 3]])
            else:
                v, f = c.local_vertices(t), np.asarray(c.faces)
            if c.kind in _FLAT_KINDS:
                pos, nrm = flat_mesh(v, f)
                faces = np.arange(len(pos)).reshape(-1, 3)
            else:
                pos, nrm, faces = v, vertex_normals(v, f), f
            # closed shapes show their outside only; a plane is seen from both sides
            surface = Surface(pos, nrm, faces, _COLLIDER_RGB,
                              tuple(0.8 * np.array(_COLLIDER_RGB)), COLLIDER_ALPHA,
                              two_sided=c.kind == "plane", key=("collider", c.name),
                              static=c.points is None, pose=c.pose(t))
            if c.points is None:
                self._static[c.name] = surface
            out.append(surface)
        return out

    def _cloth_surfaces(self, p: np.ndarray) -> list[Surface]:
        topo = self._topo
        out = []
        for g in range(len(topo.offsets) - 1):
            a, b = topo.offsets[g], topo.offsets[g + 1]
            fa, fb = topo.face_offsets[g], topo.face_offsets[g + 1]
            faces = topo.faces[fa:fb] - a
            pos = p[a:b]
            rgb = _GARMENT_RGB[g % len(_GARMENT_RGB)]
            back = 0.65 * rgb + 0.1
            out.append(Surface(pos, vertex_normals(pos, faces), faces, tuple(rgb),
                               tuple(back), key=("garment", g)))
        return out

    # ---- rendering -----------------------------------------------------------------------

    def _scene(self):
        per_frame = self._framed_points()
        cameras = self._cameras(per_frame)
        framed = np.concatenate(list(per_frame.values()))
        self._extent = (0.5 * (framed.min(axis=0) + framed.max(axis=0)),
                        float(np.ptp(framed, axis=0).max()))
        height, ground = self._ground(framed)
        lines = self._grid_lines(framed, height) if self.settings.grid else None
        return framed, cameras, ground, lines

    def _panel(self, k: int, framed, cameras, ground, lines, samples: int = 4):
        """One frame as an (h, w, 3) uint8 image with its label and pins."""
        from PIL import Image, ImageDraw

        assert self.info is not None
        camera = cameras[k]
        p = self._kept[k].astype(np.float64)
        surfaces = self._cloth_surfaces(p) + self._collider_surfaces(k, framed, ground)
        img = self._renderer.render(self.size, camera, surfaces, lines,
                                    background=tuple(self.settings.background),
                                    samples=samples)
        pil = Image.fromarray(img)
        draw = ImageDraw.Draw(pil, "RGBA")
        w, h = pil.size
        pins = p[self._topo.pinned]
        if len(pins):
            xy = project(camera, pins, w, h)
            r = max(2.0, h / 140)
            for x, y in xy:
                draw.ellipse((x - r, y - r, x + r, y + r), fill=_PIN_RGB)
        if self.settings.labels:
            label = f"{self.info.shot}   frame {self.info.frame_start + k}"
            xy, font = (int(0.03 * w), int(0.025 * h)), _font(max(12, h // 20))
            box = draw.textbbox(xy, label, font=font)
            pad = max(2, h // 120)
            # a light translucent plate keeps the label readable over the scene
            draw.rectangle((box[0] - pad, box[1] - pad, box[2] + pad, box[3] + pad),
                           fill=(255, 255, 255, 150))
            draw.text(xy, label, fill=(20, 20, 20), font=font)
        return np.asarray(pil)

    def _render_sheet(self, scene) -> np.ndarray:
        """The contact sheet, (rows h, cols w, 3) uint8."""
        rows, cols = self.layout
        w, h = self.size
        sheet = np.empty((rows * h, cols * w, 3), np.uint8)
        sheet[:] = (np.asarray(self.settings.background) * 255).round().astype(np.uint8)
        for i, k in enumerate(self._sheet):
            r, c = divmod(i, cols)
            self._panels[k] = self._panel(k, *scene)
            sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = self._panels[k]
        # thin separators so panels read as panels on any background
        sheet[np.arange(1, rows) * h, :] = 160
        sheet[:, np.arange(1, cols) * w] = 160
        return sheet

    def _video_frames(self, scene):
        """The movie's frames, (h, w, 3) uint8 each, w and h cut to even numbers (H.264 with
        yuv420p needs them)."""
        keys = [k for k in sorted(self._kept) if k % self._stride == 0]
        w, h = self.size
        for k in keys:
            img = self._panels.get(k)
            if img is None:
                img = self._panel(k, *scene, samples=VIDEO_SAMPLES)
            yield img[:h - h % 2, :w - w % 2]

    def _write_video(self, path: Path, frames) -> None:
        """Encode ``frames`` (an iterable of images) into ``path``."""
        import imageio.v2 as iio2
        import imageio.v3 as iio

        assert self.info is not None
        fps = self.info.fps / self._stride
        if self._video_ext == ".mp4":
            writer = iio2.get_writer(path, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                     pixelformat="yuv420p", macro_block_size=1,
                                     ffmpeg_log_level="error", quality=None,
                                     output_params=["-preset", "ultrafast", "-crf", "20"])
            with writer:
                for img in frames:
                    writer.append_data(img)
        else:
            iio.imwrite(path, np.stack(list(frames)), extension=".gif",
                        duration=1000.0 / fps, loop=0)

    def _finish(self) -> None:
        import imageio.v3 as iio

        # Drawing (this thread, and Mesa's) overlaps with encoding on writer threads: zlib
        # and the pipe to ffmpeg release the GIL.
        try:
            scene = self._scene()
            sheet = self._render_sheet(scene)
            with ThreadPoolExecutor(max_workers=2) as pool:
                # fast zlib level: a little larger, several times quicker than the default
                png = pool.submit(iio.imwrite, self.temp(self._finals[0]), sheet,
                                  extension=".png", compress_level=1)
                if self.settings.video:
                    frames: queue.Queue = queue.Queue(maxsize=4)

                    def drain():
                        while (img := frames.get()) is not None:
                            yield img

                    video = pool.submit(self._write_video, self.temp(self._finals[1]), drain())
                    for img in self._video_frames(scene):
                        if not _put(frames, img, video):
                            break
                    _put(frames, None, video)
                    video.result()
                png.result()
        finally:
            self._release()

    def _release(self) -> None:
        self._kept = {}
        self._panels = {}
        renderer = getattr(self, "_renderer", None)
        if renderer is not None:
            renderer.release()
            self._renderer = None


def _settings(given, info: ShotInfo | None):
    if given is not None:
        return given
    if info is not None and info.preview is not None:
        return info.preview
    from pipeline.config.schema import PreviewConfig

    return PreviewConfig()


def _put(frames: queue.Queue, item, writer) -> bool:
    """Hand ``item`` to the writer thread; False (item dropped) once the writer has stopped,
    as after an error, so that drawing never waits on a queue nobody reads."""
    while not writer.done():
        try:
            frames.put(item, timeout=0.1)
            return True
        except queue.Full:
            continue
    return False


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The 8 corners (8, 3) of the axis-aligned box ``lo..hi``."""
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])], float)


def project(camera: Camera, points: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixel coordinates (k, 2) (x right, y down) of world points seen by ``camera``."""
    near, far = camera.depth_range(points)
    m = camera.matrix(width / height, near, far)
    q = np.hstack([np.asarray(points, float), np.ones((len(points), 1))]) @ m.T
    ndc = q[:, :2] / q[:, 3:4]
    return np.stack([(ndc[:, 0] + 1) * 0.5 * width, (1 - ndc[:, 1]) * 0.5 * height], axis=1)


@functools.lru_cache(maxsize=4)
def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)
