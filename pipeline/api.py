"""A small Python API for studio tools: load a shot, run it, read its report.

::

    from pipeline.api import load_shot, run_shot

    shot = load_shot("configs/flag.yaml", ["garments.0.grid.resolution=[61,41]"])
    report = run_shot(shot, "outputs")           # the report.json of the bake, as a dict
    if report["status"] != "ok":
        print(report["message"])

``load_shot`` raises ``pipeline.config.ConfigError`` (file, line, key path and message of
every problem) for a config that is invalid or whose meshes or pins do not fit, before anything
is simulated or written; ``run_shot`` returns the report also for a shot that diverged
(``status: diverged``, with the frame, step and a suggested step) and raises for an exception
in the bake itself (the report then says ``failed``). This is what ``muslin run`` does.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.config import ShotConfig, config_hash, load_config
from pipeline.run import checkpoint, runner
from pipeline.run.checkpoint import Checkpoint
from pipeline.scene import Scene, build_scene


@dataclass(frozen=True)
class Shot:
    """A validated shot: its config, where it came from, and its built scene.

    A scene carries state through a bake (plastic rest angles), so ``run_shot`` bakes from
    this scene once and from a freshly built one on every later call."""

    config: ShotConfig
    source: str
    scene: Scene
    _baked: list = field(default_factory=list, repr=False, compare=False)

    @property
    def name(self) -> str:
        return self.config.shot

    def take_scene(self) -> Scene:
        """The scene for a bake: this one the first time, a new build afterwards."""
        if self._baked:
            return build_scene(self.config, self.source)
        self._baked.append(True)
        return self.scene


def load_shot(path: str | Path, overrides: Sequence[str] = ()) -> Shot:
    """Read, override (``"key.path=value"``, as ``--set``) and validate a shot config, and
    build its scene (meshes read, pins checked). Raises ConfigError."""
    cfg = load_config(path, overrides)
    return Shot(cfg, str(path), build_scene(cfg, str(path)))


def find_checkpoint(shot: Shot, out: str | Path = "outputs") -> Checkpoint | None:
    """The checkpoint an interrupted bake of ``shot`` left under ``<out>/<shot>/``, or None.
    Raises ``pipeline.run.checkpoint.CheckpointError`` for one of another config, or one
    whose saved parts do not match this scene's."""
    ck = checkpoint.load(Path(out) / shot.name, config_hash(shot.config), shot.source)
    if ck is not None:
        checkpoint.check_parts(ck, shot.scene.model.stateful, shot.config.substeps == "auto")
    return ck


def run_shot(shot: Shot | str | Path, out: str | Path = "outputs", *,
             overrides: Sequence[str] = (), progress: bool = False,
             checkpoint_every: int = checkpoint.DEFAULT_EVERY,
             resume: bool | Checkpoint | None = False) -> dict:
    """Bake ``shot`` (a :class:`Shot`, or a config path loaded with ``overrides``) into
    ``<out>/<shot>/`` and return its report (the contents of ``report.json``).

    ``checkpoint_every``: frames between checkpoints (0: none, not even on an interrupt).
    ``resume``: True continues from the shot's checkpoint where there is one
    (:func:`find_checkpoint`), or give the checkpoint itself."""
    if not isinstance(shot, Shot):
        shot = load_shot(shot, overrides)
    elif overrides:
        raise ValueError("overrides apply when loading: pass them to load_shot")
    if resume is True:
        resume = find_checkpoint(shot, out)
    res = runner.run_shot(shot.config, Path(out), source=shot.source, progress=progress,
                          scene=shot.take_scene(), checkpoint_every=checkpoint_every,
                          resume=resume or None)
    return json.loads(Path(res.report).read_text(encoding="utf-8"))


__all__ = ["Shot", "find_checkpoint", "load_shot", "run_shot"]
