"""The mesh files of one scene build, each read once.

``build_scene`` makes one ``MeshFiles`` and reads every mesh garment and mesh collider through
it: a file named by several entries with the same prim and scale is read once, and a file that
does not load becomes the config's ``ConfigError`` at the entry's ``path`` key (file, line).
"""

from __future__ import annotations

from pipeline.config import MeshConfig, PatternConfig, ShotConfig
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
        self._read: dict[tuple, LoadedMesh | MeshError] = {}
        self._patterns: dict[tuple, tuple | MeshError] = {}
        self.notes: list[str] = []   # what reading noticed for the shot's warnings

    def load(self, mesh: MeshConfig, key: KeyPath) -> LoadedMesh:
        """The mesh of config entry ``mesh`` (at key path ``key``, e.g. ``("garments", 1,
        "mesh")``), vertices in m with z up (its units and axes applied).

        Raises
        ------
        ConfigError
            At ``key + ("path",)`` if the file does not load as a cloth mesh (``("prim",)``
            for a USD prim that is missing or not a mesh).
        """
        file = (mesh.path, mesh.prim, mesh.scale, mesh.up_axis)
        if file not in self._read:
            try:
                self._read[file] = load_mesh(*file)
            except MeshError as exc:   # kept: an entry naming the same file gets it too
                self._read[file] = exc
        found = self._read[file]
        if isinstance(found, MeshError):
            raise self._cfg.error(key + (found.key,), str(found), self._source)
        return found

    def load_pattern(self, pattern: PatternConfig, key: KeyPath):
        """(LoadedMesh, stitches) of a sewing-pattern entry (``pipeline.io.patterns``).

        Raises
        ------
        ConfigError
            At ``key + ("path",)`` if the file is not a pattern that can be meshed.
        """
        from pipeline.io.patterns import load_pattern

        file = (pattern.path, pattern.edge_length)
        if file not in self._patterns:
            try:
                self._patterns[file] = load_pattern(*file)
            except MeshError as exc:
                self._patterns[file] = exc
        found = self._patterns[file]
        if isinstance(found, MeshError):
            raise self._cfg.error(key + ("path",), str(found), self._source)
        return found


__all__ = ["MeshFiles"]
