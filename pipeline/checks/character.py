"""A procedural character for the example shot ``configs/character_turn.yaml``.

The body is a flattened capsule for the torso and one capsule per arm (separate closed
meshes that do not touch, so the signed distance never sees a buried surface), animated at
every other frame: the arms rise by 25° about their shoulders while the whole body turns 50°
about z (smoothstep over frames 1-36, still after). ``write_assets(folder)`` writes
``character.usdc`` (a mesh with time-sampled points) and ``character_shirt.obj`` (the
T-shirt of ``solvers.mesh.tee_shirt``, sized to the body); the result is deterministic, so the
committed assets can be regenerated with ``python -m pipeline.checks.character configs/assets``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.checks.shirt import write_obj
from pipeline.io.animation import PointSamples, write_usd_point_samples
from solvers.mesh import tee_shirt

FPS = 24.0
LAST_FRAME = 48
SHOULDER_Z = 1.5     # m
SHIRT = dict(spacing=0.04, width=0.52, height=0.64, sleeve=0.24, sleeve_height=0.2, neck=0.2,
             depth=0.3, top=1.6)


def capsule_mesh(a, b, radius: float, around: int = 14, rings: int = 4, scale=(1.0, 1.0)):
    """A closed capsule around the segment a–b (outward faces): vertices (k, 3), triangles.
    ``scale`` stretches its cross-section along the two axes normal to a–b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    axis = b - a
    length = float(np.linalg.norm(axis))
    axis /= length
    helper = np.array([0.0, 1.0, 0.0]) if abs(axis[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(helper, axis)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    # latitude rings from the a-pole to the b-pole; the cylinder between the hemispheres in
    # bands about as long as the triangles are wide (a mesh collider finds the closest
    # triangle among those with the nearest centroids, which slivers would defeat)
    bands = max(int(np.ceil(length / (2 * np.pi * radius / around))), 1)
    lat = np.concatenate([np.linspace(-np.pi / 2, 0, rings + 1)[1:], np.zeros(bands - 1),
                          np.linspace(0, np.pi / 2, rings + 1)[:-1]])
    shift = np.concatenate([np.zeros(rings), np.linspace(0, length, bands + 1)[1:-1],
                            np.full(rings, length)])
    phi = 2 * np.pi * np.arange(around) / around
    verts = [a - radius * axis]
    for th, s in zip(lat, shift, strict=True):
        for p in phi:
            radial = scale[0] * np.cos(p) * e1 + scale[1] * np.sin(p) * e2
            verts.append(a + (s + radius * np.sin(th)) * axis + radius * np.cos(th) * radial)
    verts.append(b + radius * axis)
    tris = [[0, 1 + (j + 1) % around, 1 + j] for j in range(around)]
    n_rings = len(lat)
    for r in range(n_rings - 1):
        for j in range(around):
            p, q = 1 + r * around + j, 1 + r * around + (j + 1) % around
            tris += [[p, q, q + around], [p, q + around, p + around]]
    top = len(verts) - 1
    last = 1 + (n_rings - 1) * around
    tris += [[last + j, last + (j + 1) % around, top] for j in range(around)]
    return np.array(verts), np.array(tris, np.int64)


def _smooth(a):
    a = np.clip(a, 0.0, 1.0)
    return a * a * (3 - 2 * a)


def character(frames) -> tuple[np.ndarray, PointSamples]:
    """The body's triangles and its points at ``frames``."""
    torso, torso_tris = capsule_mesh([0, 0, 1.02], [0, 0, 1.42], 0.16, scale=(1.0, 0.55))
    parts, tris = [(torso, None, 0.0)], [torso_tris]
    offset = len(torso)
    for side in (-1.0, 1.0):
        shoulder = np.array([side * 0.2, 0.0, SHOULDER_Z])
        v, t = capsule_mesh(shoulder + [side * 0.02, 0, 0], shoulder + [side * 0.3, 0, 0],
                            0.045, around=10, rings=3)
        parts.append((v, shoulder, side))
        tris.append(t + offset)
        offset += len(v)
    out = []
    for f in frames:
        s = _smooth((f - 1) / 35.0)
        turn = Rotation.from_euler("z", 50.0 * s, degrees=True).as_matrix()
        pts = []
        for v, shoulder, side in parts:
            if shoulder is None:
                pts.append(v)
                continue
            lift = Rotation.from_euler("y", -side * 25.0 * s, degrees=True).as_matrix()
            pts.append((v - shoulder) @ lift.T + shoulder)
        out.append(np.concatenate(pts) @ turn.T)
    return np.concatenate(tris), PointSamples(np.asarray(frames, float),
                                              np.array(out).astype(np.float32).astype(float))


def write_assets(folder: Path) -> None:
    folder = Path(folder)
    tris, samples = character(np.arange(1, LAST_FRAME + 1, 2))
    write_usd_point_samples(folder / "character.usdc", tris, samples, FPS)
    shirt, _ = tee_shirt(**SHIRT)
    write_obj(folder / "character_shirt.obj", shirt.rest, shirt.quads)


if __name__ == "__main__":
    write_assets(Path(sys.argv[1] if len(sys.argv) > 1 else "configs/assets"))
