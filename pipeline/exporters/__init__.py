"""Exporters: one protocol (:class:`~pipeline.exporters.base.Exporter`), several backends.

``make_exporter(kind, out_dir)`` imports only the backend it is asked for, and the backends
import their heavy libraries (``pxr``, ``rerun``, ``moderngl``, ``imageio``) only inside their
methods, so importing this package costs no more than numpy. ``EXPORTERS`` (kind -> class) is
built on first access, importing the light backend modules but none of those libraries.

=========  ===========================================  ===================================
kind       files under ``<out>/<shot>/``                 needs
=========  ===========================================  ===================================
npz        ``<shot>.npz``                                numpy
usd        ``<shot>.usdc``                               usd-core
usda       ``<shot>.usda``                               usd-core
pc2        ``<shot>.pc2``, ``<shot>_rest.obj``           numpy
rerun      ``<shot>.rrd``                                rerun-sdk
preview    ``<shot>_preview.png``, ``_preview.mp4``      moderngl (EGL), Pillow, imageio(-ffmpeg)
null       nothing                                       -
=========  ===========================================  ===================================
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from pipeline.exporters.base import Exporter, FrameData
from pipeline.scene.info import ColliderInfo, GarmentTopology, ShotInfo

# kind -> (module, class). Strings, not classes, so that nothing is imported until asked for.
_BACKENDS: dict[str, tuple[str, str]] = {
    "npz": ("pipeline.exporters.npz", "NpzExporter"),
    "usd": ("pipeline.exporters.usd", "UsdExporter"),
    "usda": ("pipeline.exporters.usd", "UsdaExporter"),
    "pc2": ("pipeline.exporters.pc2", "Pc2Exporter"),
    "rerun": ("pipeline.exporters.rrd", "RerunExporter"),
    "preview": ("pipeline.exporters.preview", "PreviewExporter"),
    "null": ("pipeline.exporters.base", "NullExporter"),
}

KINDS: tuple[str, ...] = tuple(_BACKENDS)
"""Valid ``kind`` values, available without importing any backend (for CLI/config checks)."""

# what follows the shot's name in every file an exporter writes (tests/test_exporters.py
# checks each backend's names against it)
_CACHE_SUFFIXES = (".npz", ".pc2", "_rest.obj", ".usdc", ".usda", ".rrd", "_preview.png",
                   "_preview.mp4", "_preview.gif")


def cache_names(shot: str) -> tuple[str, ...]:
    """The file names any exporter can write for ``shot`` in its folder: those a new bake
    of the shot replaces or removes, so that no cache of an earlier bake (another config,
    other outputs, or a bake that diverged) stays beside the new report."""
    return tuple(shot + suffix for suffix in _CACHE_SUFFIXES)


def exporter_class(kind: str) -> type:
    """The class for ``kind``, importing its module now. Raises ``KeyError`` for unknown kinds."""
    if kind not in _BACKENDS:
        raise KeyError(f"unknown exporter {kind!r}; known: {', '.join(KINDS)}")
    module, name = _BACKENDS[kind]
    return getattr(importlib.import_module(module), name)


def make_exporter(kind: str, out_dir: Path, **options: Any) -> Exporter:
    """A new exporter of ``kind`` writing under ``out_dir`` (normally ``<out>/<shot>/``).

    ``options`` are passed to the backend's constructor (e.g. ``grid=`` for ``preview``).
    """
    return exporter_class(kind)(Path(out_dir), **options)


def __getattr__(name: str) -> Any:
    # PEP 562: EXPORTERS is built on first access, so a plain import of the package stays light.
    if name == "EXPORTERS":
        registry: dict[str, type] = {kind: exporter_class(kind) for kind in KINDS}
        globals()["EXPORTERS"] = registry
        return registry
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "EXPORTERS",
    "KINDS",
    "ColliderInfo",
    "Exporter",
    "FrameData",
    "GarmentTopology",
    "ShotInfo",
    "cache_names",
    "exporter_class",
    "make_exporter",
]
