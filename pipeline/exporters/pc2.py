"""PC2 backend: ``<shot>.pc2`` point cache plus ``<shot>_rest.obj`` rest mesh, same vertex order.

POINTCACHE2 (Blender's Mesh Cache modifier, 3ds Max, Maya) is little-endian::

    char[12] "POINTCACHE2\\0" | int32 version = 1 | int32 num_points | float32 start_frame |
    float32 sample_rate | int32 num_samples | num_samples x num_points x 3 float32, frame-major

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
from pipeline.scene.info import ShotInfo

PC2_HEADER = np.dtype(
    [
        ("magic", "S12"),
        ("version", "<i4"),
        ("num_points", "<i4"),
        ("start_frame", "<f4"),
        ("sample_rate", "<f4"),
        ("num_samples", "<i4"),
    ]
)
_NUM_SAMPLES_OFFSET = PC2_HEADER.fields["num_samples"][1]


def read_pc2(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a PC2 file.

    Returns
    -------
    header : structured ndarray, shape (), dtype ``PC2_HEADER``
    points : ndarray, shape (num_samples, num_points, 3), float32
    """
    raw = Path(path).read_bytes()
    header = np.frombuffer(raw, PC2_HEADER, count=1)[0]
    if header["magic"] != b"POINTCACHE2" or header["version"] != 1:
        raise ValueError(f"{path}: not a POINTCACHE2 version 1 file")
    shape = (int(header["num_samples"]), int(header["num_points"]), 3)
    points = np.frombuffer(raw, "<f4", offset=PC2_HEADER.itemsize, count=int(np.prod(shape)))
    return header, points.reshape(shape)


def obj_text(info: ShotInfo) -> str:
    """The rest mesh as Wavefront OBJ text: one object, one group per garment.

    One ``o`` for the whole shot because the Mesh Cache modifier drives a single mesh whose
    vertex count must equal the cache's; ``g`` lines keep the garment names. Texture
    coordinates are written for the garments that have them (``f v/vt``), plain ``f v``
    otherwise; indices are 1-based and global.
    """
    topo = merge_topology(info.garments)
    lines = [
        f"# Muslin rest mesh for shot {info.shot}: {len(topo.rest_positions)} vertices",
        f"o {info.shot}",
    ]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in topo.rest_positions]
    vt_offset = 0
    vt_offsets: list[int | None] = []
    for g in info.garments:
        if g.uvs is None:
            vt_offsets.append(None)
            continue
        lines += [f"vt {u:.9g} {v:.9g}" for u, v in np.asarray(g.uvs, np.float64)]
        vt_offsets.append(vt_offset)
        vt_offset += len(g.uvs)
    for g, v_off, vt_off in zip(info.garments, topo.offsets[:-1], vt_offsets):
        lines.append(f"g {g.name}")
        f = np.asarray(g.faces, np.int64)
        if vt_off is None:
            lines += [f"f {a} {b} {c}" for a, b, c in f + v_off + 1]
        else:
            fv, ft = f + v_off + 1, f + vt_off + 1
            lines += [f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(fv, ft)]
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
        for p in data.positions:
            self._fp.write(np.ascontiguousarray(p, dtype="<f4").tobytes())

    def _finish(self) -> None:
        assert self._fp is not None
        self._fp.seek(_NUM_SAMPLES_OFFSET)
        self._fp.write(np.array(self.frames_written, "<i4").tobytes())
        self._fp.close()

    def _release(self) -> None:
        if self._fp is not None:
            self._fp.close()
