"""Rerun backend: ``<shot>.rrd``, open with ``rerun <shot>.rrd``.

Entities (timeline ``frame``, a sequence equal to the frame number)::

    world                     ViewCoordinates (static): right-handed, the shot's up axis
    world/<garment>           (the name as an entity path part, made unique: entity_names)
                              Mesh3D: triangle indices, UVs and colour static; positions and
                              normals per frame
    world/<garment>/pins      Points3D per frame: the pinned vertices
    world/<garment>/strain    Mesh3D per frame, vertex colours: each vertex's largest edge
                              strain (l - l0) / l0, white at 0, red at +STRAIN_SCALE and
                              beyond, blue at -STRAIN_SCALE (compressed)
    world/<garment>/contact   Mesh3D per frame, vertex colours: blue where the vertex is
                              within a collider's contact layer, fading to grey at twice it
                              (only for a shot with colliders)
    world/wind                Arrows3D per frame (from the cloth's centroid), when there is wind
    world/colliders/<name>    Mesh3D: the display mesh in the collider frame, static for a
                              rigid collider, per frame for a deforming one; Transform3D static,
                              or per frame for a moving one
    stats/<name>              Scalars per frame: every series the runner hands over
                              (``FrameData.series()``: energies, strain, iterations, residual,
                              and any the runner adds, such as an ``error_estimate``)

and a default blueprint: tabs of 3-D views (shaded, strain, contact) beside one time-series
plot per series. The blueprint is sent when the shot closes, so a series that only appears
mid-shot still gets its plot.

The module is named ``rrd`` so that it cannot shadow the ``rerun`` package; ``rerun`` is
imported inside the methods. The recording id is derived from the shot name, so re-exporting a
shot replaces it in a viewer instead of adding a second recording. Frames are logged as they
come (the SDK batches them on its own thread); see ``tests/test_exporters.py`` for timings.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.exporters.base import FileExporter, FrameData, unique_names, vertex_normals
from pipeline.scene.info import ShotInfo

if TYPE_CHECKING:
    import rerun as rr

_COLORS = ((204, 115, 89), (89, 140, 204), (115, 178, 102), (217, 191, 89))
_COLLIDER_RGB = (150, 150, 158)
_NAMESPACE = uuid.UUID("6d75736c-696e-4d75-736c-696e2d727264")  # fixed: ids must not drift
STRAIN_SCALE = 0.1   # edge strain drawn fully red (stretched) or blue (compressed)
_NEUTRAL = np.array([235.0, 235.0, 235.0])
_STRETCHED = np.array([215.0, 40.0, 30.0])
_COMPRESSED = np.array([40.0, 90.0, 215.0])
_FREE = np.array([175.0, 175.0, 180.0])
_TOUCHING = np.array([30.0, 110.0, 235.0])


def recording_id(shot: str) -> str:
    """Deterministic recording id for a shot (a UUID5 of its name)."""
    return str(uuid.uuid5(_NAMESPACE, shot))


def entity_name(name: str) -> str:
    """A garment name as one entity-path part (``/`` would split it, spaces read badly)."""
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in name) or "_"


# entity names under world/ that the recording itself uses beside the garments
GARMENT_RESERVED = ("colliders", "wind")


def entity_names(names, reserved=()) -> list[str]:
    """``entity_name`` of each name, made unique (``b.sheet`` and ``b_sheet`` would share one
    entity, the second's triangles replacing the first's): a repeat, or a ``reserved`` name,
    gets ``_1``, ``_2``, ... in order."""
    return unique_names(names, entity_name, reserved)


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """The undirected edges (e, 2) of a triangle mesh, each once, smaller index first."""
    f = np.asarray(faces, np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def vertex_strain(p: np.ndarray, edges: np.ndarray, rest_length: np.ndarray) -> np.ndarray:
    """Per vertex, the strain ``(l - l0) / l0`` of its incident edge farthest from zero.

    Parameters
    ----------
    p : ndarray, shape (n, 3)
        Positions [m].
    edges : ndarray, shape (e, 2), int
    rest_length : ndarray, shape (e,)
        Rest lengths [m], > 0.

    Returns
    -------
    ndarray, shape (n,)
        Strain [dimensionless]; 0 for a vertex on no edge.
    """
    n = len(p)
    strain = np.linalg.norm(p[edges[:, 1]] - p[edges[:, 0]], axis=1) / rest_length - 1.0
    hi = np.zeros(n)
    lo = np.zeros(n)
    for col in (0, 1):
        np.maximum.at(hi, edges[:, col], strain)
        np.minimum.at(lo, edges[:, col], strain)
    return np.where(hi >= -lo, hi, lo)


def strain_colors(strain: np.ndarray) -> np.ndarray:
    """RGB (n, 3) uint8: white at 0, red at ``+STRAIN_SCALE``, blue at ``-STRAIN_SCALE``."""
    s = np.clip(np.asarray(strain) / STRAIN_SCALE, -1.0, 1.0)[:, None]
    rgb = np.where(s >= 0, _NEUTRAL + s * (_STRETCHED - _NEUTRAL),
                   _NEUTRAL - s * (_COMPRESSED - _NEUTRAL))
    return rgb.round().astype(np.uint8)


def contact_colors(gap: np.ndarray, thickness: np.ndarray) -> np.ndarray:
    """RGB (n, 3) uint8 from each vertex's gap to the nearest collider surface [m] and that
    collider's contact layer [m]: blue inside the layer, grey beyond twice it."""
    w = np.clip(2.0 - np.asarray(gap) / np.maximum(thickness, 1e-12), 0.0, 1.0)[:, None]
    return (_FREE + w * (_TOUCHING - _FREE)).round().astype(np.uint8)


class RerunExporter(FileExporter):
    """Writes ``<out_dir>/<shot>.rrd`` through an explicit ``rr.RecordingStream`` (never the
    global one, so several shots can be exported from one process)."""

    def __init__(self, out_dir: Path) -> None:
        super().__init__(out_dir)
        self._rec: rr.RecordingStream | None = None
        self._paths: list[str] = []
        self._series: list[str] = []
        self._edges: list[tuple[np.ndarray, np.ndarray]] = []

    def _outputs(self, info: ShotInfo) -> list[Path]:
        return [self.out_dir / f"{info.shot}.rrd"]

    def _begin(self, info: ShotInfo) -> None:
        import rerun as rr

        rec = rr.RecordingStream("muslin", recording_id=recording_id(info.shot))
        self._rec = rec
        # Wall-clock timelines would make two exports of the same shot decode differently.
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        rec.save(self.temp(self._finals[0]))
        rec.send_recording_name(info.shot)

        up = (
            rr.ViewCoordinates.RIGHT_HAND_Z_UP
            if info.up_axis == "Z"
            else (rr.ViewCoordinates.RIGHT_HAND_Y_UP)
        )
        rec.log("world", up, static=True)
        self._paths = []
        self._edges = []
        self._series = []
        garment_ids = entity_names([g.name for g in info.garments], GARMENT_RESERVED)
        self._collider_paths = [f"world/colliders/{e}"
                                for e in entity_names([c.name for c in info.colliders])]
        for i, (g, ident) in enumerate(zip(info.garments, garment_ids, strict=True)):
            path = f"world/{ident}"
            self._paths.append(path)
            tri = np.asarray(g.faces, np.uint32)
            # Only what never changes is static: a static component hides every temporal value
            # of the same component, so positions must not be logged statically here.
            rec.log(
                path,
                rr.Mesh3D.from_fields(
                    triangle_indices=tri,
                    vertex_texcoords=None if g.uvs is None else np.asarray(g.uvs, np.float32),
                    albedo_factor=_COLORS[i % len(_COLORS)],
                ),
                static=True,
            )
            for child in ("strain", "contact") if info.colliders else ("strain",):
                rec.log(f"{path}/{child}", rr.Mesh3D.from_fields(triangle_indices=tri),
                        static=True)
            edges = unique_edges(g.faces)
            rest = np.asarray(g.rest_positions, np.float64)
            length = np.linalg.norm(rest[edges[:, 1]] - rest[edges[:, 0]], axis=1)
            self._edges.append((edges, np.where(length > 0, length, 1.0)))
        for c, path in zip(info.colliders, self._collider_paths, strict=True):
            faces = np.asarray(c.faces, np.uint32)
            if c.points is None:
                rec.log(path, rr.Mesh3D(vertex_positions=np.asarray(c.vertices, np.float32),
                                        triangle_indices=faces, albedo_factor=_COLLIDER_RGB),
                        static=True)
            else:
                rec.log(path, rr.Mesh3D.from_fields(triangle_indices=faces,
                                                    albedo_factor=_COLLIDER_RGB), static=True)
            if c.transform is None:
                rec.log(path, rr.Transform3D(translation=(0.0, 0.0, 0.0)), static=True)

    def _blueprint(self):
        import rerun.blueprint as rrb

        assert self.info is not None
        children = ("strain", "contact") if self.info.colliders else ("strain",)

        def view(name: str, show: str | None):
            # every entity of the world but the garment meshes not shown in this tab
            hidden = [f"- /{p}" if c is None else f"- /{p}/{c}"
                      for p in self._paths for c in (None, *children) if c != show]
            return rrb.Spatial3DView(origin="world", name=name,
                                     contents=["+ /world/**", *hidden])

        tabs = [view(self.info.shot, None)] + [view(c, c) for c in children]
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Tabs(*tabs),
                rrb.Vertical(*(rrb.TimeSeriesView(origin=f"stats/{s}", name=s)
                               for s in self._series)),
                column_shares=[3, 2],
            ),
        )

    def _write(self, data: FrameData) -> None:
        import rerun as rr

        assert self._rec is not None and self.info is not None
        rec = self._rec
        info = self.info
        rec.set_time("frame", sequence=data.frame)
        t = info.time_of(data.frame)
        for g, path, p, (edges, rest) in zip(info.garments, self._paths, data.positions,
                                             self._edges):
            p = np.asarray(p, np.float64)
            p32 = p.astype(np.float32)
            rec.log(
                path,
                rr.Mesh3D.from_fields(
                    vertex_positions=p32,
                    vertex_normals=vertex_normals(p, np.asarray(g.faces)).astype(np.float32),
                ),
            )
            rec.log(f"{path}/strain", rr.Mesh3D.from_fields(
                vertex_positions=p32, vertex_colors=strain_colors(vertex_strain(p, edges, rest))))
            if info.colliders:
                gap, layer = self._gaps(p, t)
                rec.log(f"{path}/contact", rr.Mesh3D.from_fields(
                    vertex_positions=p32, vertex_colors=contact_colors(gap, layer)))
            if len(g.pinned):
                rec.log(
                    f"{path}/pins",
                    rr.Points3D(p[np.asarray(g.pinned)], colors=(230, 30, 30), radii=0.01),
                )
        if data.wind is not None:
            centroid = np.mean([np.mean(p, axis=0) for p in data.positions], axis=0)
            rec.log(
                "world/wind",
                rr.Arrows3D(vectors=[data.wind], origins=[centroid], colors=(60, 160, 230)),
            )
        for c, path in zip(info.colliders, self._collider_paths, strict=True):
            if c.transform is not None:
                R, p = c.pose(t)
                rec.log(path, rr.Transform3D(translation=p.astype(np.float32),
                                             mat3x3=R.astype(np.float32)))
            if c.points is not None:
                rec.log(path, rr.Mesh3D.from_fields(
                    vertex_positions=np.asarray(c.points(t), np.float32)))
        for name, value in data.series().items():
            if name not in self._series:
                self._series.append(name)
            rec.log(f"stats/{name}", rr.Scalars(value))

    def _gaps(self, p: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Per vertex, the gap [m] to the nearest collider surface (signed distance) and that
        collider's contact layer [m]; +inf where no collider tells its distance."""
        assert self.info is not None
        gap = np.full(len(p), np.inf)
        layer = np.zeros(len(p))
        for c in self.info.colliders:
            if c.distance is None:
                continue
            d = np.asarray(c.distance(p, t), np.float64)
            closer = d < gap
            gap[closer] = d[closer]
            layer[closer] = c.thickness
        return gap, layer

    def _finish(self) -> None:
        assert self._rec is not None
        self._rec.send_blueprint(self._blueprint())
        # flush() blocks until the batcher has handed everything to the file sink; disconnect()
        # then drops the sink, which writes the footer and closes the file before the rename.
        self._rec.flush()
        self._release()

    def _release(self) -> None:
        if self._rec is not None:
            self._rec.disconnect()
            self._rec = None
