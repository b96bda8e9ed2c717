"""What a built scene tells its consumers (exporters, review): the garments' topology, the
colliders' display geometry and motion, and the shot's timing."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:   # the config models are heavier than what exporters otherwise import
    from pipeline.config.schema import PreviewConfig


@dataclass(frozen=True)
class GarmentTopology:
    """The fixed topology and rest state of one garment.

    Attributes
    ----------
    name : str
        Garment name, unique within a shot (exporters sanitize it where a format needs to).
    faces : ndarray, shape (m, 3), int32
        Triangles, vertex indices local to this garment, counter-clockwise seen from the front.
    rest_positions : ndarray, shape (n, 3), float64
        Rest (initial) vertex positions [m].
    uvs : ndarray, shape (n, 2), float, or None
        Per-vertex texture coordinates [dimensionless], or None if the garment has none.
    pinned : ndarray, shape (k,), int
        Local indices of the pinned vertices; may be empty.
    face_counts, face_indices : ndarray, shapes (F,) and (C,), int, or None
        The artist's faces (quads, n-gons) in file order, which ``faces`` triangulates; None
        where the triangles are the faces.
    uv_values, uv_indices : ndarray, shapes (k, 2) float and (C,) int, or None
        Face-varying texture coordinates: each face corner's row of ``uv_values`` (UV seams
        kept); None without them.
    groups : dict of str to ndarray (k,) int
        Named vertex groups (local indices).
    maps : dict of str to ndarray (n,) float
        Named per-vertex weight maps.
    loose_edges : ndarray, shape (e, 2), int, or None
        Edges in no face (sewing edges), local indices.
    transform : ndarray, shape (4, 4), float64, or None
        Where the artist's mesh had a transform (a USD prim under a moved parent): its
        local-to-world matrix in the cache axes, translation in m (row vectors, ``[p, 1] @
        transform``). Positions and ``rest_positions`` are in the world; the caches that give
        the artist's mesh back (USD, PC2, rest OBJ) write ``local(p)`` and the USD mesh this
        transform. None: the identity.
    left_handed : bool
        The artist's faces (``face_indices``) are clockwise seen from the front (a USD mesh
        authored ``orientation = leftHanded``); ``faces`` are counter-clockwise all the same.
    face_sets : dict of str to pipeline.io.meshes.FaceSet
        The artist's face sets (materials, USD face subsets), indices into the artist's faces.
    """

    name: str
    faces: np.ndarray
    rest_positions: np.ndarray
    uvs: np.ndarray | None
    pinned: np.ndarray
    face_counts: np.ndarray | None = None
    face_indices: np.ndarray | None = None
    uv_values: np.ndarray | None = None
    uv_indices: np.ndarray | None = None
    groups: dict = field(default_factory=dict)
    maps: dict = field(default_factory=dict)
    loose_edges: np.ndarray | None = None
    transform: np.ndarray | None = None
    left_handed: bool = False
    face_sets: dict = field(default_factory=dict)

    def local(self, p: np.ndarray) -> np.ndarray:
        """World positions (n, 3) in m in the garment's own frame (``transform``'s inverse)."""
        p = np.asarray(p, np.float64)
        if self.transform is None:
            return p
        inv = np.linalg.inv(self.transform)
        return p @ inv[:3, :3] + inv[3, :3]

    def polygons(self) -> tuple[np.ndarray, np.ndarray]:
        """(face_counts (F,), face_indices (C,)): the artist's faces, else the triangles."""
        if self.face_counts is not None:
            return np.asarray(self.face_counts), np.asarray(self.face_indices)
        f = np.asarray(self.faces)
        return np.full(len(f), 3), f.reshape(-1)

    def corner_uvs(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(uv table (k, 2), row per corner of ``polygons()`` (C,)) or None without UVs."""
        if self.uv_values is not None and self.face_counts is not None:
            return np.asarray(self.uv_values), np.asarray(self.uv_indices)
        if self.uvs is None:
            return None
        return np.asarray(self.uvs), self.polygons()[1]


@dataclass(frozen=True)
class ColliderInfo:
    """A rigid collider in the shot, for display.

    Attributes
    ----------
    name : str
        Collider name.
    kind : str
        One of ``"plane"``, ``"sphere"``, ``"box"``, ``"capsule"``, ``"mesh"``.
    vertices : ndarray, shape (k, 3), float64
        A display triangulation in the collider's own frame [m] (a finite square for a plane).
    faces : ndarray, shape (m, 3), int32
        Its triangles.
    params : dict
        The shape in the collider frame [m]: ``center``/``radius`` (sphere), ``center``/
        ``half_extents``/``rotation`` (box, rotation (3, 3)), ``a``/``b``/``radius``
        (capsule), ``point``/``normal`` (plane); empty for a mesh.
    transform : callable or None
        ``t [s since frame_start] -> (R (3, 3), p (3,) [m])``, world = R @ local + p; None
        for a static collider.
    points : callable or None
        A deforming mesh: ``t [s since frame_start] -> (k, 3) [m]``, its vertices (the
        display vertices) in the world at t; None for a rigid collider.
    thickness : float
        Contact layer [m]: cloth this close to the surface is in contact.
    distance : callable or None
        ``(x (k, 3) [m], t [s]) -> (k,)``: signed distance [m] of world points from the
        surface at time t (negative inside); None where unknown.
    """

    name: str
    kind: str
    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int32))
    params: dict = field(default_factory=dict)
    transform: Callable[[float], tuple[np.ndarray, np.ndarray]] | None = None
    points: Callable[[float], np.ndarray] | None = None
    thickness: float = 0.0
    distance: Callable[[np.ndarray, float], np.ndarray] | None = None

    @property
    def moving(self) -> bool:
        """Whether the display geometry changes over the shot (transform or deformation)."""
        return self.transform is not None or self.points is not None

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(R, p) at time t [s]; the identity for a static collider."""
        if self.transform is None:
            return np.eye(3), np.zeros(3)
        R, p = self.transform(t)
        return np.asarray(R, np.float64), np.asarray(p, np.float64)

    def world_vertices(self, t: float) -> np.ndarray:
        """The display vertices (k, 3) placed at time t [s]."""
        if self.points is not None:
            return np.asarray(self.points(t), np.float64)
        R, p = self.pose(t)
        return np.asarray(self.local_vertices(t), np.float64) @ R.T + p

    def local_vertices(self, t: float) -> np.ndarray:
        """The display vertices (k, 3) in the collider frame at time t [s]."""
        return self.vertices if self.points is None else self.points(t)


@dataclass(frozen=True)
class ShotInfo:
    """What an exporter needs to know before the first frame.

    Attributes
    ----------
    shot : str
        Shot name; the base name of every output file.
    fps : float
        Frames per second [1/s].
    frame_start, frame_end : int
        Frame range, both inclusive: the runner writes frames ``frame_start..frame_end``, one
        ``write_frame`` call each, in order.
    garments : tuple of GarmentTopology
        The garments, in the order their positions appear in :class:`FrameData`.
    up_axis : str
        ``"Z"`` or ``"Y"``: the axes of the positions (rest and per frame); the caches of a
        Y-up garment file are Y up so that they apply to it unchanged.
    meters_per_unit : float
        The unit files are written in [m] (the garment file's unit, so that a cache applies
        to the artist's mesh unchanged); positions are always given in metres.
    colliders : tuple of ColliderInfo
        Rigid colliders to display (may be empty); frame f is at ``t = (f - frame_start) /
        fps`` of their ``transform``.
    preview : PreviewConfig or None
        How the preview draws the shot (the config's ``preview`` section); None: its
        defaults.
    """

    shot: str
    fps: float
    frame_start: int
    frame_end: int
    garments: tuple[GarmentTopology, ...]
    up_axis: str = "Z"
    meters_per_unit: float = 1.0
    colliders: tuple[ColliderInfo, ...] = ()
    preview: PreviewConfig | None = None

    def time_of(self, frame: int) -> float:
        """Time [s] of a frame, 0 at ``frame_start``."""
        return (frame - self.frame_start) / self.fps
