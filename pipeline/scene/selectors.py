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


def missing_group(name: str, garment: GarmentSelectable) -> str | None:
    """The message for a vertex group the mesh lacks (None if it has it)."""
    if name in garment.groups:
        return None
    listing = _listing("vertex group", garment.groups)
    return f"no vertex group '{name}' in the garment's mesh ({listing})"


def missing_map(name: str, garment: GarmentSelectable) -> str | None:
    """The message for a weight map the mesh lacks (None if it has it)."""
    if name in garment.maps:
        return None
    listing = _listing("weight map", garment.maps)
    return f"no weight map '{name}' in the garment's mesh ({listing})"


def selection_problems(selection: VertexSelector, garment: GarmentSelectable
                       ) -> list[tuple[KeyPath, str]]:
    """What is wrong with one selection on this garment, as (key path below the selection,
    message): an unknown or empty group, or the geometric problems of ``pin_problems``."""
    if selection.group is not None:
        message = missing_group(selection.group, garment)
        if message is None and not len(garment.groups[selection.group]):
            message = f"vertex group '{selection.group}' is empty"
        return [] if message is None else [(("group",), message)]
    return [(where[1:], message) for where, message in pin_problems([selection], garment.mesh)]


def select_vertices(selection: VertexSelector, garment: GarmentSelectable) -> np.ndarray:
    """The selected local vertex indices, sorted, int64 (k,); call ``selection_problems``
    first (a missing group is a KeyError here)."""
    if selection.group is not None:
        return np.asarray(garment.groups[selection.group], np.int64)
    return selection.vertex_indices(garment.mesh)


def weight_map(name: str, garment: GarmentSelectable) -> np.ndarray:
    """The weight map ``name`` (n,) float64; call ``missing_map`` first."""
    return np.asarray(garment.maps[name], np.float64)


__all__ = ["GarmentSelectable", "missing_group", "missing_map", "select_vertices",
           "selection_problems", "weight_map"]
