"""Vertex selections and weight maps of a garment, resolved against its mesh.

This is the one place where a config's ``VertexSelector`` (pins; anything else that names
garment vertices) becomes vertex indices, and where vertex-group and weight-map names are
looked up in the garment's mesh. Geometric selectors (corner, edge, indices, box) are the
config's own (``VertexSelector.vertex_indices``); ``group`` is resolved here, since only the
loaded mesh knows its groups. A name the mesh lacks is a problem (key path, message) listing
the names it has, which the scene builder turns into a ``ConfigError`` at the config's line.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from pipeline.config import VertexSelector
from pipeline.config.errors import KeyPath
from pipeline.config.schema import pin_problems
from solvers.mesh import TriMesh


@dataclass(frozen=True)
class GarmentSelectable:
    """What selections of one garment are resolved on.

    Attributes
    ----------
    mesh : the garment's rest mesh (m, z up; a grid's ``grid_shape`` for corners and edges).
    groups : vertex group name -> sorted local vertex indices (k,) int64.
    maps : weight map name -> (n,) float64 per local vertex.
    """

    mesh: TriMesh
    groups: Mapping[str, np.ndarray] = field(default_factory=dict)
    maps: Mapping[str, np.ndarray] = field(default_factory=dict)


def _listing(kind: str, names) -> str:
    names = sorted(names)
    if not names:
        return f"the mesh has no {kind}s"
    return f"the mesh has: {', '.join(names)}"


def _close(name: str, names) -> str:
    """`` (did you mean 'x'?)`` for the nearest of ``names``, or nothing."""
    import difflib

    close = difflib.get_close_matches(name, list(names), n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _is_weights(values) -> bool:
    values = np.asarray(values)
    return bool(values.size) and values.min() >= 0.0 and values.max() <= 1.0


def group_vertices(name: str, garment: GarmentSelectable) -> np.ndarray | None:
    """The vertex group ``name`` (sorted local indices), or, where the mesh has no group of
    that name, the vertices weighted above 0 by a weight map of that name whose values all
    lie in [0, 1]: Blender (5.0) exports each vertex group to USD as such a map, without a
    subset. None if neither exists."""
    if name in garment.groups:
        return np.asarray(garment.groups[name], np.int64)
    values = garment.maps.get(name)
    if values is None or not _is_weights(values):
        return None
    return np.flatnonzero(np.asarray(values) > 0).astype(np.int64)


def partly_weighted(name: str, garment: GarmentSelectable) -> int:
    """How many vertices of the group ``name`` taken from a weight map (``group_vertices``)
    have a weight below 1 (0 for a group of the mesh's own)."""
    if name in garment.groups or name not in garment.maps:
        return 0
    w = np.asarray(garment.maps[name])
    return int(np.count_nonzero((w > 0) & (w < 1)))


def missing_group(name: str, garment: GarmentSelectable) -> str | None:
    """The message for a vertex group the mesh lacks (None if it has it)."""
    if group_vertices(name, garment) is not None:
        return None
    weights = [m for m, v in garment.maps.items() if _is_weights(v)]
    listing = _listing("vertex group", [*garment.groups, *(f"{m} (weights)" for m in weights)])
    hint = _close(name, [*garment.groups, *weights])
    return f"no vertex group '{name}' in the garment's mesh{hint} ({listing})"


def missing_map(name: str, garment: GarmentSelectable) -> str | None:
    """The message for a weight map the mesh lacks (None if it has it)."""
    if name in garment.maps:
        return None
    listing = _listing("weight map", garment.maps)
    return f"no weight map '{name}' in the garment's mesh{_close(name, garment.maps)} ({listing})"


def selection_problems(selection: VertexSelector, garment: GarmentSelectable
                       ) -> list[tuple[KeyPath, str]]:
    """What is wrong with one selection on this garment, as (key path below the selection,
    message): an unknown or empty group, or the geometric problems of ``pin_problems``."""
    if selection.group is not None:
        message = missing_group(selection.group, garment)
        if message is None and not len(group_vertices(selection.group, garment)):
            message = f"vertex group '{selection.group}' is empty"
        return [] if message is None else [(("group",), message)]
    return [(where[1:], message) for where, message in pin_problems([selection], garment.mesh)]


def select_vertices(selection: VertexSelector, garment: GarmentSelectable) -> np.ndarray:
    """The selected local vertex indices, sorted, int64 (k,); call ``selection_problems``
    first (a missing group is a KeyError here)."""
    if selection.group is not None:
        return group_vertices(selection.group, garment)
    return selection.vertex_indices(garment.mesh)


def weight_map(name: str, garment: GarmentSelectable) -> np.ndarray:
    """The weight map ``name`` (n,) float64; call ``missing_map`` first."""
    return np.asarray(garment.maps[name], np.float64)


__all__ = ["GarmentSelectable", "group_vertices", "missing_group", "missing_map",
           "partly_weighted", "select_vertices", "selection_problems", "weight_map"]
