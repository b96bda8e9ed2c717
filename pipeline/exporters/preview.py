"""Preview backend: ``<shot>_preview.png`` contact sheet and ``<shot>_preview.mp4`` (or ``.gif``).

A quick look at a shot without a DCC: shaded cloth (Lambert from face normals, two-sided), pins
as red dots, colliders as grey wireframes (placed at each frame's time), one fixed camera and
fixed axis limits framing the whole shot (from the cloth's bounding box over all frames, so
motion is not hidden by re-framing). Rendering needs the whole shot's bounding box, so it
happens in ``close``; in the meantime only the frames that will be drawn are kept (float32),
decimated in time to at most ``max_video_frames``.

The video is an MP4 (H.264) through imageio-ffmpeg; without it a GIF through Pillow. Output
is not byte-deterministic (encoders, fonts); the tests check it is a sane image instead.

``matplotlib`` (Agg canvas, no pyplot, so no global figure state and no display) and ``imageio``
are imported inside the methods: importing this module stays cheap.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np

from pipeline.exporters.base import FileExporter, FrameData, face_normals, merge_topology
from pipeline.scene.info import ShotInfo

_GARMENT_RGB = np.array(
    [(0.85, 0.50, 0.40), (0.40, 0.58, 0.85), (0.50, 0.75, 0.45), (0.90, 0.78, 0.40)]
)
# Light from the upper front-left of the default camera; |n.L| because cloth has two sides.
_LIGHT = np.array([-0.35, -0.55, 0.76]) / np.linalg.norm([-0.35, -0.55, 0.76])
_AMBIENT = 0.25
_ELEV, _AZIM = 22.0, -60.0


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


def _to_display(p: np.ndarray, up_axis: str) -> np.ndarray:
    """Map scene coordinates to matplotlib's, whose z axis is up.

    Y-up data is rotated +90 degrees about x, ``(x, y, z) -> (x, -z, y)``: a proper rotation,
    so winding and shading stay right.
    """
    if up_axis == "Y":
        return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)
    return p


class PreviewExporter(FileExporter):
    """Writes ``<shot>_preview.png`` and ``<shot>_preview.mp4`` (``.gif`` without ffmpeg).

    Parameters
    ----------
    out_dir : Path
        Output directory.
    grid : (int, int)
        Rows and columns of the contact sheet; that many evenly spaced frames are shown.
    panel_px : int
        Size of one contact-sheet panel [px]; the sheet is ``cols*panel_px x rows*panel_px``.
    video_px : int
        Width and height of the video [px] (a multiple of 16 suits H.264).
    max_video_frames : int
        The video shows every ``ceil(frames / max_video_frames)``-th frame, at a frame rate
        lowered by the same factor so it still plays in real time.
    video : bool
        Whether to write the video at all.
    """

    def __init__(
        self,
        out_dir: Path,
        *,
        grid: tuple[int, int] = (3, 3),
        panel_px: int = 300,
        video_px: int = 480,
        max_video_frames: int = 240,
        video: bool = True,
    ) -> None:
        super().__init__(out_dir)
        self.grid = grid
        self.panel_px = panel_px
        self.video_px = video_px
        self.max_video_frames = max_video_frames
        self.video = video
        self._video_ext = ".mp4"

    @property
    def sheet_size(self) -> tuple[int, int]:
        """Contact sheet (width, height) [px]."""
        rows, cols = self.grid
        return cols * self.panel_px, rows * self.panel_px

    def _outputs(self, info: ShotInfo) -> list[Path]:
        outs = [self.out_dir / f"{info.shot}_preview.png"]
        if self.video:
            self._video_ext = ".mp4" if ffmpeg_available() else ".gif"
            outs.append(self.out_dir / f"{info.shot}_preview{self._video_ext}")
        return outs

    def _begin(self, info: ShotInfo) -> None:
        self._topo = merge_topology(info.garments)
        n = self.n_frames
        rows, cols = self.grid
        self._sheet_idx = set(np.linspace(0, n - 1, min(rows * cols, n)).round().astype(int))
        self._stride = max(1, math.ceil(n / self.max_video_frames))
        self._kept: dict[int, np.ndarray] = {}  # frame index in shot -> (N, 3) float32
        self._lo = np.full(3, np.inf)
        self._hi = np.full(3, -np.inf)
        # collider wireframes: the unique edges of each display mesh
        self._collider_edges = []
        for c in info.colliders:
            f = np.asarray(c.faces, np.int64)
            e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
            self._collider_edges.append(np.unique(e, axis=0))

    def _write(self, data: FrameData) -> None:
        assert self.info is not None
        p = np.concatenate(data.positions)
        self._lo = np.minimum(self._lo, p.min(axis=0))
        self._hi = np.maximum(self._hi, p.max(axis=0))
        k = data.frame - self.info.frame_start
        if k in self._sheet_idx or (self.video and k % self._stride == 0):
            self._kept[k] = p.astype(np.float32)

    # ---- rendering -----------------------------------------------------------------------

    def _face_colors(self, p: np.ndarray) -> np.ndarray:
        """Lambert-shaded RGB per face, shape (M, 3), from display-space positions."""
        topo = self._topo
        fn = face_normals(p, topo.faces)
        length = np.linalg.norm(fn, axis=1, keepdims=True)
        fn = np.divide(fn, length, out=np.zeros_like(fn), where=length > 0)
        shade = _AMBIENT + (1.0 - _AMBIENT) * np.abs(fn @ _LIGHT)
        base = _GARMENT_RGB[
            np.repeat(
                np.arange(len(topo.face_offsets) - 1) % len(_GARMENT_RGB),
                np.diff(topo.face_offsets),
            )
        ]
        return np.clip(base * shade[:, None], 0.0, 1.0)

    def _shade(self, coll, p: np.ndarray) -> None:
        colors = self._face_colors(p)
        coll.set_facecolor(colors)
        coll.set_edgecolor(colors)

    def _setup_axes(self, ax) -> None:
        """Fixed camera and cube limits around the whole shot's bounding box."""
        assert self.info is not None
        corners = _to_display(np.array([self._lo, self._hi]), self.info.up_axis)
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        center = 0.5 * (lo + hi)
        half = 0.55 * max(float((hi - lo).max()), 1e-6)
        ax.set_xlim(center[0] - half, center[0] + half)
        ax.set_ylim(center[1] - half, center[1] + half)
        ax.set_zlim(center[2] - half, center[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=_ELEV, azim=_AZIM)
        ax.set_axis_off()

    def _add_cloth(self, ax, p: np.ndarray):
        """Add the shaded mesh and the pins for display-space positions ``p``; return artists."""
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection

        # Edges in the face colour hide the hairline seams antialiasing leaves between triangles.
        coll = Poly3DCollection(p[self._topo.faces], linewidths=0.4)
        self._shade(coll, p)
        ax.add_collection3d(coll)
        pins = p[self._topo.pinned]
        (dots,) = ax.plot(
            pins[:, 0], pins[:, 1], pins[:, 2], "o", color="red", markersize=3.5, zorder=10
        )
        return coll, dots

    def _collider_segments(self, k: int) -> np.ndarray:
        """Display-space wireframe segments (s, 2, 3) of all colliders at shot frame index k."""
        assert self.info is not None
        segs = [np.zeros((0, 2, 3))]
        t = k / self.info.fps
        for c, e in zip(self.info.colliders, self._collider_edges):
            p = _to_display(c.world_vertices(t), self.info.up_axis)
            segs.append(p[e])
        return np.concatenate(segs)

    def _add_colliders(self, ax, k: int):
        from mpl_toolkits.mplot3d.art3d import Line3DCollection

        lines = Line3DCollection(self._collider_segments(k), colors=[(0.45, 0.45, 0.5)],
                                 linewidths=0.5)
        ax.add_collection3d(lines)
        return lines

    def _render_sheet(self, path: Path) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        assert self.info is not None
        rows, cols = self.grid
        dpi = 100
        fig = Figure(figsize=(cols * self.panel_px / dpi, rows * self.panel_px / dpi), dpi=dpi)
        FigureCanvasAgg(fig)
        fig.subplots_adjust(left=0, right=1, bottom=0, top=1, wspace=0, hspace=0)
        for i, k in enumerate(sorted(self._sheet_idx)):
            ax = fig.add_subplot(rows, cols, i + 1, projection="3d", computed_zorder=False)
            self._setup_axes(ax)
            if self.info.colliders:
                self._add_colliders(ax, k)
            self._add_cloth(ax, _to_display(self._kept[k].astype(np.float64), self.info.up_axis))
            ax.text2D(
                0.04,
                0.92,
                f"{self.info.shot}  frame {self.info.frame_start + k}",
                transform=ax.transAxes,
                fontsize=9,
            )
        # No bbox_inches="tight": the sheet must have the size promised by ``sheet_size``.
        fig.savefig(path, format="png", dpi=dpi)

    def _render_video(self, path: Path) -> None:
        import imageio.v2 as iio2
        import imageio.v3 as iio
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        assert self.info is not None
        dpi = 100
        fig = Figure(figsize=(self.video_px / dpi, self.video_px / dpi), dpi=dpi)
        canvas = FigureCanvasAgg(fig)
        # computed_zorder=False: pins are markers and stay drawn over the cloth.
        ax = fig.add_axes((0, 0, 1, 1), projection="3d", computed_zorder=False)
        self._setup_axes(ax)
        keys = [k for k in sorted(self._kept) if k % self._stride == 0]
        first = _to_display(self._kept[keys[0]].astype(np.float64), self.info.up_axis)
        # One figure, artists updated in place: rebuilding the axes per frame costs ~3x more.
        lines = self._add_colliders(ax, keys[0]) if self.info.colliders else None
        coll, dots = self._add_cloth(ax, first)
        label = ax.text2D(0.03, 0.95, "", transform=ax.transAxes, fontsize=10)
        fps = self.info.fps / self._stride

        def frames():
            for k in keys:
                p = _to_display(self._kept[k].astype(np.float64), self.info.up_axis)
                coll.set_verts(p[self._topo.faces])
                self._shade(coll, p)
                pins = p[self._topo.pinned]
                dots.set_data_3d(pins[:, 0], pins[:, 1], pins[:, 2])
                if lines is not None:
                    lines.set_segments(self._collider_segments(k))
                label.set_text(f"{self.info.shot}  frame {self.info.frame_start + k}")
                canvas.draw()
                yield np.asarray(canvas.buffer_rgba())[..., :3].copy()

        if self._video_ext == ".mp4":
            writer = iio2.get_writer(
                path,
                format="FFMPEG",
                mode="I",
                fps=fps,
                codec="libx264",
                pixelformat="yuv420p",
                macro_block_size=16,
                ffmpeg_log_level="error",
            )
            with writer:
                for img in frames():
                    writer.append_data(img)
        else:
            iio.imwrite(
                path, np.stack(list(frames())), extension=".gif", duration=1000.0 / fps, loop=0
            )

    def _finish(self) -> None:
        self._render_sheet(self.temp(self._finals[0]))
        if self.video:
            self._render_video(self.temp(self._finals[1]))
        self._kept.clear()

    def _release(self) -> None:
        self._kept = {}
