"""Golden review recordings: ``<shot>_golden_review.rrd``, golden and new mesh side by side.

Entities (timeline ``frame``, the golden frames only)::

    world                      ViewCoordinates (static, Z up)
    world/golden               Mesh3D: the golden positions, grey
    world/new                  Mesh3D: the re-simulated positions, shifted along +x by the
                               golden's x extent plus 20 % so the two do not overlap, coloured
                               by per-vertex deviation (green = 0, red >= the tolerance)
    world/new/worst            Points3D: the worst vertex of the frame (shifted like the mesh)
    stats/max_deviation        Scalars: the frame's largest deviation in m

``rerun`` is imported inside the function, as in the other exporters.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.io.atomic import atomic_path

if TYPE_CHECKING:
    from pipeline.checks.golden import CheckResult

_NAMESPACE = uuid.UUID("6d75736c-696e-4d75-736c-696e676f6c64")  # fixed: ids must not drift


def write_review(path: Path, res: CheckResult) -> Path:
    """Write the review recording of a checked shot (needs ``res.golden``, ``res.new`` and
    ``res.faces``) to ``path`` atomically; return ``path``."""
    import rerun as rr

    gold, new, faces = res.golden, res.new, res.faces
    assert gold is not None and new is not None and faces is not None
    faces = np.asarray(faces, np.uint32)
    extent = float(np.ptp(gold.positions[..., 0])) if gold.positions.size else 1.0
    shift = np.array([1.2 * extent if extent > 0 else 1.0, 0.0, 0.0])
    dev = np.linalg.norm(new - gold.positions, axis=2)              # (k, N) m
    path = Path(path)
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream("muslin_golden_review",
                                 recording_id=str(uuid.uuid5(_NAMESPACE, res.shot)))
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        rec.save(tmp)
        rec.send_recording_name(f"{res.shot} golden review")
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world/golden", rr.Mesh3D.from_fields(triangle_indices=faces,
                                                      albedo_factor=(170, 170, 170)),
                static=True)
        rec.log("world/new", rr.Mesh3D.from_fields(triangle_indices=faces), static=True)
        for i, frame in enumerate(gold.frames):
            rec.set_time("frame", sequence=frame)
            d = np.where(np.isfinite(dev[i]), dev[i], np.inf)
            s = np.clip(d / gold.tolerance, 0.0, 1.0)[:, None]
            colors = ((1 - s) * [60, 180, 75] + s * [220, 40, 40]).astype(np.uint8)
            rec.log("world/golden", rr.Mesh3D.from_fields(
                vertex_positions=gold.positions[i].astype(np.float32)))
            p_new = np.nan_to_num(new[i]) + shift
            rec.log("world/new", rr.Mesh3D.from_fields(
                vertex_positions=p_new.astype(np.float32), vertex_colors=colors))
            worst = int(np.argmax(d))
            rec.log("world/new/worst", rr.Points3D(p_new[worst:worst + 1],
                                                   colors=(230, 30, 30), radii=0.015))
            rec.log("stats/max_deviation", rr.Scalars(float(np.nanmax(dev[i]))))
        rec.flush()
        rec.disconnect()
    return path


__all__ = ["write_review"]
