"""A garment's rest shape as the builder gets it: from a grid, a mesh file or a sewing
pattern, with the vertex groups, weight maps, loose edges and stitches that came with it; the
checks of what the config names in it; and the seams' vertex pairs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.config import GarmentConfig
from pipeline.config.errors import KeyPath
from pipeline.io.meshes import LoadedMesh
from pipeline.scene.mesh_files import MeshFiles
from pipeline.scene.selectors import (
    GarmentSelectable,
    group_vertices,
    missing_group,
    missing_map,
    select_vertices,
    selection_problems,
    weight_map,
)
from solvers.mesh import TriMesh, boundary_chain

# garments smaller or larger than this across (m) are most likely in the wrong unit
SIZE_RANGE = (0.01, 10.0)


@dataclass(frozen=True)
class GarmentSource:
    """One garment's rest mesh and what came with it.

    Attributes
    ----------
    kind : ``"grid"``, ``"mesh"`` or ``"pattern"``.
    selectable : the mesh (m, z up), its vertex groups and weight maps.
    loaded : the artist's mesh (faces, UVs, units), None for grids.
    stitches : (name, (k, 2) local vertex pairs) of a pattern's stitches.
    """

    kind: str
    selectable: GarmentSelectable
    loaded: LoadedMesh | None = None
    stitches: tuple[tuple[str, np.ndarray], ...] = field(default_factory=tuple)

    @property
    def mesh(self) -> TriMesh:
        return self.selectable.mesh


def _from_loaded(kind: str, m: LoadedMesh, stitches=()) -> GarmentSource:
    corner_uvs = m.corner_uvs() if m.uvs is None else None
    mesh = TriMesh(m.vertices, m.triangles, m.quads, m.uvs, corner_uvs=corner_uvs)
    return GarmentSource(kind, GarmentSelectable(mesh, m.groups, m.maps), m, tuple(stitches))


def garment_source(g: GarmentConfig, key: KeyPath, meshes: MeshFiles) -> GarmentSource:
    """The rest mesh of garment config ``g`` (at ``key``); a file that does not load is a
    ``ConfigError`` at its path key."""
    if g.grid is not None:
        return GarmentSource("grid", GarmentSelectable(g.grid.rest_mesh()))
    if g.mesh is not None:
        return _from_loaded("mesh", meshes.load(g.mesh, key + ("mesh",)))
    loaded, stitches = meshes.load_pattern(g.pattern, key + ("pattern",))
    return _from_loaded("pattern", loaded, stitches)


def _same_motion(a, b) -> bool:
    """Whether two pin motions (None: fixed) move alike: equal as written, or equal offsets at
    every key frame of either, at seven points between each two (where a linear and a smooth
    curve through the same keys part, apart from half-way) and beyond the ends
    (``translate: [0, 0, 1]`` and ``{keys: [[1, [0, 0, 1]]]}``; ``translate: [0, 0, 0]`` and
    no motion)."""
    if a == b:
        return True
    curves = [None if m is None else m.translate for m in (a, b)]
    keys = np.array(sorted({float(k[0]) for c in curves if c is not None for k in c.keys}))
    between = (keys[:-1, None] + np.diff(keys)[:, None] * np.arange(1, 8) / 8).ravel()
    frames = np.unique(np.concatenate([keys, between, [keys[0] - 1.0, keys[-1] + 1.0]]))

    def offsets(c):
        return np.zeros((len(frames), 3)) if c is None else \
            np.array([np.asarray(c(f), np.float64) for f in frames])

    return bool(np.allclose(offsets(curves[0]), offsets(curves[1]), rtol=0.0, atol=1e-12))


def _pin_conflicts(g: GarmentConfig, sel) -> list[tuple[KeyPath, str]]:
    """Pin entries that pin the same vertex exactly (no weights, or weight 1) with different
    motions: a vertex follows one pin, so one of the two motions would be dropped without a
    word (the first entry's was kept)."""
    hard = []
    for pin in g.pins:
        idx = select_vertices(pin, sel)
        if pin.weights is not None:
            idx = idx[weight_map(pin.weights, sel)[idx] >= 1]
        hard.append(idx)
    out = []
    for j, pin in enumerate(g.pins):
        for i in range(j):
            if _same_motion(g.pins[i].motion, pin.motion):
                continue
            shared = np.intersect1d(hard[i], hard[j])
            if len(shared):
                what = ("it moves and pins.{i} does not" if g.pins[i].motion is None else
                        "pins.{i} moves and it does not" if pin.motion is None else
                        "pins.{i} moves otherwise").format(i=i)
                out.append((("pins", j), f"{len(shared)} of its vertices (vertex "
                            f"{int(shared[0])} first) are pinned by pins.{i} too, and {what}: "
                            "a vertex follows one pin; take them out of one selection or give "
                            "both the same motion"))
                break
    return out


def garment_problems(g: GarmentConfig, src: GarmentSource) -> list[tuple[KeyPath, str]]:
    """Everything ``g`` names that its mesh lacks, as (key path below the garment, message):
    pin selections and weight maps, material maps, seam groups."""
    sel = src.selectable
    out: list[tuple[KeyPath, str]] = []
    for k, pin in enumerate(g.pins):
        out += [(("pins", k) + where, msg) for where, msg in selection_problems(pin, sel)]
        if pin.weights is not None and (msg := missing_map(pin.weights, sel)):
            out.append((("pins", k, "weights"), msg))
    if not out:
        out += _pin_conflicts(g, sel)
    for k, att in enumerate(g.attachments):
        out += [(("attachments", k) + where, msg) for where, msg in selection_problems(att, sel)]
    if g.material.maps is not None:
        for prop, name in g.material.maps.named().items():
            if msg := missing_map(name, sel):
                out.append((("material", "maps", prop), msg))
            elif np.any(~(sel.maps[name] >= 0)):
                out.append((("material", "maps", prop), f"weight map '{name}' has negative "
                            "or NaN values: a stiffness or mass factor must be >= 0"))
    if g.sewing is not None:
        for k, seam in enumerate(g.sewing.seams):
            where = ("sewing", "seams", k)
            if seam.loose_edges:
                if src.loaded is None or not len(src.loaded.loose_edges):
                    out.append((where + ("loose_edges",), "the garment's mesh has no loose "
                                "edges to sew"))
                continue
            missing = [(i, msg) for i, name in enumerate(seam.groups)
                       if (msg := missing_group(name, sel))]
            out += [(where + ("groups", i), msg) for i, msg in missing]
            if not missing:
                a, b = (group_vertices(name, sel) for name in seam.groups)
                if len(a) != len(b):
                    out.append((where + ("groups",), f"seam groups '{seam.groups[0]}' "
                                f"({len(a)} vertices) and '{seam.groups[1]}' ({len(b)}) "
                                "differ in size: each vertex is sewn to one"))
                elif np.intersect1d(a, b).size:
                    out.append((where + ("groups",), "seam groups share vertices"))
                else:
                    try:
                        boundary_chain(src.mesh.triangles, a)
                        boundary_chain(src.mesh.triangles, b)
                    except ValueError as exc:
                        out.append((where + ("groups",), str(exc)))
    return out


def seam_pairs(g: GarmentConfig, src: GarmentSource) -> np.ndarray:
    """The stitched local vertex pairs (k, 2) of garment ``g``: its seams' (checked by
    ``garment_problems``), then its pattern's stitches; a vertex pair named twice is sewn
    once."""
    pairs = [p for _, p in src.stitches]
    for seam in (g.sewing.seams if g.sewing is not None else ()):
        if seam.loose_edges:
            pairs.append(src.loaded.loose_edges)
            continue
        a, b = (boundary_chain(src.mesh.triangles, group_vertices(name, src.selectable))
                for name in seam.groups)
        rest = src.mesh.rest
        # sew along the direction that brings the two chains closest at rest
        forward = np.linalg.norm(rest[a] - rest[b], axis=1).sum()
        backward = np.linalg.norm(rest[a] - rest[b[::-1]], axis=1).sum()
        pairs.append(np.stack([a, b if forward <= backward else b[::-1]], axis=1))
    if not pairs:
        return np.zeros((0, 2), np.int64)
    both = np.sort(np.concatenate(pairs).astype(np.int64), axis=1)
    _, first = np.unique(both, axis=0, return_index=True)
    return np.concatenate(pairs).astype(np.int64)[np.sort(first)]


def scale_hint(size: float, meters_per_unit: float, key: str) -> str:
    """What to set ``key`` (a mesh's ``scale``) to for a mesh ``size`` m across read at
    ``meters_per_unit``: the power of ten that brings it nearest 1 m (a Blender cm export
    whose root also scales by 100 needs 0.0001, not the 0.01 a cm file would)."""
    factor = 10.0 ** -round(math.log10(size))
    return (f"{'a file in cm read as m' if factor < 1 else 'a file in m read as cm or mm'}? "
            f"it is read at {meters_per_unit:g} m per unit; {key}: {meters_per_unit * factor:g} "
            f"makes it {size * factor:.3g} m")


def size_warning(g: GarmentConfig, src: GarmentSource) -> str | None:
    """A warning naming the likely unit mistake when a garment is smaller than 1 cm or
    larger than 10 m across, else None."""
    size = float(np.ptp(src.mesh.rest, axis=0).max())
    lo, hi = SIZE_RANGE
    if lo <= size <= hi:
        return None
    if g.mesh is not None and size > 0:
        mpu = src.loaded.meters_per_unit if src.loaded is not None else 1.0
        hint = scale_hint(size, mpu, "mesh.scale")
    else:
        hint = "check the sizes"
    return f"garment {g.name} is {size:.3g} m across: {hint}"


__all__ = ["GarmentSource", "garment_problems", "garment_source", "scale_hint", "seam_pairs",
           "size_warning"]
