"""Rerun backend: ``<shot>.rrd``, open with ``rerun <shot>.rrd``.

Entities (timeline ``frame``, a sequence equal to the frame number)::

    world                   ViewCoordinates (static): right-handed, the shot's up axis
    world/<garment>         Mesh3D: triangle indices, UVs and colour static; positions and
                            normals per frame
    world/<garment>/pins    Points3D per frame
    world/wind              Arrows3D per frame (from the cloth's centroid), when there is wind
    world/colliders/<name>  Mesh3D static (display mesh in the collider frame), Transform3D
                            static or per frame for a moving collider
    stats/<name>            Scalars per frame: kinetic_energy, potential_energy, max_strain,
                            solver_iterations

and a default blueprint: the 3-D view beside a column of time-series plots.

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

from pipeline.exporters.base import FileExporter, FrameData, vertex_normals
from pipeline.scene.info import ShotInfo

if TYPE_CHECKING:
    import rerun as rr

STATS = ("kinetic_energy", "potential_energy", "max_strain", "solver_iterations")
_COLORS = ((204, 115, 89), (89, 140, 204), (115, 178, 102), (217, 191, 89))
_NAMESPACE = uuid.UUID("6d75736c-696e-4d75-736c-696e2d727264")  # fixed: ids must not drift


def recording_id(shot: str) -> str:
    """Deterministic recording id for a shot (a UUID5 of its name)."""
    return str(uuid.uuid5(_NAMESPACE, shot))


def entity_name(name: str) -> str:
    """A garment name as one entity-path part (``/`` would split it, spaces read badly)."""
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in name) or "_"


class RerunExporter(FileExporter):
    """Writes ``<out_dir>/<shot>.rrd`` through an explicit ``rr.RecordingStream`` (never the
    global one, so several shots can be exported from one process)."""

    def __init__(self, out_dir: Path) -> None:
        super().__init__(out_dir)
        self._rec: rr.RecordingStream | None = None
        self._paths: list[str] = []
        self._moving: list = []

    def _outputs(self, info: ShotInfo) -> list[Path]:
        return [self.out_dir / f"{info.shot}.rrd"]

    def _begin(self, info: ShotInfo) -> None:
        import rerun as rr
        import rerun.blueprint as rrb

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
        for i, g in enumerate(info.garments):
            path = f"world/{entity_name(g.name)}"
            self._paths.append(path)
            # Only what never changes is static: a static component hides every temporal value
            # of the same component, so positions must not be logged statically here.
            rec.log(
                path,
                rr.Mesh3D.from_fields(
                    triangle_indices=np.asarray(g.faces, np.uint32),
                    vertex_texcoords=None if g.uvs is None else np.asarray(g.uvs, np.float32),
                    albedo_factor=_COLORS[i % len(_COLORS)],
                ),
                static=True,
            )
        self._moving = []
        for c in info.colliders:
            path = f"world/colliders/{entity_name(c.name)}"
            rec.log(path, rr.Mesh3D(vertex_positions=np.asarray(c.vertices, np.float32),
                                    triangle_indices=np.asarray(c.faces, np.uint32),
                                    albedo_factor=(150, 150, 158)), static=True)
            if c.transform is None:
                rec.log(path, rr.Transform3D(translation=(0.0, 0.0, 0.0)), static=True)
            else:
                self._moving.append((c, path))
        rec.send_blueprint(
            rrb.Blueprint(
                rrb.Horizontal(
                    rrb.Spatial3DView(origin="world", name=info.shot),
                    rrb.Vertical(*(rrb.TimeSeriesView(origin=f"stats/{s}", name=s) for s in STATS)),
                    column_shares=[3, 2],
                ),
            )
        )

    def _write(self, data: FrameData) -> None:
        import rerun as rr

        assert self._rec is not None and self.info is not None
        rec = self._rec
        rec.set_time("frame", sequence=data.frame)
        for g, path, p in zip(self.info.garments, self._paths, data.positions):
            p = np.asarray(p, np.float64)
            rec.log(
                path,
                rr.Mesh3D.from_fields(
                    vertex_positions=p.astype(np.float32),
                    vertex_normals=vertex_normals(p, np.asarray(g.faces)).astype(np.float32),
                ),
            )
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
        for c, path in self._moving:
            R, p = c.pose(self.info.time_of(data.frame))
            rec.log(path, rr.Transform3D(translation=p.astype(np.float32),
                                         mat3x3=R.astype(np.float32)))
        for name in STATS:
            rec.log(f"stats/{name}", rr.Scalars(float(getattr(data, name))))

    def _finish(self) -> None:
        assert self._rec is not None
        # flush() blocks until the batcher has handed everything to the file sink; disconnect()
        # then drops the sink, which writes the footer and closes the file before the rename.
        self._rec.flush()
        self._release()

    def _release(self) -> None:
        if self._rec is not None:
            self._rec.disconnect()
            self._rec = None
