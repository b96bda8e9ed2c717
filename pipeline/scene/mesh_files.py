"""The mesh files of one scene build, each read once.

``build_scene`` makes one ``MeshFiles`` and reads every mesh garment and mesh collider through
it: a file named by several entries with the same prim and scale is read once, and a file that
does not load becomes the config's ``ConfigError`` at the entry's ``path`` key (file, line).
"""

from __future__ import annotations

from pathlib import Path

from pipeline.config import MeshConfig, ShotConfig
from pipeline.config.errors import KeyPath
from pipeline.io.meshes import LoadedMesh, MeshError, load_mesh


class MeshFiles:
    """Reads the mesh files of ``cfg`` for one build.

    Parameters
    ----------
    cfg : ShotConfig
        The shot; its ``error`` locates a file that does not load.
    source : str
        The config file named in errors when ``cfg`` does not know its own (see
        ``ShotConfig.error``).
    """

    def __init__(self, cfg: ShotConfig, source: str = "<config>") -> None:
        self._cfg = cfg
        self._source = source
        self._read: dict[tuple[Path, str | None, float], LoadedMesh | MeshError] = {}

    def load(self, mesh: MeshConfig, key: KeyPath) -> LoadedMesh:
        """The mesh of config entry ``mesh`` (at key path ``key``, e.g. ``("garments", 1,
        "mesh")``), vertices in m (its ``scale`` applied).

        Raises
        ------
        ConfigError
            At ``key + ("path",)`` if the file does not load as a cloth mesh.
        """
        file = (mesh.path, mesh.prim, mesh.scale)
        if file not in self._read:
            try:
                self._read[file] = load_mesh(*file)
            except MeshError as exc:   # kept: an entry naming the same file gets it too
                self._read[file] = exc
        found = self._read[file]
        if isinstance(found, MeshError):
            raise self._cfg.error(key + ("path",), str(found), self._source)
        return found


__all__ = ["MeshFiles"]
