"""PC2 backend: ``<shot>.pc2`` point cache plus ``<shot>_rest.obj`` rest mesh, same vertex order.

Both are written in the shot's file unit and axes (``ShotInfo.meters_per_unit``,
``up_axis``: the garment file's), so the cache applies to the artist's mesh unchanged.

POINTCACHE2 (Blender's Mesh Cache modifier, 3ds Max, Maya; the format and its reader are in
``pipeline.io.pc2``).

All garments are concatenated in garment order into one point set, matching the single mesh in
the OBJ. Frames are streamed to the file as they arrive; ``num_samples`` is written as 0 at
``begin`` and patched at ``close``, so an unfinished file (which is never renamed anyway) would
also read as empty rather than as garbage.
"""

from __future__ import annotations

from pathlib import Path
from typing import IO

import numpy as np

from pipeline.exporters.base import FileExporter, FrameData, merge_topology
from pipeline.io.pc2 import PC2_HEADER
from pipeline.scene.info import ShotInfo

_NUM_SAMPLES_OFFSET = PC2_HEADER.fields["num_samples"][1]


def _face_materials(g, n_faces: int) -> list:
    """Each face's material name for ``usemtl`` (the last part of a USD material's path), or
    None."""
    names: list = [None] * n_faces
    for fs in g.face_sets.values():
        if fs.family == "materialBind" and fs.material:
            for f in fs.faces:
                names[int(f)] = "_".join(fs.material.rstrip("/").split("/")[-1].split())
    return names


def obj_text(info: ShotInfo) -> str:
    """The rest mesh as Wavefront OBJ text: one object, one group per garment.

    One ``o`` for the whole shot because the Mesh Cache modifier drives a single mesh whose
    vertex count must equal the cache's; ``g`` lines keep the garment names. Faces are the
    artist's (quads, n-gons) where a garment came from a file; texture coordinates are written
    for the garments that have them (``f v/vt``, the file's ``vt`` table with its seams), plain
    ``f v`` otherwise; the artist's materials (OBJ ``usemtl``, USD ``materialBind`` face
    subsets) as ``usemtl`` before their faces; loose edges (sewing edges) as ``l``; indices
    are 1-based and global.
    Coordinates are in the shot's file unit (``info.meters_per_unit``).
    """
    topo = merge_topology(info.garments)
    lines = [
        f"# Muslin rest mesh for shot {info.shot}: {len(topo.rest_positions)} vertices",
        f"o {info.shot}",
    ]
    # each garment in its own frame (a USD prim's transform undone), in the file unit
    rest = np.concatenate([g.local(g.rest_positions) for g in info.garments]) \
        / info.meters_per_unit
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in rest]
    vt_offset = 0
    corners: list[np.ndarray | None] = []   # per garment, each corner's 1-based vt
    for g in info.garments:
        uv = g.corner_uvs()
        if uv is None:
            corners.append(None)
            continue
        table, rows = uv
        lines += [f"vt {u:.9g} {v:.9g}" for u, v in np.asarray(table, np.float64)]
        corners.append(np.asarray(rows, np.int64) + vt_offset + 1)
        vt_offset += len(table)
    current = None
    for g, v_off, uv in zip(info.garments, topo.offsets[:-1], corners):
        lines.append(f"g {g.name}")
        counts, flat = g.polygons()
        fv = np.asarray(flat, np.int64) + v_off + 1
        ends = np.cumsum(counts)
        if uv is None:
            tokens = fv.astype(str)
        else:
            tokens = np.char.add(np.char.add(fv.astype(str), "/"), uv.astype(str))
        faces = np.split(tokens, ends[:-1])
        if g.left_handed:     # OBJ faces are counter-clockwise seen from the front
            faces = [face[::-1] for face in faces]
        for face, name in zip(faces, _face_materials(g, len(faces))):
            if name is None and current is not None:
                name = "default"    # a material stays in force until the next usemtl
            if name != current:
                lines.append(f"usemtl {name}")
                current = name
            lines.append("f " + " ".join(face))
        if g.loose_edges is not None:
            lines += [f"l {a} {b}" for a, b in np.asarray(g.loose_edges, np.int64) + v_off + 1]
    return "\n".join(lines) + "\n"


class Pc2Exporter(FileExporter):
    """Writes ``<out_dir>/<shot>.pc2`` and ``<out_dir>/<shot>_rest.obj``.

    ``start_frame`` is ``ShotInfo.frame_start`` and ``sample_rate`` 1.0 (one sample per frame).
    """

    def __init__(self, out_dir: Path) -> None:
        super().__init__(out_dir)
        self._fp: IO[bytes] | None = None

    def _outputs(self, info: ShotInfo) -> list[Path]:
        return [self.out_dir / f"{info.shot}.pc2", self.out_dir / f"{info.shot}_rest.obj"]

    def _begin(self, info: ShotInfo) -> None:
        pc2, obj = self._finals
        self.temp(obj).write_text(obj_text(info), encoding="utf-8")
        header = np.zeros((), PC2_HEADER)
        header["magic"] = b"POINTCACHE2"  # S12 pads with the required NUL
        header["version"] = 1
        header["num_points"] = sum(len(g.rest_positions) for g in info.garments)
        header["start_frame"] = info.frame_start
        header["sample_rate"] = 1.0
        header["num_samples"] = 0
        self._fp = open(self.temp(pc2), "wb")
        self._fp.write(header.tobytes())

    def _write(self, data: FrameData) -> None:
        assert self._fp is not None
        assert self.info is not None
        for g, p in zip(self.info.garments, data.positions):
            # in the garment's own frame and the file unit, so that the cache applies to the
            # artist's mesh unchanged
            p = g.local(p) / self.info.meters_per_unit
            self._fp.write(np.ascontiguousarray(p, dtype="<f4").tobytes())

    def _finish(self) -> None:
        assert self._fp is not None
        self._fp.seek(_NUM_SAMPLES_OFFSET)
        self._fp.write(np.array(self.frames_written, "<i4").tobytes())
        self._fp.close()

    def _release(self) -> None:
        if self._fp is not None:
            self._fp.close()
