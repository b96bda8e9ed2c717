"""Golden frames: a few frames of a shot's positions, stored to catch unintended changes.

A golden (``tests/golden/<shot>.npz``) holds the positions of a few selected frames (default:
the start, middle and end frame), the frame numbers, the config hash, the versions that
recorded it and the absolute tolerance to check against. Goldens are regenerated only on
purpose, with ``muslin golden record``; ``muslin golden check`` re-simulates in memory (no
outputs written) and compares.

The comparison is per vertex: the Euclidean distance in m between the golden and the new
position must be <= the golden's tolerance (``golden_tolerance``, default 1e-6 m) at every
stored frame. Runs on one machine are bit-identical (see ``tests/test_golden.py``); the
default tolerance absorbs last-bit differences between BLAS builds and CPUs, not physics
changes. A shot whose result depends on solver round-off by more than that (a sheet that
buckles one way or the other) is recorded with a larger tolerance and the reason for it,
which every check prints.

Arrays in a golden file (read with ``np.load``, no pickle)
----------------------------------------------------------
shot : () unicode
frames : (k,) int64
positions : (k, N, 3) float64 [m]
    All garments' vertices concatenated in garment order, as in the npz exporter.
config_hash : () unicode
    ``pipeline.config.config_hash`` of the recorded config.
versions : () unicode
    JSON of ``pipeline.run.runner.versions()`` at record time.
golden_tolerance : () float64 [m]
tolerance_reason : () unicode
    Why the tolerance is larger than the default (empty where it is the default).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.config import ShotConfig, config_hash
from pipeline.exporters.npz import write_member
from pipeline.io.atomic import atomic_path
from pipeline.run.runner import simulate, versions
from pipeline.run.threads import pin_threads
from pipeline.scene.build import build_scene
from solvers.monitor import DivergenceError

# where a project keeps its shots and their goldens, relative to the project folder (the
# current directory by default: never the installed package's location)
CONFIG_SUBDIR = Path("configs")
GOLDEN_SUBDIR = Path("tests") / "golden"
DEFAULT_TOLERANCE = 1e-6   # m


class SimulationFailed(Exception):
    """The shot diverged while recording or checking a golden."""


@dataclass(frozen=True)
class Golden:
    """A shot's golden frames; ``positions[i]`` is frame ``frames[i]``, shape (k, N, 3) in m."""

    shot: str
    frames: tuple[int, ...]
    positions: np.ndarray
    config_hash: str
    versions: dict
    tolerance: float = DEFAULT_TOLERANCE
    tolerance_reason: str = ""


@dataclass(frozen=True)
class FrameMismatch:
    """The worst vertex of one frame that is out of tolerance; ``deviation`` in m."""

    frame: int
    vertex: int
    deviation: float


@dataclass
class CheckResult:
    """Outcome of checking one shot. ``ok`` is False on any mismatch or problem (missing golden,
    divergence, changed vertex count or frame range)."""

    shot: str
    source: str
    golden: Golden | None = None
    new: np.ndarray | None = None        # (k, N, 3) m, the re-simulated golden frames
    faces: np.ndarray | None = None      # (M, 3) triangles of the merged garments
    mismatches: list[FrameMismatch] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    max_deviation: float = 0.0           # m, over all stored frames and vertices
    config_changed: bool = False

    @property
    def ok(self) -> bool:
        return not self.mismatches and not self.problems

    def summary(self) -> str:
        """One line per mismatch or problem (or one ``ok`` line)."""
        if self.ok:
            tol = self.golden.tolerance if self.golden else DEFAULT_TOLERANCE
            note = " (config changed since recording)" if self.config_changed else ""
            why = f" (tolerance: {self.golden.tolerance_reason})" \
                if self.golden.tolerance_reason else ""
            return (f"{self.shot}: ok, {len(self.golden.frames)} frames, max deviation "
                    f"{self.max_deviation:.3g} m <= {tol:.3g} m{why}{note}")
        lines = [f"{self.shot}: {p}" for p in self.problems]
        tol = self.golden.tolerance if self.golden else DEFAULT_TOLERANCE
        lines += [f"{self.shot}: MISMATCH frame {m.frame}: vertex {m.vertex} off by "
                  f"{m.deviation:.6g} m (tolerance {tol:.3g} m)" for m in self.mismatches]
        if self.golden is not None and self.golden.tolerance_reason:
            lines.append(f"{self.shot}: note: tolerance {tol:.3g} m because "
                         f"{self.golden.tolerance_reason}")
        if self.config_changed:
            lines.append(f"{self.shot}: note: the config hash differs from the golden's")
        return "\n".join(lines)


def default_frames(start: int, end: int) -> list[int]:
    """The start, middle and end frame."""
    return sorted({start, start + (end - start) // 2, end})


def capture(scene, frames: list[int]) -> np.ndarray:
    """Simulate the scene in memory; positions of ``frames``, shape (k, N, 3) float64 in m.

    Pins this process's BLAS/MKL pools to one thread first
    (:func:`pipeline.run.threads.pin_threads`): multithreaded PARDISO is not bit-reproducible.
    Raises SimulationFailed if the shot diverges.
    """
    pin_threads()
    wanted = {f: i for i, f in enumerate(frames)}
    out = np.full((len(frames), scene.model.n, 3), np.nan)

    def on_frame(frame, state, stats):
        if frame in wanted:
            out[wanted[frame]] = state.x

    try:
        simulate(scene, on_frame)
    except DivergenceError as exc:
        raise SimulationFailed(f"diverged at frame {exc.frame}: {exc}") from None
    return out


def check_frames(cfg: ShotConfig, frames: list[int]) -> None:
    """ValueError where a frame lies outside the shot's frame range."""
    lo, hi = cfg.frames.start, cfg.frames.end
    bad = [f for f in frames if not lo <= f <= hi]
    if bad:
        raise ValueError(f"frames {bad} are outside the shot's range {lo}..{hi}")


def check_tolerance(tolerance: float, reason: str) -> None:
    """ValueError where a tolerance is not a positive finite length (inf would pass every
    check, nan fail every one), or is above the default without its reason."""
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"the tolerance must be a positive finite length in m, not "
                         f"{tolerance:g}")
    if tolerance > DEFAULT_TOLERANCE and not reason.strip():
        raise ValueError(f"--tolerance {tolerance:g} m is above the default "
                         f"{DEFAULT_TOLERANCE:g} m: say why with --reason (why does this "
                         "shot depend on round-off?)")


def record(cfg: ShotConfig, source: str, frames: list[int] | None = None,
           tolerance: float = DEFAULT_TOLERANCE, reason: str = "") -> Golden:
    """Simulate ``cfg`` and return its golden frames (default :func:`default_frames`).

    A ``tolerance`` above the default needs its ``reason`` (ValueError otherwise)."""
    check_tolerance(tolerance, reason)
    frames = sorted(set(frames)) if frames else default_frames(cfg.frames.start, cfg.frames.end)
    check_frames(cfg, frames)
    scene = build_scene(cfg, source)
    return Golden(cfg.shot, tuple(frames), capture(scene, frames), config_hash(cfg), versions(),
                  float(tolerance), reason.strip())


def golden_path(shot: str, golden_dir: Path) -> Path:
    return Path(golden_dir) / f"{shot}.npz"


def save(golden: Golden, golden_dir: Path) -> Path:
    """Write ``<golden_dir>/<shot>.npz`` atomically, byte-deterministic for equal contents."""
    dest = golden_path(golden.shot, golden_dir)
    with atomic_path(dest) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as zf:
        write_member(zf, "shot", np.array(golden.shot))
        write_member(zf, "frames", np.asarray(golden.frames, np.int64))
        write_member(zf, "positions", np.asarray(golden.positions, "<f8"))
        write_member(zf, "config_hash", np.array(golden.config_hash))
        write_member(zf, "versions", np.array(json.dumps(golden.versions, sort_keys=True)))
        write_member(zf, "golden_tolerance", np.float64(golden.tolerance))
        if golden.tolerance_reason:
            write_member(zf, "tolerance_reason", np.array(golden.tolerance_reason))
    return dest


def load(path: Path) -> Golden:
    """The golden stored at ``path``; ValueError naming the file where it is not one (not
    an npz, keys missing, a tolerance that is not a positive finite length)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            tol = float(z["golden_tolerance"]) if "golden_tolerance" in z else DEFAULT_TOLERANCE
            reason = str(z["tolerance_reason"]) if "tolerance_reason" in z else ""
            gold = Golden(str(z["shot"]), tuple(int(f) for f in z["frames"]),
                          np.array(z["positions"], np.float64), str(z["config_hash"]),
                          json.loads(str(z["versions"])), tol, reason)
    except (OSError, ValueError, KeyError, EOFError) as exc:
        what = f"no {exc.args[0]}" if isinstance(exc, KeyError) else \
            "not a numpy .npz archive" if "pickle" in str(exc) else str(exc)
        raise ValueError(f"{path} is not a Muslin golden ({what}); record it again with "
                         "`muslin golden record`") from None
    if not (np.isfinite(gold.tolerance) and gold.tolerance > 0):
        raise ValueError(f"{path}: its tolerance {gold.tolerance:g} m is not a positive "
                         "finite length; record it again")
    return gold


def compare(golden: Golden, new: np.ndarray) -> tuple[list[FrameMismatch], float]:
    """Per stored frame, the worst vertex if its deviation exceeds the tolerance; and the
    largest deviation overall (m). NaN positions count as infinitely far."""
    dev = np.linalg.norm(new - golden.positions, axis=2)          # (k, N) m
    dev = np.where(np.isfinite(dev), dev, np.inf)
    worst = np.argmax(dev, axis=1)
    mismatches = [FrameMismatch(f, int(v), float(dev[i, v]))
                  for i, (f, v) in enumerate(zip(golden.frames, worst, strict=True))
                  if not dev[i, v] <= golden.tolerance]
    return mismatches, float(dev.max()) if dev.size else 0.0


def check(cfg: ShotConfig, source: str, golden_dir: Path) -> CheckResult:
    """Re-simulate ``cfg`` in memory and compare with its golden."""
    res = CheckResult(cfg.shot, source)
    path = golden_path(cfg.shot, golden_dir)
    if not path.is_file():
        res.problems.append(f"missing golden {path} (record it with `muslin golden record "
                            f"{source} --golden-dir {Path(golden_dir)}`)")
        return res
    try:
        gold = res.golden = load(path)
    except ValueError as exc:
        res.problems.append(str(exc))
        return res
    res.config_changed = gold.config_hash != config_hash(cfg)
    frames = list(gold.frames)
    try:
        check_frames(cfg, frames)
    except ValueError as exc:
        res.problems.append(f"golden {exc}")
        return res
    scene = build_scene(cfg, source)
    if scene.model.n != gold.positions.shape[1]:
        res.problems.append(f"vertex count changed: golden {gold.positions.shape[1]}, "
                            f"now {scene.model.n}")
        return res
    res.faces = np.concatenate([g.mesh.triangles + g.offset for g in scene.garments])
    try:
        res.new = capture(scene, frames)
    except SimulationFailed as exc:
        res.problems.append(str(exc))
        return res
    res.mismatches, res.max_deviation = compare(gold, res.new)
    return res


__all__ = ["CONFIG_SUBDIR", "DEFAULT_TOLERANCE", "GOLDEN_SUBDIR", "CheckResult", "FrameMismatch",
           "Golden", "SimulationFailed", "capture", "check", "compare", "default_frames",
           "golden_path", "load", "record", "save"]
