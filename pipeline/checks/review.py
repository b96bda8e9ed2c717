"""Two bakes side by side in one Rerun recording (``muslin review A B``).

A bake is read from a shot's output folder (its ``<shot>.npz``, else its ``<shot>.rrd``, and
the per-frame series of its ``report.json``) or from a ``.rrd`` or ``.npz`` file. The review
recording holds, on one ``frame`` timeline (the frames both bakes have)::

    world                        ViewCoordinates (static): right-handed, the bakes' up axis
    world/a/<garment>            Mesh3D: bake A
    world/b/<garment>            Mesh3D: bake B, shifted along +x by 1.25 times A's width
    world/difference/<garment>   Mesh3D: bake B shifted twice as far, coloured by each
                                 vertex's distance from A (green 0, red at ``scale`` and beyond)
    world/difference/worst       Points3D: the vertex farthest from A in the frame
    stats/difference/max, /rms   Scalars: the frame's largest and RMS vertex distance [m]
    stats/<series>/a, /b         Scalars: each series both bakes have (energies, strain, ...)

The difference needs the same garments with the same vertices in both; without that the two
are still shown side by side, and ``Review.comparable`` is False. ``rerun`` is imported inside
the functions that need it.
"""

from __future__ import annotations

import json
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.io.atomic import atomic_path

_NAMESPACE = uuid.UUID("6d75736c-696e-4d75-736c-696e72657669")  # fixed: ids must not drift
_A_RGB, _B_RGB = (200, 120, 90), (90, 140, 205)
_SAME, _FAR = np.array([60.0, 180.0, 75.0]), np.array([220.0, 40.0, 40.0])
SHIFT = 1.25   # bake B stands this many of A's widths to the right of A
Y_UP_XYZ = [3, 1, 6]   # rerun's ViewCoordinates RIGHT_HAND_Y_UP (right, up, back)


class ReviewError(Exception):
    """A bake cannot be read (missing, unreadable or empty)."""


@dataclass(frozen=True)
class GarmentTrack:
    """One garment of a bake: fixed triangles, positions per frame.

    Attributes
    ----------
    name : str
    faces : ndarray, shape (m, 3), int
    positions : ndarray, shape (k, n, 3), float64
        Positions [m] at each of ``Bake.frames``.
    """

    name: str
    faces: np.ndarray
    positions: np.ndarray


@dataclass(frozen=True)
class Bake:
    """A finished bake as the review reads it.

    Attributes
    ----------
    label : str
        What it is called in the recording (its shot name, or the file's stem).
    frames : ndarray, shape (k,), int
        Frame numbers, increasing.
    garments : tuple of GarmentTrack
    series : dict of str to dict of int to float
        Per-frame series (name -> frame -> value).
    up_axis : str
        ``"Z"`` or ``"Y"``.
    """

    label: str
    frames: np.ndarray
    garments: tuple[GarmentTrack, ...]
    series: dict[str, dict[int, float]] = field(default_factory=dict)
    up_axis: str = "Z"


# ---- reading ------------------------------------------------------------------------------


def load_bake(path: Path) -> Bake:
    """A bake from a shot output folder, a ``.npz`` cache or a ``.rrd`` recording.

    Raises ``ReviewError`` if there is nothing readable there."""
    path = Path(path)
    if path.is_dir():
        for candidate in (path / f"{path.name}.npz", path / f"{path.name}.rrd",
                          *sorted(path.glob("*.npz")), *sorted(path.glob("*.rrd"))):
            if candidate.is_file():
                bake = load_bake(candidate)
                series = _report_series(path / "report.json")
                return Bake(bake.label, bake.frames, bake.garments,
                            series or bake.series, bake.up_axis)
        raise ReviewError(f"{path}: no <shot>.npz or <shot>.rrd in this folder")
    if not path.is_file():
        raise ReviewError(f"{path}: no such file or folder")
    try:
        if path.suffix == ".npz":
            return _load_npz(path)
        if path.suffix == ".rrd":
            return _load_rrd(path)
    except (OSError, ValueError, KeyError) as exc:
        raise ReviewError(f"{path}: cannot read it ({type(exc).__name__}: {exc})") from exc
    raise ReviewError(f"{path}: expected a shot output folder, a .npz or a .rrd file")


def _report_series(path: Path) -> dict[str, dict[int, float]]:
    """name -> frame -> value of every numeric per-frame entry of a report (wall times but)."""
    if not path.is_file():
        return {}
    report = json.loads(path.read_text())
    out: dict[str, dict[int, float]] = {}
    for rec in report.get("per_frame", []):
        for name, value in rec.items():
            if name in ("frame", "wall_time") or isinstance(value, bool) \
                    or not isinstance(value, (int, float)):
                continue
            out.setdefault(name, {})[int(rec["frame"])] = float(value)
    return out


def _load_npz(path: Path) -> Bake:
    with np.load(path, allow_pickle=False) as z:
        pos = np.asarray(z["positions"], np.float64)
        faces = np.asarray(z["faces"], np.int64)
        offsets = np.asarray(z["garment_offsets"], np.int64)
        names = [str(n) for n in z["garment_names"]]
        frames = np.asarray(z["frames"], np.int64)
    from pipeline.exporters.rrd import GARMENT_RESERVED, entity_names

    # named as a recording names them, so that a bake's NPZ and RRD compare garment by garment
    names = entity_names(names, GARMENT_RESERVED)
    tracks = []
    for g, name in enumerate(names):
        a, b = offsets[g], offsets[g + 1]
        mine = np.all((faces >= a) & (faces < b), axis=1)
        tracks.append(GarmentTrack(name, faces[mine] - a, pos[:, a:b]))
    tracks.sort(key=lambda tr: tr.name)
    return Bake(path.stem, frames, tuple(tracks))


def _load_rrd(path: Path) -> Bake:
    """The garments (``world/<name>`` meshes with per-frame positions, colliders and the
    per-vertex colour children left out) and ``stats/*`` series of a Muslin recording."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    label = path.stem
    triangles: dict[str, np.ndarray] = {}
    positions: dict[str, dict[int, np.ndarray]] = {}
    series: dict[str, dict[int, float]] = {}
    up = "Z"
    for chunk in reader.store().stream().to_chunks():
        entity = chunk.entity_path
        parts = entity.strip("/").split("/")
        batch = chunk.to_record_batch()
        columns = batch.schema.names
        if entity == "/world" and chunk.is_static and "ViewCoordinates:xyz" in columns:
            xyz = np.ravel(batch.column("ViewCoordinates:xyz")[0].as_py()).tolist()
            up = "Y" if xyz == Y_UP_XYZ else "Z"
        if entity == "/__properties" and chunk.is_static and "RecordingInfo:name" in columns:
            label = str(np.ravel(batch.column("RecordingInfo:name")[0].as_py())[0]) or label
        if len(parts) == 2 and parts[0] == "world" and parts[1] != "colliders":
            if chunk.is_static and "Mesh3D:triangle_indices" in columns:
                triangles[parts[1]] = np.array(batch.column("Mesh3D:triangle_indices")[0]
                                               .as_py(), np.int64).reshape(-1, 3)
            elif not chunk.is_static and "Mesh3D:vertex_positions" in columns:
                into = positions.setdefault(parts[1], {})
                for f, cell in zip(batch.column("frame").to_pylist(),
                                   batch.column("Mesh3D:vertex_positions")):
                    if cell.is_valid:
                        into[int(f)] = np.array(cell.as_py(), np.float64)
        elif len(parts) >= 2 and parts[0] == "stats" and not chunk.is_static \
                and "Scalars:scalars" in columns:
            into = series.setdefault("/".join(parts[1:]), {})
            for f, cell in zip(batch.column("frame").to_pylist(),
                               batch.column("Scalars:scalars")):
                if cell.is_valid:
                    into[int(f)] = float(cell.as_py()[0])
    # by name, as _load_npz orders them (the recording's chunks come in no garment order)
    names = sorted(n for n in triangles if positions.get(n))
    if not names:
        raise ValueError("no garment meshes with per-frame positions in it")
    frames = sorted(set.intersection(*(set(positions[n]) for n in names)))
    tracks = tuple(GarmentTrack(n, triangles[n],
                                np.stack([positions[n][f] for f in frames])) for n in names)
    return Bake(label, np.asarray(frames, np.int64), tracks, series, up)


# ---- comparing ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Review:
    """What the review found.

    Attributes
    ----------
    frames : ndarray, shape (k,)
        The frames both bakes have.
    comparable : bool
        Same garment names, vertex counts and triangles: the difference is defined.
    max_difference, rms_difference : ndarray, shape (k,)
        Per frame, the largest and the RMS vertex distance between B and A [m] (NaN when
        not comparable).
    reason : str
        Why they are not comparable ("" if they are).
    """

    frames: np.ndarray
    comparable: bool
    max_difference: np.ndarray
    rms_difference: np.ndarray
    reason: str = ""


def compare(a: Bake, b: Bake) -> Review:
    """Frames in common and the per-frame distance of B from A."""
    frames = np.intersect1d(a.frames, b.frames)
    if not len(frames):
        raise ReviewError(f"{a.label} (frames {a.frames[0]}-{a.frames[-1]}) and {b.label} "
                          f"(frames {b.frames[0]}-{b.frames[-1]}) share no frame")
    reason = ""
    if [g.name for g in a.garments] != [g.name for g in b.garments]:
        reason = "the garments differ"
    elif any(ga.positions.shape[1] != gb.positions.shape[1]
             or not np.array_equal(ga.faces, gb.faces)
             for ga, gb in zip(a.garments, b.garments)):
        reason = "a garment's mesh differs"
    nan = np.full(len(frames), np.nan)
    if reason:
        return Review(frames, False, nan, nan.copy(), reason)
    d = np.concatenate([_distances(ga, gb, a.frames, b.frames, frames)
                        for ga, gb in zip(a.garments, b.garments)], axis=1)
    return Review(frames, True, d.max(axis=1), np.sqrt((d ** 2).mean(axis=1)))


def _distances(ga: GarmentTrack, gb: GarmentTrack, fa, fb, frames) -> np.ndarray:
    """(k, n) vertex distances [m] between two tracks at ``frames``."""
    ia, ib = np.searchsorted(fa, frames), np.searchsorted(fb, frames)
    return np.linalg.norm(gb.positions[ib] - ga.positions[ia], axis=2)


# ---- writing ------------------------------------------------------------------------------


def write_review(path: Path, a: Bake, b: Bake, scale: float | None = None) -> Review:
    """Write the review recording of bakes ``a`` and ``b`` to ``path`` atomically.

    Parameters
    ----------
    path : Path
        The ``.rrd`` to write.
    a, b : Bake
    scale : float, optional
        Distance [m] coloured fully red; default the largest distance over the shot.

    Returns
    -------
    Review
    """
    import rerun as rr
    import rerun.blueprint as rrb

    rev = compare(a, b)
    ia, ib = np.searchsorted(a.frames, rev.frames), np.searchsorted(b.frames, rev.frames)
    allpos = np.concatenate([g.positions[ia].reshape(-1, 3) for g in a.garments])
    width = float(np.ptp(allpos[:, 0])) if len(allpos) else 1.0
    step = np.array([SHIFT * width if width > 0 else 1.0, 0.0, 0.0])
    if scale is None:
        top = float(np.nanmax(rev.max_difference)) if rev.comparable else 0.0
        scale = top if top > 0 else 1.0
    series = [s for s in a.series if s in b.series]
    path = Path(path)
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream("muslin_review",
                                 recording_id=str(uuid.uuid5(_NAMESPACE, f"{a.label}|{b.label}")))
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        rec.save(tmp)
        rec.send_recording_name(f"{a.label} (a) vs {b.label} (b)")
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_UP if a.up_axis == "Y"
                else rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        parts = [("a", a, _A_RGB), ("b", b, _B_RGB)]
        if rev.comparable:
            parts.append(("difference", b, None))
        for side, bake, rgb in parts:
            for g in bake.garments:
                rec.log(f"world/{side}/{g.name}", rr.Mesh3D.from_fields(
                    triangle_indices=np.asarray(g.faces, np.uint32), albedo_factor=rgb),
                    static=True)
        for i, frame in enumerate(rev.frames):
            rec.set_time("frame", sequence=int(frame))
            for ga in a.garments:
                rec.log(f"world/a/{ga.name}", rr.Mesh3D.from_fields(
                    vertex_positions=ga.positions[ia[i]].astype(np.float32)))
            for gb in b.garments:
                rec.log(f"world/b/{gb.name}", rr.Mesh3D.from_fields(
                    vertex_positions=(gb.positions[ib[i]] + step).astype(np.float32)))
            if rev.comparable:
                worst, worst_d = None, -1.0
                for ga, gb in zip(a.garments, b.garments):
                    d = np.linalg.norm(gb.positions[ib[i]] - ga.positions[ia[i]], axis=1)
                    s = np.clip(d / scale, 0.0, 1.0)[:, None]
                    p = gb.positions[ib[i]] + 2 * step
                    rec.log(f"world/difference/{gb.name}", rr.Mesh3D.from_fields(
                        vertex_positions=p.astype(np.float32),
                        vertex_colors=(_SAME + s * (_FAR - _SAME)).round().astype(np.uint8)))
                    k = int(np.argmax(d))
                    if d[k] > worst_d:
                        worst, worst_d = p[k], float(d[k])
                rec.log("world/difference/worst", rr.Points3D([worst], colors=(230, 30, 30),
                                                              radii=0.015))
                rec.log("stats/difference/max", rr.Scalars(float(rev.max_difference[i])))
                rec.log("stats/difference/rms", rr.Scalars(float(rev.rms_difference[i])))
            for name in series:
                for side, bake in (("a", a), ("b", b)):
                    value = bake.series[name].get(int(frame))
                    if value is not None:
                        rec.log(f"stats/{name}/{side}", rr.Scalars(value))
        plots = (["difference"] if rev.comparable else []) + series
        rec.send_blueprint(rrb.Blueprint(rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name=f"a | b | difference ({scale:.3g} m = red)"
                              if rev.comparable else "a | b"),
            rrb.Vertical(*(rrb.TimeSeriesView(origin=f"stats/{s}", name=s) for s in plots)),
            column_shares=[3, 2])))
        rec.flush()
        rec.disconnect()
    return rev


__all__ = ["Bake", "GarmentTrack", "Review", "ReviewError", "compare", "load_bake",
           "write_review"]
