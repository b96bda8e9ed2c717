"""The POINTCACHE2 file format (Blender's Mesh Cache modifier, 3ds Max, Maya), little-endian::

    char[12] "POINTCACHE2\\0" | int32 version = 1 | int32 num_points | float32 start_frame |
    float32 sample_rate | int32 num_samples | num_samples x num_points x 3 float32, frame-major

One reader for the exporter's read-back and for body animation caches
(``pipeline.io.animation``); the writer is ``pipeline.exporters.pc2``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

PC2_HEADER = np.dtype([("magic", "S12"), ("version", "<i4"), ("num_points", "<i4"),
                       ("start_frame", "<f4"), ("sample_rate", "<f4"), ("num_samples", "<i4")])


def read_pc2(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a PC2 file.

    Returns
    -------
    header : structured ndarray, shape (), dtype ``PC2_HEADER``
    points : ndarray, shape (num_samples, num_points, 3), float32

    Raises
    ------
    OSError where the file cannot be read; ValueError naming the file where it is not a
    POINTCACHE2 version 1 file or holds fewer samples than its header says.
    """
    raw = Path(path).read_bytes()
    if len(raw) < PC2_HEADER.itemsize:
        raise ValueError(f"{path}: not a PC2 point cache (too short)")
    header = np.frombuffer(raw, PC2_HEADER, count=1)[0]
    if header["magic"] != b"POINTCACHE2" or header["version"] != 1:
        raise ValueError(f"{path}: not a POINTCACHE2 version 1 file")
    shape = (int(header["num_samples"]), int(header["num_points"]), 3)
    if min(shape) < 0:
        raise ValueError(f"{path}: a negative count in its header ({shape[0]} samples of "
                         f"{shape[1]} points)")
    if len(raw) < PC2_HEADER.itemsize + 12 * shape[0] * shape[1]:
        raise ValueError(f"{path}: the file holds fewer samples than its header says")
    points = np.frombuffer(raw, "<f4", offset=PC2_HEADER.itemsize, count=int(np.prod(shape)))
    return header, points.reshape(shape)
