"""Animated point positions: the time samples of a USD mesh's points, or a PC2 point cache.

Both give ``PointSamples``: sample times in frames (USD time codes, or the PC2 cache's start
frame plus its sample rate) and the points at each, in metres (``scale`` applied, USD points in
world space through the prim's transform at each sample).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.io.formats import USD_SUFFIXES
from pipeline.io.meshes import MeshError
from pipeline.io.pc2 import read_pc2


@dataclass(frozen=True)
class PointSamples:
    """Positions of k points at s sample times.

    Attributes
    ----------
    frames : ndarray, shape (s,), float64
        Sample times in frames, strictly increasing.
    points : ndarray, shape (s, k, 3), float64
        Positions in m.
    """

    frames: np.ndarray
    points: np.ndarray

    def at(self, frame: float) -> np.ndarray:
        """Positions (k, 3) at a (fractional) frame: linear between samples, the first or
        last sample outside them."""
        f = self.frames
        if len(f) == 1 or frame <= f[0]:
            return self.points[0]
        if frame >= f[-1]:
            return self.points[-1]
        j = int(np.searchsorted(f, frame, side="right")) - 1
        a = (frame - f[j]) / (f[j + 1] - f[j])
        return (1.0 - a) * self.points[j] + a * self.points[j + 1]

    def rate(self, frame: float) -> np.ndarray:
        """d(positions)/d(frame) (k, 3) in m per frame: the slope of the segment holding the
        frame (0 outside the samples; at a sample, the segment that starts there)."""
        f = self.frames
        if len(f) == 1 or frame < f[0] or frame >= f[-1]:
            return np.zeros_like(self.points[0])
        j = int(np.searchsorted(f, frame, side="right")) - 1
        return (self.points[j + 1] - self.points[j]) / (f[j + 1] - f[j])


def read_point_cache(path: Path, scale: float = 1.0) -> PointSamples:
    """A PC2 point cache (little-endian POINTCACHE2 version 1)."""
    try:
        header, pts = read_pc2(path)
    except OSError as exc:
        raise MeshError(f"cannot read point cache {path}: {exc.strerror or exc}") from exc
    except ValueError as exc:
        raise MeshError(str(exc)) from None
    if pts.shape[0] < 1 or not float(header["sample_rate"]) > 0:
        raise MeshError(f"{path}: a point cache needs samples and a positive sample rate")
    frames = float(header["start_frame"]) + float(header["sample_rate"]) * np.arange(len(pts))
    return PointSamples(frames, pts.astype(np.float64) * scale)


def read_usd_point_samples(path: Path, prim_path: str | None = None,
                           scale: float = 1.0, fps: float | None = None) -> PointSamples | None:
    """The time samples of a ``UsdGeom.Mesh``'s points (the prim at ``prim_path``, default the
    only mesh), in world space, at the time samples of its points and of the transforms of
    it and its ancestors; None where neither is time-sampled.

    Sample times are the time codes; with ``fps`` (the shot's) they are frames at that rate
    where the stage authors another ``timeCodesPerSecond`` (time code c is c / tcps s, frame
    f is f / fps s); a stage that authors none keeps time code = frame."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise MeshError(f"cannot open USD stage {path}")
    from pipeline.io.meshes import only_mesh

    prim = stage.GetPrimAtPath(prim_path) if prim_path is not None else only_mesh(stage, path)
    if prim is None or not prim.IsValid() or not prim.IsA(UsdGeom.Mesh):
        raise MeshError(f"{path}: no mesh prim {prim_path or ''}".rstrip())
    from pipeline.io.meshes import transform_samples

    attr = UsdGeom.Mesh(prim).GetPointsAttr()
    # the points' samples and those of the transforms above them: a body whose object
    # transform is keyed (Blender's export of an animated object) moves too
    times = sorted(set(attr.GetTimeSamples()) | set(transform_samples(prim)))
    if not times:
        return None
    xf = UsdGeom.Xformable(prim)
    out = []
    for t in times:
        code = Usd.TimeCode(t)
        p = np.asarray(attr.Get(code), np.float64).reshape(-1, 3)
        m = np.asarray(xf.ComputeLocalToWorldTransform(code), np.float64)
        homo = np.hstack([p, np.ones((len(p), 1))]) @ m
        out.append(homo[:, :3] / homo[:, 3:4])
    if len({len(p) for p in out}) != 1:
        raise MeshError(f"{path}: mesh {prim.GetPath()} changes its point count over time")
    frames = np.asarray(times, np.float64)
    layer = stage.GetRootLayer()
    if fps is not None and layer.HasTimeCodesPerSecond():
        tcps = float(layer.timeCodesPerSecond)
        if tcps > 0 and tcps != float(fps):
            frames = frames * (float(fps) / tcps)
    return PointSamples(frames, np.stack(out) * scale)


def is_usd(path: Path) -> bool:
    return Path(path).suffix.lower() in USD_SUFFIXES


__all__ = ["PointSamples", "read_point_cache", "read_usd_point_samples", "is_usd"]


def write_usd_point_samples(path: Path, triangles: np.ndarray, samples: PointSamples,
                            fps: float, prim: str = "/Body") -> None:
    """A USD stage (``.usda`` or ``.usdc`` by suffix) holding one ``UsdGeom.Mesh`` at ``prim``
    whose points are time-sampled at ``samples.frames`` (time code = frame), Z up, metres."""
    from pxr import Usd, UsdGeom, Vt

    from pipeline.io.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        stage = Usd.Stage.CreateNew(str(tmp))   # the temporary name keeps the suffix
        stage.SetStartTimeCode(float(samples.frames[0]))
        stage.SetEndTimeCode(float(samples.frames[-1]))
        stage.SetTimeCodesPerSecond(fps)
        stage.SetFramesPerSecond(fps)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        mesh = UsdGeom.Mesh.Define(stage, prim)
        stage.SetDefaultPrim(mesh.GetPrim())
        tris = np.asarray(triangles, np.int32)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(tris), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(tris.reshape(-1)))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        attr = mesh.CreatePointsAttr()
        for f, p in zip(samples.frames, samples.points):
            attr.Set(Vt.Vec3fArray.FromNumpy(np.asarray(p, np.float32)), Usd.TimeCode(float(f)))
        stage.GetRootLayer().Save()
        del stage, mesh, attr   # unload the layer before the rename
