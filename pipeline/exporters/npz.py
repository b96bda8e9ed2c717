"""NPZ backend: ``<shot>.npz``, readable with ``np.load`` (no pickle), byte-deterministic.

``np.savez`` stamps every zip member with the current local time, so two identical runs give
different bytes. This writer builds the zip itself with fixed member metadata (1980-01-01, the
earliest zip date, fixed permissions, fixed member order, no compression), so the same inputs
always give the same file. Positions are streamed into their ``.npy`` member frame by frame:
the shape is known from the frame range, so memory stays at one frame whatever the shot length.

Arrays in the file
------------------
positions : (frames, N, 3) float64 [m]
    All garments' vertices concatenated in garment order.
frames : (frames,) int64
fps : () float64 [1/s]
faces : (M, 3) int32
    All garments' triangles, indices into the concatenation.
rest_positions : (N, 3) float64 [m]
garment_names : (g,) unicode
garment_offsets : (g + 1,) int64
    Garment ``i`` owns vertices ``garment_offsets[i]:garment_offsets[i + 1]``.
garment_face_offsets : (g + 1,) int64
pinned : (K,) int64
    Global indices of the pinned vertices.
kinetic_energy, potential_energy, max_strain : (frames,) float64 [J, J, -]
solver_iterations : (frames,) int64
wind : (frames, 3) float64 [m/s]
    NaN rows for frames without wind.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import IO

import numpy as np
from numpy.lib import format as npy_format

from pipeline.exporters.base import FileExporter, FrameData, merge_topology
from pipeline.scene.info import ShotInfo

_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def _member(name: str) -> zipfile.ZipInfo:
    """Zip member metadata that does not depend on the clock or the umask."""
    zi = zipfile.ZipInfo(name + ".npy", date_time=_ZIP_EPOCH)
    zi.compress_type = zipfile.ZIP_STORED
    zi.external_attr = 0o644 << 16
    zi.create_system = 3  # Unix, whatever platform wrote it
    return zi


def write_member(zf: zipfile.ZipFile, name: str, array: np.ndarray) -> None:
    """Write one array as ``<name>.npy`` (no pickle) with deterministic metadata."""
    array = np.asarray(array)
    if array.dtype.hasobject:
        raise TypeError(f"{name}: object arrays would need pickle")
    with zf.open(_member(name), "w", force_zip64=True) as fp:
        npy_format.write_array(fp, array, allow_pickle=False)


class NpzExporter(FileExporter):
    """Writes ``<out_dir>/<shot>.npz``; see the module docstring for its arrays."""

    def __init__(self, out_dir: Path) -> None:
        super().__init__(out_dir)
        self._zip: zipfile.ZipFile | None = None
        self._positions: IO[bytes] | None = None

    def _outputs(self, info: ShotInfo) -> list[Path]:
        return [self.out_dir / f"{info.shot}.npz"]

    def _begin(self, info: ShotInfo) -> None:
        topo = merge_topology(info.garments)
        self._n_vertices = len(topo.rest_positions)
        self._zip = zipfile.ZipFile(self.temp(self._finals[0]), "w", zipfile.ZIP_STORED)
        # Small per-shot arrays first; per-frame statistics go last (buffered, a few floats each)
        # because a zip can only stream one member at a time and positions are being streamed.
        write_member(self._zip, "fps", np.float64(info.fps))
        write_member(self._zip, "faces", topo.faces)
        write_member(self._zip, "rest_positions", topo.rest_positions)
        write_member(self._zip, "garment_names", np.array([g.name for g in info.garments]))
        write_member(self._zip, "garment_offsets", topo.offsets)
        write_member(self._zip, "garment_face_offsets", topo.face_offsets)
        write_member(self._zip, "pinned", topo.pinned)
        self._positions = self._zip.open(_member("positions"), "w", force_zip64=True)
        npy_format.write_array_header_1_0(
            self._positions,
            {
                "descr": npy_format.dtype_to_descr(np.dtype("<f8")),
                "fortran_order": False,
                "shape": (self.n_frames, self._n_vertices, 3),
            },
        )
        self._stats: list[tuple[float, float, float, int]] = []
        self._wind: list[np.ndarray] = []

    def _write(self, data: FrameData) -> None:
        # C order, frame-major: consecutive frames' bytes are exactly the (frames, N, 3) layout.
        assert self._positions is not None
        for p in data.positions:
            self._positions.write(np.ascontiguousarray(p, dtype="<f8").tobytes())
        self._stats.append(
            (data.kinetic_energy, data.potential_energy, data.max_strain, data.solver_iterations)
        )
        self._wind.append(
            np.full(3, np.nan) if data.wind is None else np.asarray(data.wind, np.float64)
        )

    def _finish(self) -> None:
        assert self.info is not None and self._zip is not None and self._positions is not None
        self._positions.close()
        stats = np.array(self._stats, dtype=np.float64).reshape(-1, 4)
        frames = np.arange(self.info.frame_start, self.info.frame_end + 1, dtype=np.int64)
        write_member(self._zip, "frames", frames)
        write_member(self._zip, "kinetic_energy", stats[:, 0])
        write_member(self._zip, "potential_energy", stats[:, 1])
        write_member(self._zip, "max_strain", stats[:, 2])
        write_member(self._zip, "solver_iterations", stats[:, 3].astype(np.int64))
        write_member(self._zip, "wind", np.array(self._wind).reshape(-1, 3))
        self._zip.close()

    def _release(self) -> None:
        # Closing an open member writes its local header; harmless, the file is deleted next.
        if self._positions is not None and not self._positions.closed:
            self._positions.close()
        if self._zip is not None:
            self._zip.close()
