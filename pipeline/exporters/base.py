"""The exporter protocol, the data the runner hands to exporters, and shared bookkeeping.

The runner calls, for one shot::

    exporter.begin(info)              # topology once
    for frame in range(info.frame_start, info.frame_end + 1):
        exporter.write_frame(data)    # positions and statistics per frame
    paths = exporter.close()          # finalize; files appear under their final names here

and ``exporter.abort()`` on any failure. Every file is written under a temporary name
(:func:`pipeline.io.atomic.temp_path`) and renamed only by ``close``, so a crash, an exception or an
``abort`` never leaves a partial file under a final name.

This module imports numpy only: backends import their heavy libraries (``pxr``, ``rerun``,
``moderngl``, ``imageio``) inside the methods that need them.
"""

from __future__ import annotations

import abc
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from pipeline.io.atomic import inside, temp_path
from pipeline.scene.info import ColliderInfo, GarmentTopology, ShotInfo  # noqa: F401


@dataclass(frozen=True)
class FrameData:
    """The simulated state and statistics of one frame.

    Attributes
    ----------
    frame : int
        Frame number, in ``ShotInfo.frame_start..frame_end``.
    positions : tuple of ndarray, each shape (n_g, 3), float64
        Vertex positions per garment [m], in ``ShotInfo.garments`` order.
    kinetic_energy : float
        Total kinetic energy [J].
    potential_energy : float
        Total potential (elastic + gravitational) energy [J].
    max_strain : float
        Maximum over structural springs of ``(l - l0) / l0`` [dimensionless].
    solver_iterations : int
        Linear / Newton iterations spent on this frame.
    wind : ndarray, shape (3,), or None
        Wind velocity at this frame [m/s], or None if the shot has no wind.
    scalars : mapping of str to float
        Any further per-frame series the runner has (e.g. ``solver_residual``, an
        ``error_estimate`` [m]); exporters that plot series plot these too, by name.
    """

    frame: int
    positions: tuple[np.ndarray, ...]
    kinetic_energy: float
    potential_energy: float
    max_strain: float
    solver_iterations: int
    wind: np.ndarray | None
    scalars: Mapping[str, float] = field(default_factory=dict)

    def series(self) -> dict[str, float]:
        """Every per-frame scalar of this frame by name: the four fixed ones, then
        ``scalars``."""
        out = {"kinetic_energy": float(self.kinetic_energy),
               "potential_energy": float(self.potential_energy),
               "max_strain": float(self.max_strain),
               "solver_iterations": float(self.solver_iterations)}
        out.update((k, float(v)) for k, v in self.scalars.items())
        return out


@runtime_checkable
class Exporter(Protocol):
    """What the runner calls. ``abort`` must be safe to call at any time, any number of times."""

    def begin(self, info: ShotInfo) -> None: ...

    def write_frame(self, data: FrameData) -> None: ...

    def close(self) -> list[Path]: ...

    def abort(self) -> None: ...


# --------------------------------------------------------------------------------------------
# Pure geometry shared by the backends (no I/O).


@dataclass(frozen=True)
class MergedTopology:
    """All garments of a shot concatenated into one vertex array, in garment order.

    Attributes
    ----------
    faces : ndarray, shape (M, 3), int32
        All triangles, indices into the concatenated vertex array.
    rest_positions : ndarray, shape (N, 3), float64
        All rest positions [m].
    offsets : ndarray, shape (g + 1,), int64
        Garment ``i`` owns vertices ``offsets[i]:offsets[i + 1]``.
    face_offsets : ndarray, shape (g + 1,), int64
        Garment ``i`` owns triangles ``face_offsets[i]:face_offsets[i + 1]``.
    pinned : ndarray, shape (K,), int64
        Global indices of all pinned vertices.
    """

    faces: np.ndarray
    rest_positions: np.ndarray
    offsets: np.ndarray
    face_offsets: np.ndarray
    pinned: np.ndarray


def unique_names(names, sanitize, reserved=(), prefix: str = "") -> list[str]:
    """``sanitize`` each of ``names`` and make the results unique (``a-b`` and ``a_b`` must not
    share a prim or an entity): a repeat gets ``_1``, ``_2``, ... in order; a name that
    sanitizes to one of ``reserved`` (what the exporter itself writes beside them) first gets
    ``prefix`` in front. None of the results is reserved."""
    out: list[str] = []
    seen = set(reserved)
    for name in names:
        base = ident = sanitize(name)
        if ident in seen and ident in reserved and prefix:
            base = ident = sanitize(prefix + ident)
        k = 1
        while ident in seen:
            ident = f"{base}_{k}"
            k += 1
        seen.add(ident)
        out.append(ident)
    return out


def merge_topology(garments: tuple[GarmentTopology, ...]) -> MergedTopology:
    """Concatenate garment topologies, offsetting face and pin indices."""
    counts = [len(g.rest_positions) for g in garments]
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    face_offsets = np.concatenate([[0], np.cumsum([len(g.faces) for g in garments])])
    faces = np.concatenate(
        [np.asarray(g.faces, np.int64) + o for g, o in zip(garments, offsets[:-1])]
    ).astype(np.int32)
    pinned = np.concatenate(
        [np.asarray(g.pinned, np.int64).reshape(-1) + o for g, o in zip(garments, offsets[:-1])]
    )
    rest = np.concatenate([np.asarray(g.rest_positions, np.float64) for g in garments])
    return MergedTopology(faces, rest, offsets, face_offsets.astype(np.int64), pinned)


def face_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unnormalized face normals.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        Vertex positions [m].
    faces : ndarray, shape (m, 3), int
        Triangles.

    Returns
    -------
    ndarray, shape (m, 3), float64
        ``(p1 - p0) x (p2 - p0)``: direction by the right-hand rule, length twice the triangle
        area [m^2].
    """
    p = np.asarray(points, np.float64)
    a, b, c = p[faces[:, 0]], p[faces[:, 1]], p[faces[:, 2]]
    return np.cross(b - a, c - a)


def vertex_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals.

    Each vertex gets the sum of the unnormalized normals of its triangles (so large triangles
    weigh more), then is normalized. Vertices in no triangle, or whose triangles cancel, get
    ``(0, 0, 1)`` rather than NaN, because every consumer (USD, Rerun) rejects or mis-shades NaN.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        Vertex positions [m].
    faces : ndarray, shape (m, 3), int
        Triangles.

    Returns
    -------
    ndarray, shape (n, 3), float64
        Unit normals [dimensionless].
    """
    n = len(points)
    fn = face_normals(points, faces)
    idx = np.asarray(faces).reshape(-1)
    # One bincount per axis is several times faster than np.add.at for this scatter.
    w = np.repeat(fn, 3, axis=0)
    acc = np.stack([np.bincount(idx, weights=w[:, k], minlength=n) for k in range(3)], axis=1)
    length = np.linalg.norm(acc, axis=1)
    ok = length > 1e-300
    out = np.zeros((n, 3))
    out[:, 2] = 1.0
    out[ok] = acc[ok] / length[ok, None]
    return out


# --------------------------------------------------------------------------------------------
# Validation


def check_shot(info: ShotInfo) -> None:
    """Raise ``ValueError`` if ``info`` is inconsistent (shapes, index ranges, frame range)."""
    if not info.shot or "/" in info.shot or "\\" in info.shot:
        raise ValueError(f"shot name must be a non-empty file name, got {info.shot!r}")
    if not (info.fps > 0 and np.isfinite(info.fps)):
        raise ValueError(f"fps must be positive, got {info.fps}")
    if info.frame_end < info.frame_start:
        raise ValueError(f"empty frame range {info.frame_start}..{info.frame_end}")
    if not (info.meters_per_unit > 0 and np.isfinite(info.meters_per_unit)):
        raise ValueError(f"meters_per_unit must be positive, got {info.meters_per_unit}")
    if info.up_axis not in ("Y", "Z"):
        raise ValueError(f"up_axis must be 'Y' or 'Z', got {info.up_axis!r}")
    if not info.garments:
        raise ValueError("a shot needs at least one garment")
    names = [g.name for g in info.garments]
    if len(set(names)) != len(names):
        raise ValueError(f"garment names must be unique, got {names}")
    for g in info.garments:
        n = len(g.rest_positions)
        shape = np.shape(g.rest_positions)
        if shape != (n, 3) or n == 0:
            raise ValueError(f"{g.name}: rest_positions must be (n,3) with n > 0, got {shape}")
        f = np.asarray(g.faces)
        if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"{g.name}: faces must be (m,3) integers, got {f.shape} {f.dtype}")
        if f.size and (f.min() < 0 or f.max() >= n):
            raise ValueError(f"{g.name}: face index out of range 0..{n - 1}")
        if g.uvs is not None and np.shape(g.uvs) != (n, 2):
            raise ValueError(f"{g.name}: uvs must be ({n},2), got {np.shape(g.uvs)}")
        p = np.asarray(g.pinned)
        if p.ndim != 1 or (p.size and (p.min() < 0 or p.max() >= n)):
            raise ValueError(f"{g.name}: pinned must be (k,) indices in 0..{n - 1}")


def check_frame(info: ShotInfo, data: FrameData, expected_frame: int) -> None:
    """Raise ``ValueError`` unless ``data`` is the next frame of ``info`` with matching shapes."""
    if data.frame != expected_frame:
        raise ValueError(f"expected frame {expected_frame}, got {data.frame}")
    if len(data.positions) != len(info.garments):
        raise ValueError(
            f"frame {data.frame}: {len(data.positions)} position arrays for "
            f"{len(info.garments)} garments"
        )
    for g, p in zip(info.garments, data.positions):
        if np.shape(p) != np.shape(g.rest_positions):
            raise ValueError(
                f"frame {data.frame}, {g.name}: positions {np.shape(p)}, "
                f"expected {np.shape(g.rest_positions)}"
            )
        # A non-finite position means the solve blew up; refuse it rather than write a cache
        # that viewers display as garbage (or, for USD extents, reject).
        if not np.isfinite(p).all():
            raise ValueError(f"frame {data.frame}, {g.name}: non-finite positions")
    if data.wind is not None and np.shape(data.wind) != (3,):
        raise ValueError(f"frame {data.frame}: wind must be (3,), got {np.shape(data.wind)}")


# --------------------------------------------------------------------------------------------
# Bookkeeping shared by the file-writing backends


class FileExporter(abc.ABC):
    """Base class that owns the life cycle; a backend implements the four ``_hooks``.

    It validates the shot and every frame (frames must arrive in order and cover the whole
    range), writes nothing itself, and keeps the list of temporary paths: ``close`` renames them
    onto the final names after ``_finish`` succeeded, ``abort`` deletes them. Any exception in
    ``write_frame`` or ``close`` aborts the exporter before it propagates, so even a caller that
    forgets ``abort`` is left with no partial file.

    Parameters
    ----------
    out_dir : Path
        Output directory, normally ``<out>/<shot>/``; created by ``begin`` if missing.
    """

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = Path(out_dir)
        self.info: ShotInfo | None = None
        self._state = "new"  # new -> open -> closed | aborted
        self._next_frame = 0
        self._finals: list[Path] = []

    # ---- hooks -----------------------------------------------------------------------------

    @abc.abstractmethod
    def _outputs(self, info: ShotInfo) -> list[Path]:
        """Final paths this backend will produce for ``info`` (under ``self.out_dir``)."""

    @abc.abstractmethod
    def _begin(self, info: ShotInfo) -> None:
        """Open the temporary files (``self.temp(final)``) and write the topology."""

    @abc.abstractmethod
    def _write(self, data: FrameData) -> None:
        """Write one validated frame."""

    @abc.abstractmethod
    def _finish(self) -> None:
        """Complete and close every temporary file; ``close`` renames them afterwards."""

    def _release(self) -> None:
        """Drop open handles without completing them (called by ``abort``); default: nothing."""

    # ---- protocol --------------------------------------------------------------------------

    @property
    def n_frames(self) -> int:
        """Frames in the shot's range."""
        assert self.info is not None
        return self.info.frame_end - self.info.frame_start + 1

    @property
    def frames_written(self) -> int:
        """Frames accepted so far."""
        return 0 if self.info is None else self._next_frame - self.info.frame_start

    def temp(self, final: Path) -> Path:
        """The temporary path a backend writes instead of ``final`` (keeps the extension)."""
        return temp_path(final)

    def begin(self, info: ShotInfo) -> None:
        if self._state != "new":
            raise RuntimeError(f"begin() called on a {self._state} exporter")
        check_shot(info)
        self.info = info
        self._next_frame = info.frame_start
        self._finals = [inside(self.out_dir, f) for f in self._outputs(info)]
        self._state = "open"
        self._guarded(lambda: self.out_dir.mkdir(parents=True, exist_ok=True))
        self._guarded(self._begin, info)

    def write_frame(self, data: FrameData) -> None:
        if self._state != "open":
            raise RuntimeError(f"write_frame() called on a {self._state} exporter")
        assert self.info is not None
        self._guarded(check_frame, self.info, data, self._next_frame)
        self._guarded(self._write, data)
        self._next_frame += 1

    def close(self) -> list[Path]:
        if self._state != "open":
            raise RuntimeError(f"close() called on a {self._state} exporter")
        assert self.info is not None
        if self._next_frame != self.info.frame_end + 1:
            self.abort()
            raise ValueError(
                f"close() after {self.frames_written} of {self.n_frames} frames: "
                "an incomplete cache is never finalized"
            )
        self._guarded(self._finish)
        self._guarded(self._rename_all)
        self._state = "closed"
        return list(self._finals)

    def abort(self) -> None:
        if self._state in ("new", "open"):
            try:
                self._release()
            finally:
                self._state = "aborted"
                for final in self._finals:
                    self.temp(final).unlink(missing_ok=True)

    # ---- internals -------------------------------------------------------------------------

    def _guarded(self, fn, *args) -> None:
        """Call ``fn``; on any exception abort (delete temporaries) and re-raise it."""
        try:
            fn(*args)
        except BaseException:
            self.abort()
            raise

    def _rename_all(self) -> None:
        for final in self._finals:
            os.replace(self.temp(final), final)


class NullExporter:
    """Accepts everything, writes nothing; counts what it was given (for tests and dry runs).

    Parameters
    ----------
    out_dir : Path
        Ignored (kept so every backend has the same constructor).
    """

    def __init__(self, out_dir: Path | None = None) -> None:
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.info: ShotInfo | None = None
        self.frames_written = 0
        self.closed = False
        self.aborted = False

    def begin(self, info: ShotInfo) -> None:
        self.info = info

    def write_frame(self, data: FrameData) -> None:
        self.frames_written += 1

    def close(self) -> list[Path]:
        self.closed = True
        return []

    def abort(self) -> None:
        self.aborted = True
