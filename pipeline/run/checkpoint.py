"""Checkpoints: what a shot needs to continue after an interrupt exactly as if it had never
stopped.

Under ``<out>/<shot>/checkpoint/``:

``state.npz``
    The complete state at the last finished frame: ``frame``, ``t`` (s), positions ``x`` and
    velocities ``v`` (n, 3), the integrator's state (``integrator/<key>``, from
    ``Integrator.get_state``), each force term's and projection's (``term<k>/<key>``, from
    their ``get_state``, k the index in ``ClothModel.stateful``), ``config_hash`` and ``chunks``,
    the frame files below that hold frames ``start..frame``, in order.
``frames-<first>-<last>-<token>.npz``
    Frames ``first..last`` as the exporters and the report received them: ``frame`` (k,),
    ``t`` (k,) s, ``x`` (k, n, 3) m, and the per-frame report statistics (``stat/<key>``,
    their names in order in ``stat_keys``). On resume they are replayed into fresh exporters,
    so the caches are those of an uninterrupted bake. ``token`` is per process, so a bake
    never overwrites a file that a checkpoint of another one lists.

Each checkpoint writes the frames finished since the previous one and then ``state.npz``,
every file atomically (``pipeline.io.atomic``), so the folder always holds a complete
checkpoint: the previous one until the new ``state.npz`` replaces it. Frame files that no
``state.npz`` lists are removed after each write. Only numpy arrays and scalars are stored
(no pickle); solver objects are rebuilt from the config.
"""

from __future__ import annotations

import secrets
import shutil
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pipeline.io.atomic import atomic_path
from pipeline.run.interrupt import CHECKPOINT_EVERY, deferred
from solvers.forces import check_state_keys

DIRNAME = "checkpoint"
STATE = "state.npz"
# 2: the model's projections (contact) keep state too, so term<k> counts them (8850467)
# 3: the substep controller's state (``controller/...``; a format-2 checkpoint has none, and
#    resumes only a shot without ``substeps: auto``)
FORMAT = 3
READS = (2, 3)
DEFAULT_EVERY = CHECKPOINT_EVERY


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed (written for another config, or unreadable)."""


@dataclass(frozen=True)
class FrameRecord:
    """One finished frame: ``frame``, time ``t`` (s), positions ``x`` (n, 3) m and the
    per-frame report statistics ``stats`` (name -> int or float)."""

    frame: int
    t: float
    x: np.ndarray
    stats: dict


@dataclass(frozen=True)
class FrameState:
    """Everything a bake carries out of a finished frame: ``frame``, time ``t`` (s),
    positions ``x`` and velocities ``v`` (n, 3), the integrator's ``get_state``, each force
    term's, and the substep controller's (empty without one)."""

    frame: int
    t: float
    x: np.ndarray
    v: np.ndarray
    integrator: dict
    terms: tuple[dict, ...]
    controller: dict


@dataclass(frozen=True)
class Checkpoint(FrameState):
    """A checkpoint read back: its state at ``frame``, where it lives, the config hash it
    was written for and its frame files (see the module docstring)."""

    folder: Path
    config_hash: str
    chunks: tuple[str, ...]

    def frames(self) -> Iterator[FrameRecord]:
        """The checkpoint's frames, first to ``frame``, read one frame file at a time."""
        for name in self.chunks:
            with np.load(self.folder / name, allow_pickle=False) as z:
                keys = [str(k) for k in z["stat_keys"]]
                cols = {k: z[f"stat/{k}"] for k in keys}
                for i, (frame, t) in enumerate(zip(z["frame"], z["t"], strict=True)):
                    yield FrameRecord(int(frame), float(t), z["x"][i],
                                      {k: _value(cols[k][i]) for k in keys})


def _value(entry):
    """A stat read back: a Python scalar, NaN (written for a missing value) as None."""
    value = entry.item()
    return None if isinstance(value, float) and value != value else value


def folder(shot_dir: Path) -> Path:
    return Path(shot_dir) / DIRNAME


def _group(z, prefix: str) -> dict:
    """Entries ``prefix/<key>`` of an open npz: arrays, 0-d ones as Python scalars."""
    out = {}
    for name in z.files:
        if name.startswith(prefix + "/"):
            a = z[name]
            out[name[len(prefix) + 1:]] = a.item() if a.ndim == 0 else a
    return out


def load(shot_dir: Path, config_hash: str, config: str = "the config") -> Checkpoint | None:
    """The checkpoint of a shot's output folder, or None if it has none.

    Raises CheckpointError naming the file and both hashes when it was written for another
    config (``config_hash`` is the current one's, ``config`` names it in the message), or
    when it cannot be read.
    """
    path = folder(shot_dir) / STATE
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            saved_hash = str(z["config_hash"])
            if int(z["format"]) not in READS:
                raise CheckpointError(f"{path}: checkpoint format {int(z['format'])}, this "
                                      f"muslin reads formats {', '.join(map(str, READS))}")
            if saved_hash != config_hash:
                raise CheckpointError(
                    f"{path} was written for config hash {saved_hash}, but {config} has hash "
                    f"{config_hash}: the config changed since; remove {path.parent} to bake "
                    "from the start")
            n_terms = int(z["n_terms"])
            ck = Checkpoint(int(z["frame"]), float(z["t"]), z["x"], z["v"],
                            _group(z, "integrator"),
                            tuple(_group(z, f"term{k}") for k in range(n_terms)),
                            _group(z, "controller"), path.parent, saved_hash,
                            tuple(str(c) for c in z["chunks"]))
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        if isinstance(exc, CheckpointError):
            raise
        raise CheckpointError(f"{path}: unreadable checkpoint ({type(exc).__name__}: {exc})")\
            from exc
    missing = [c for c in ck.chunks if not (ck.folder / c).is_file()]
    if missing:
        raise CheckpointError(f"{path}: frame files missing: {', '.join(missing)}")
    for name in ck.chunks:   # a damaged frame file is found now, not after hours of baking
        chunk = ck.folder / name
        try:
            with np.load(chunk, allow_pickle=False) as z:
                absent = {"frame", "t", "x", "stat_keys"} - set(z.files)
                n = 0 if "frame" in absent else len(z["frame"])
        except (OSError, ValueError, TypeError, AttributeError, EOFError,
                zipfile.BadZipFile) as exc:   # not an npz of arrays (an .npy, a 0-d frame)
            raise CheckpointError(f"{chunk}: unreadable checkpoint frame file "
                                  f"({type(exc).__name__}: {exc}); remove {ck.folder} to bake "
                                  f"from the start") from exc
        if absent or n == 0:
            raise CheckpointError(f"{chunk}: not a checkpoint frame file (no "
                                  f"{', '.join(sorted(absent)) or 'frames'}); remove "
                                  f"{ck.folder} to bake from the start")
    return ck


def check_parts(ck: Checkpoint, stateful: Sequence, auto: bool = False) -> None:
    """CheckpointError unless ``ck`` holds one state for each of the model's parts that keep
    state (``ClothModel.stateful``), each with the keys that part saves, and the substep
    controller's state where the shot has one (``auto``: ``substeps: auto``), none where it
    has not."""
    from solvers.integrators.adaptive import SubstepController

    if auto and not ck.controller:
        raise CheckpointError(f"{ck.folder / STATE}: no substep controller state (written by "
                              "an older muslin, or for fixed substeps), so a resumed "
                              "substeps: auto bake would not take the uninterrupted one's "
                              f"steps; remove {ck.folder} to bake from the start")
    if auto and set(ck.controller) != set(SubstepController.STATE_KEYS):
        raise CheckpointError(f"{ck.folder / STATE}: controller state keys "
                              f"{sorted(ck.controller)}, expected "
                              f"{sorted(SubstepController.STATE_KEYS)}; remove {ck.folder} "
                              "to bake from the start")
    if not auto and ck.controller:
        raise CheckpointError(f"{ck.folder / STATE}: written for substeps: auto, this shot "
                              f"has fixed substeps; remove {ck.folder} to bake from the start")
    if len(ck.terms) != len(stateful):
        raise CheckpointError(f"{ck.folder / STATE}: {len(ck.terms)} saved solver parts, this "
                              f"scene has {len(stateful)}; remove {ck.folder} to bake from "
                              "the start")
    for k, (part, saved) in enumerate(zip(stateful, ck.terms, strict=True)):
        try:
            check_state_keys(part, saved)
        except ValueError as exc:
            raise CheckpointError(f"{ck.folder / STATE}: term{k}: {exc}; remove {ck.folder} "
                                  "to bake from the start") from None


def remove(shot_dir: Path) -> None:
    """Delete the shot's checkpoint folder, if any."""
    shutil.rmtree(folder(shot_dir), ignore_errors=True)


@dataclass(frozen=True)
class _Snapshot(FrameState):
    """The last finished frame's state and how many of the pending records it covers."""

    n_pending: int


class Recorder:
    """Keeps the last finished frame in memory (``frame_done`` after each frame, the start
    frame included) and writes checkpoints of it: every ``every`` frames (0: never) and
    whenever ``write`` is called (on an interrupt).

    Parameters
    ----------
    shot_dir : the shot's output folder.
    config_hash : the config's hash, stored for the resume check.
    integ : the integrator (``get_state`` is taken after every frame).
    terms : the model's parts that keep state (``ClothModel.stateful``; their
        ``get_state`` likewise).
    every : frames between periodic checkpoints, 0 for none.
    resumed : the checkpoint this run continues, whose frame files stay listed.
    controller : the substep controller of a ``substeps: auto`` shot (``get_state``
        likewise), or None.
    """

    def __init__(self, shot_dir: Path, config_hash: str, integ, terms: Sequence, every: int,
                 resumed: Checkpoint | None = None, controller=None):
        self.folder = folder(shot_dir)
        self.config_hash = config_hash
        self.integ = integ
        self.terms = tuple(terms)
        self.controller = controller
        self.every = int(every)
        self._token = secrets.token_hex(4)
        self._chunks: list[str] = list(resumed.chunks) if resumed is not None else []
        self._pending: list[FrameRecord] = []
        self._last: _Snapshot | None = None
        self.n_written = 0

    def frame_done(self, frame: int, state, stats: dict) -> None:
        """Record a finished frame (after the exporters took it); a periodic checkpoint is
        written when ``every`` frames are pending."""
        x = state.x.copy()
        self._pending.append(FrameRecord(int(frame), float(state.t), x, dict(stats)))
        # one assignment: an interrupt sees either the previous frame or this one, complete
        self._last = _Snapshot(int(frame), float(state.t), x, state.v.copy(),
                               self.integ.get_state(state),
                               tuple(t.get_state() for t in self.terms),
                               {} if self.controller is None else self.controller.get_state(),
                               len(self._pending))
        if self.every and len(self._pending) >= self.every:
            self.write()

    @property
    def frame(self) -> int | None:
        """The last finished frame, or None before the first."""
        return None if self._last is None else self._last.frame

    def write(self) -> Path | None:
        """Write a checkpoint of the last finished frame (nothing before the first frame);
        returns ``state.npz``'s path. Signals wait until it is written."""
        snap = self._last
        if snap is None:
            return None
        with deferred():
            self.folder.mkdir(parents=True, exist_ok=True)
            records = self._pending[:snap.n_pending]
            chunks = list(self._chunks)
            if records:
                name = f"frames-{records[0].frame}-{records[-1].frame}-{self._token}.npz"
                self._write_frames(self.folder / name, records)
                chunks.append(name)
            path = self.folder / STATE
            arrays = {"format": np.int64(FORMAT), "config_hash": np.array(self.config_hash),
                      "frame": np.int64(snap.frame), "t": np.float64(snap.t), "x": snap.x,
                      "v": snap.v, "chunks": np.array(chunks, dtype=str),
                      "n_terms": np.int64(len(snap.terms))}
            arrays.update({f"integrator/{k}": np.asarray(v) for k, v in snap.integrator.items()})
            for k, saved in enumerate(snap.terms):
                arrays.update({f"term{k}/{key}": np.asarray(v) for key, v in saved.items()})
            arrays.update({f"controller/{k}": np.asarray(v)
                           for k, v in snap.controller.items()})
            with atomic_path(path) as tmp:
                np.savez(tmp, **arrays)
            self._chunks = chunks
            del self._pending[:len(records)]
            self._last = replace(snap, n_pending=snap.n_pending - len(records))
            for stale in self.folder.glob("frames-*.npz"):
                if stale.name not in chunks:
                    stale.unlink(missing_ok=True)
            self.n_written += 1
        return path

    @staticmethod
    def _write_frames(path: Path, records: Sequence[FrameRecord]) -> None:
        keys = list(records[0].stats)
        arrays = {"frame": np.array([r.frame for r in records], np.int64),
                  "t": np.array([r.t for r in records], np.float64),
                  "x": np.stack([r.x for r in records]),
                  "stat_keys": np.array(keys, dtype=str)}
        for k in keys:
            # a missing value (None, such as a frame without an error estimate) as NaN
            arrays[f"stat/{k}"] = np.array([np.nan if r.stats[k] is None else r.stats[k]
                                            for r in records])
        with atomic_path(path) as tmp:
            np.savez(tmp, **arrays)


__all__ = ["DEFAULT_EVERY", "DIRNAME", "Checkpoint", "CheckpointError", "FrameRecord",
           "FrameState", "Recorder", "folder", "load", "remove"]
