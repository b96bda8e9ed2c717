"""From a validated shot config to a frozen solver model, building only what the shot needs.

The builder reads the mesh files (once each, ``MeshFiles``) and checks what needs them: that
each loads as cloth and that its garment's pins fit its vertices (``pin_problems``). Those
problems are ``ConfigError``s at the config's file, line and key path, raised before anything
is simulated.

No wind configured: no wind term. A spring set switched off: no such set. Air drag 0: no drag
term. An explicit integrator: no assembler, so no Jacobian is ever built (the integrators
create their assembler only when they are implicit).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from pipeline.config import ConfigError, ContinuumConfig, GarmentConfig, ShotConfig
from pipeline.config.curves import make_translation, make_wind
from pipeline.io.meshes import LoadedMesh, y_up_to_z_up, z_up_to_y_up
from pipeline.scene.garments import (
    GarmentSource,
    garment_problems,
    garment_source,
    seam_pairs,
    size_warning,
)
from pipeline.scene.info import ColliderInfo, GarmentTopology, ShotInfo
from pipeline.scene.mesh_files import MeshFiles
from pipeline.scene.selectors import (
    GarmentSelectable,
    partly_weighted,
    select_vertices,
    weight_map,
)
from solvers.fem import HingeBending
from solvers.forces import AirDrag, ForceTerm, Gravity, SpringSet, Wind
from solvers.integrators import (
    AUTO,
    INTEGRATORS,
    ImplicitIntegrator,
    Integrator,
    choose_integrator,
    make_integrator,
    stability_steps,
)
from solvers.integrators.adaptive import SubstepController
from solvers.integrators.xpbd import tethers_asked
from solvers.mesh import TriMesh, interior_hinges, mesh_springs, seam_hinges, vertex_areas
from solvers.model import ClothModel, PinGroup, Pins
from solvers.monitor import StabilityMonitor
from solvers.tethers import SoftPins, Stitches

SPRING_SETS = ("structural", "shear", "bend")
# the set whose stretch the monitor measures and the strain limiter bounds: shear and bend
# springs lengthen by design when the cloth shears or folds
STRAIN_LIMITED_SET = "structural"


@dataclass(frozen=True)
class GarmentPart:
    """Where a garment's vertices sit in the merged model: ``offset : offset + count``."""

    name: str
    offset: int
    mesh: TriMesh
    pinned: np.ndarray   # local vertex indices (hard pins)
    source: LoadedMesh | None = None   # the artist's mesh (faces, UVs, groups), if any
    # what later selections of this garment's vertices resolve on (pipeline.scene.selectors)
    selectable: GarmentSelectable | None = None


@dataclass(frozen=True)
class Scene:
    """A shot ready to simulate: the frozen model, its garments, and the time grid."""

    config: ShotConfig
    model: ClothModel
    garments: tuple[GarmentPart, ...]
    wind: object | None
    colliders: tuple = ()   # ColliderInfo per rigid collider, for the exporters
    source: str = "<config>"   # the config file, for error messages
    warnings: tuple[str, ...] = ()   # what the report should say about the scene
    up_axis: str = "Z"   # the axes and units the caches are written in (the garments' files)
    meters_per_unit: float = 1.0
    # (collider, vertices, depth in m) of each collider that free cloth starts inside, and
    # the most that pushing those vertices onto the surfaces adds to an element's strain
    # (0 without any)
    starts_inside: tuple[tuple[str, int, float], ...] = ()
    start_push_strain: float = 0.0

    @property
    def term_names(self) -> list[str]:
        return [t.name for t in self.model.terms]

    @property
    def dt(self) -> float:
        """The step in s (with ``substeps: auto`` the frame, which the controller divides)."""
        return self.config.dt

    def time_of(self, frame: int) -> float:
        """Time in s of a frame: the start frame is t = 0."""
        return (frame - self.config.frames.start) / self.config.fps

    def shot_info(self) -> ShotInfo:
        """What the exporters are told: topology (the artist's faces, UVs and groups where
        the garment came from a file), rest shapes and colliders in the cache axes
        (``up_axis``; positions in m, ``meters_per_unit`` the file unit they write)."""
        cfg = self.config
        return ShotInfo(
            shot=cfg.shot, fps=float(cfg.fps), frame_start=cfg.frames.start,
            frame_end=cfg.frames.end,
            garments=tuple(_topology(g, self._to_cache) for g in self.garments),
            up_axis=self.up_axis, meters_per_unit=self.meters_per_unit,
            colliders=tuple(_collider_in(c, self._to_cache) for c in self.colliders)
            if self.up_axis == "Y" else self.colliders, preview=cfg.preview)

    def _to_cache(self, p: np.ndarray) -> np.ndarray:
        """Simulation coordinates (z up) in the cache axes, m."""
        return z_up_to_y_up(p) if self.up_axis == "Y" else p

    def split(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        """Per-garment positions (n_g, 3) in m of merged positions, in the cache axes
        (``up_axis``; views where that is the simulation's z up)."""
        return tuple(self._to_cache(x[g.offset:g.offset + g.mesh.n_vertices])
                     for g in self.garments)

    @cached_property
    def chosen_integrator(self) -> tuple[str, str]:
        """The method ``integrator: {name: auto}`` stands for on this scene, and why (worked
        out once: it estimates the fastest mode)."""
        cfg = self.config
        return choose_integrator(self.model, 1.0 / cfg.fps, cfg.integrator.tolerance_or_default)

    def make_controller(self, integ: Integrator) -> SubstepController | None:
        """The substep controller of a ``substeps: auto`` shot (None for fixed substeps)."""
        cfg = self.config
        if cfg.substeps != "auto":
            return None
        return SubstepController(integ, 1.0 / cfg.fps, cfg.integrator.tolerance_or_default)

    def make_integrator(self) -> Integrator:
        cfg = self.config
        mon = cfg.monitor
        monitor = (StabilityMonitor(self.model, mon.max_strain, mon.max_speed)
                   if mon is not None else None)
        name, options = cfg.integrator.name, cfg.integrator.options()
        if name == AUTO:
            name, _why = self.chosen_integrator
        try:   # the section was validated against the method's own options
            return make_integrator(name, self.model, monitor, **options)
        except (ValueError, TypeError) as exc:
            # an integrator that cannot run this scene (projective with bending plasticity)
            raise ConfigError(self.source, None, "integrator.name",
                              f"{cfg.integrator.name} cannot run this shot: {exc}") from exc


def _topology(g: GarmentPart, to_cache) -> GarmentTopology:
    src = g.source
    rest = to_cache(g.mesh.rest)
    tris = g.mesh.triangles.astype(np.int32)
    if src is None:
        return GarmentTopology(g.name, tris, rest, g.mesh.uvs, g.pinned)
    return GarmentTopology(g.name, tris, rest, g.mesh.uvs, g.pinned,
                           face_counts=src.face_counts, face_indices=src.face_indices,
                           uv_values=src.uv_values, uv_indices=src.uv_indices,
                           groups=dict(src.groups), maps=dict(src.maps),
                           loose_edges=src.loose_edges,
                           transform=_cache_transform(src, to_cache),
                           left_handed=src.left_handed, face_sets=dict(src.face_sets))


def _cache_transform(src: LoadedMesh, to_cache) -> np.ndarray | None:
    """The artist's mesh's local-to-world transform (``LoadedMesh.to_world``: file units and
    axes) in the cache axes with its translation in m: with ``F`` the change from the file's
    frame (in m) to the cache axes, ``F⁻¹ M F`` (row vectors)."""
    if src.to_world is None:
        return None
    scale = np.diag([src.meters_per_unit] * 3 + [1.0])   # file units -> m
    axes = y_up_to_z_up(np.eye(3)) if src.up_axis == "Y" else np.eye(3)
    frame = np.eye(4)
    frame[:3, :3] = axes @ to_cache(np.eye(3))   # rows: the file axes' images in the cache's
    change = scale @ frame
    return np.linalg.inv(change) @ src.to_world @ change


def _collider_in(c: ColliderInfo, to_cache) -> ColliderInfo:
    """A collider's display shape and motion in the cache axes: the frame change C (a
    rotation) maps world = R local + p to C world = (C R Cᵀ)(C local) + C p."""
    C = to_cache(np.eye(3)).T          # columns: images of the unit vectors
    params = {k: (C @ np.asarray(v) if k in ("center", "a", "b", "point", "normal") else
                  C @ np.asarray(v) @ C.T if k == "rotation" else v)
              for k, v in c.params.items()}
    transform = None
    if c.transform is not None:
        def transform(t, f=c.transform):
            R, p = f(t)
            return C @ np.asarray(R) @ C.T, C @ np.asarray(p)
    points = None if c.points is None else (lambda t, f=c.points: to_cache(f(t)))
    distance = None if c.distance is None else (
        lambda x, t, d=c.distance: d(np.asarray(x) @ C, t))   # cache axes back to z up
    return ColliderInfo(c.name, c.kind, to_cache(c.vertices), c.faces, params, transform,
                        points, c.thickness, distance)


def _garment_sources(cfg: ShotConfig, meshes: MeshFiles, source: str) -> list[GarmentSource]:
    """Each garment's rest mesh with its groups and maps, its pins, maps and seams checked
    against them; every problem of every garment in one ``ConfigError``."""
    out, errors = [], []
    for gi, g in enumerate(cfg.garments):
        key = ("garments", gi)
        try:
            src = garment_source(g, key, meshes)
        except ConfigError as exc:
            errors.append(exc)
            continue
        errors += [cfg.error(key + where, message, source)
                   for where, message in garment_problems(g, src)]
        out.append(src)
    if errors:
        raise ConfigError.collect(errors)
    return out


ATTACH_FAR = 0.05   # m: an attachment binding cloth farther than this from its surface warns


def _far_attachments(cfg: ShotConfig, requests, rest: np.ndarray, colliders) -> list[str]:
    """Warnings for attachments that bind cloth far from the collider's surface at the first
    frame (more than ``ATTACH_FAR``, or ten contact layers): the binding holds the offset, so a
    body placed wrongly carries the cloth where it is, e.g. 0.65 m off, without a word."""
    by_name = {c.name: (c, col) for c, col in zip(cfg.colliders, colliders, strict=True)}
    out = []
    for idx, att in requests:
        c, col = by_name[att.collider]
        d = np.abs(col.signed_distance(rest[idx], 0.0))
        far = max(ATTACH_FAR, 10.0 * float(c.thickness or 0.0))
        if len(d) and d.max() > far:
            out.append(f"attachment to {att.collider}: {np.count_nonzero(d > far)} of its "
                       f"{len(idx)} vertices are over {far:g} m from the surface at the first "
                       f"frame (up to {d.max():.3g} m); they are carried at that offset: check "
                       f"where the body and the garment start")
    return out


def _attachments(cfg: ShotConfig, requests, rest: np.ndarray, n: int, meshes: MeshFiles,
                 source: str):
    """Pin groups (hard attachments), spring terms (weighted ones) and the solver colliders,
    for ``requests`` of (merged vertex indices, AttachmentConfig): each vertex bound at the
    first frame (t = 0) to its collider (``solvers.attachments.SurfaceBinding``). The hard
    attachments to one collider are one pin group, fixed where the collider does not move,
    and rigid (their distances kept) unless it deforms."""
    from pipeline.scene.colliders import make_colliders
    from solvers.attachments import AttachmentSpring, SurfaceBinding

    colliders = make_colliders(cfg, meshes, source)
    by_name = {c.name: col for c, col in zip(cfg.colliders, colliders, strict=True)}
    hard: dict[str, list[np.ndarray]] = {}
    terms = []
    for idx, att in requests:
        if att.stiffness is None:
            hard.setdefault(att.collider, []).append(idx)
            continue
        binding = SurfaceBinding(by_name[att.collider], rest[idx], 0.0)
        terms.append(AttachmentSpring(idx, att.stiffness, binding.positions,
                                      binding.velocities, n))
    groups = []
    for name, parts in hard.items():
        idx, collider = np.concatenate(parts), by_name[name]
        if not collider.moving:
            groups.append(PinGroup(idx))
            continue
        binding = SurfaceBinding(collider, rest[idx], 0.0)
        groups.append(PinGroup(idx, lambda t, b=binding, p=rest[idx]: b.positions(t) - p,
                               binding.velocities, rigid=not binding.deforming))
    return groups, terms, colliders


def _vertex_masses(g: GarmentConfig, src: GarmentSource) -> np.ndarray:
    mat, mesh = g.material, src.mesh
    if mat.vertex_mass is not None:
        return np.full(mesh.n_vertices, float(mat.vertex_mass))
    area = vertex_areas(mesh)
    if mat.maps is not None and mat.maps.mass is not None:
        area = area * weight_map(mat.maps.mass, src.selectable)
    density = mat.density if mat.density is not None else mat.mass / float(area.sum())
    return density * area


def _map_factor(g: GarmentConfig, src: GarmentSource, prop: str, elements: np.ndarray
                ) -> np.ndarray | None:
    """The mean over each element's vertices (k, s) of the map scaling ``prop``, or None."""
    maps = g.material.maps
    name = None if maps is None else getattr(maps, prop)
    if name is None:
        return None
    return weight_map(name, src.selectable)[elements].mean(axis=1)


def _pins(g: GarmentConfig, src: GarmentSource, offset: int, cfg: ShotConfig,
          motions: list, warnings: list):
    """(hard PinGroups, soft-pin terms, hard local indices) of one garment (a group taken
    from a partly weighted map is a warning, appended to ``warnings``). A vertex named
    by two pin entries follows the first that pins it exactly, else the first soft one.
    ``motions``: (motion config, Translation) pairs of the shot so far; entries with equal
    motions share one Translation, so that the solver sees the pins move as one (XPBD's
    tethers need that)."""
    hard_groups, soft_terms, hard_all, soft_seen = [], [], [], []
    for p, pin in enumerate(g.pins):
        idx = select_vertices(pin, src.selectable)   # not empty, in range: checked
        partly = partly_weighted(pin.group, src.selectable) if pin.group else 0
        if partly and pin.weights is None:
            warnings.append(
                f"garment {g.name}: pins.{p}: group '{pin.group}' is the mesh's weight map of "
                f"that name (its vertices weighted above 0), and {partly} of its "
                f"{len(idx)} vertices weigh less than 1: all are pinned fully; give "
                f"weights: {pin.group} (and a stiffness) to pin those softly, as painted")
        soft, k = np.zeros(0, np.int64), np.zeros(0)
        if pin.weights is not None:
            w = weight_map(pin.weights, src.selectable)[idx]
            soft_mask = (w > 0) & (w < 1)
            soft, k = idx[soft_mask], w[soft_mask] * pin.stiffness
            idx = idx[w >= 1]
        taken = np.concatenate(hard_all) if hard_all else np.zeros(0, np.int64)
        idx = np.setdiff1d(idx, taken)
        keep = ~np.isin(soft, np.concatenate([taken, idx] + soft_seen))
        soft, k = soft[keep], k[keep]
        tr = None
        if pin.motion is not None:
            tr = next((t for m, t in motions if m == pin.motion), None)
            if tr is None:
                tr = make_translation(pin.motion, cfg.frames.start, cfg.fps)
                motions.append((pin.motion, tr))
        if len(idx):
            hard_all.append(idx)
            hard_groups.append(PinGroup(idx + offset, tr, None if tr is None else tr.velocity))
        if len(soft):
            soft_seen.append(soft)
            soft_terms.append(SoftPins(soft + offset, src.mesh.rest[soft], k,
                                       pin.damping * k / pin.stiffness, tr,
                                       None if tr is None else tr.velocity))
    hard = np.sort(np.concatenate(hard_all)) if hard_all else np.zeros(0, np.int64)
    return hard_groups, soft_terms, hard


def _bend_rigidity(g: GarmentConfig) -> float | None:
    """The material's bending rigidity in N·m (moduli or continuum), None for explicit
    springs."""
    mat = g.material
    if mat.model == "continuum":
        return (mat.continuum or ContinuumConfig()).parameters(mat.moduli)["bend"]
    return None if mat.moduli is None else mat.moduli.bend


def _sewing(g: GarmentConfig, src: GarmentSource, offset: int, n_total: int
            ) -> list[ForceTerm]:
    """The stitches of a garment's seams and the hinges that bend the cloth across them."""
    pairs = seam_pairs(g, src)
    if not len(pairs):
        return []
    sew = g.sewing
    if sew is None:   # a pattern sewn with the defaults
        from pipeline.config import SewingConfig

        sew = SewingConfig()
    terms: list[ForceTerm] = [Stitches(pairs + offset, sew.stiffness, sew.max_force, n_total,
                                       sew.damping)]
    bend = _bend_rigidity(g)
    hinges, wing_area = seam_hinges(src.mesh.triangles, pairs, src.mesh.rest)
    if bend and len(hinges):
        terms.append(HingeBending(hinges, src.mesh.rest, bend, rest_angle=0.0,
                                  rest_area=wing_area, offset=offset))
    return terms


def _spring_constants(g: GarmentConfig, src: GarmentSource, edges: dict[str, np.ndarray],
                      mass: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``_unmapped_spring_constants`` with ``material.maps`` applied: each spring's
    stiffness times the mean of its map over its two vertices (structural by ``stretch``,
    shear by ``shear``, bend by ``bend``); damping keeps its ratio to the stiffness."""
    out = _unmapped_spring_constants(g, src.mesh, edges, mass)
    for name, prop in (("structural", "stretch"), ("shear", "shear"), ("bend", "bend")):
        factor = _map_factor(g, src, prop, edges[name]) if name in out else None
        if factor is not None:
            k, kd = out[name]
            out[name] = (k * factor, kd * factor)
    return out


def _unmapped_spring_constants(g: GarmentConfig, mesh: TriMesh, edges: dict[str, np.ndarray],
                               mass: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(stiffness N/m, damping N·s/m) per spring of each set that is switched on.

    Explicit ``springs`` give the constants directly. ``moduli`` (per unit width) convert as
    for a square lattice with diagonals, whose plane moduli are C11 = k_struct + k_shear and
    C44 = k_shear (per unit width): ``k_shear = shear``, ``k_struct = stretch - shear`` scaled
    by (incident triangle area)/l0² (= 1 on a square grid). Moduli damping is a fraction of
    each spring's critical damping ``2 sqrt(k m)``.

    ``moduli.bend`` makes no springs: a spring skipping one vertex of a flat sheet is
    stretched only to second order by an out-of-plane displacement, so its bending energy
    starts at the fourth power of the fold angle and the flat sheet has no bending stiffness.
    ``_moduli_bending`` gives the rigidity to dihedral-angle hinges instead.
    """
    mat = g.material
    out = {}
    if mat.springs is not None:
        for name in SPRING_SETS:
            s = getattr(mat.springs, name)
            if s is not None and len(edges[name]):
                k = len(edges[name])
                out[name] = (np.full(k, s.stiffness), np.full(k, s.damping))
        return out
    mod = mat.moduli
    n = mesh.n_vertices
    # each triangle's share of the structural edges it borders: A_t/l0² (stretch - shear
    # (l0/w)²), w = 2 A_t / l0 the cell's width across the edge. On a grid of hx x hy cells
    # (both diagonals shear springs of D² shear / (2 hx hy) each) this gives C11 = stretch and
    # C44 = shear: k_x = (stretch - shear hx²/hy²) hy/hx; a square cell's is stretch - shear
    e_all, a_t, l2, share = _edge_shares(mesh, mod, len(edges["shear"]) > 0)
    share = np.maximum(share, 0.05 * mod.stretch) * a_t / l2
    keys, inv = np.unique(e_all[:, 0] * n + e_all[:, 1], return_inverse=True)
    edge_k = np.bincount(inv, share)
    for name in ("structural", "shear"):
        e = edges[name]
        if not len(e):
            continue
        key = np.sort(e, axis=1)
        key = key[:, 0] * n + key[:, 1]
        if name == "structural":
            pos = np.clip(np.searchsorted(keys, key), 0, len(keys) - 1)
            k = edge_k[pos]
        else:
            k = mod.shear * _quad_shear_scale(mesh, key, e)
        m_pair = 0.5 * (mass[e[:, 0]] + mass[e[:, 1]])
        out[name] = (k, mod.damping * 2.0 * np.sqrt(k * m_pair))
    return out


def _in_quads(mesh: TriMesh) -> np.ndarray:
    """(m,) bool: each triangle is half of one of the mesh's quads (either diagonal)."""
    t, q = mesh.triangles, mesh.quads
    if not len(q):
        return np.zeros(len(t), bool)
    n = np.int64(mesh.n_vertices)

    def code(tri):
        tri = np.sort(tri, axis=1).astype(np.int64)
        return (tri[:, 0] * n + tri[:, 1]) * n + tri[:, 2]

    halves = np.concatenate([code(q[:, list(c)]) for c in ((0, 1, 2), (0, 2, 3), (0, 1, 3),
                                                            (1, 2, 3))])
    return np.isin(code(t), halves)


def _edge_shares(mesh: TriMesh, mod, with_shear: bool):
    """(edge of each triangle side (3m, 2), the triangle's area, the side's l0², and the
    modulus the triangle gives it before scaling by A/l0²): ``stretch - shear (l0/w)²`` in a
    quad cell (its diagonals carry the shear), ``stretch - shear`` in a triangle of no quad."""
    x, t = mesh.rest, mesh.triangles
    e_all = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    a_t = np.tile(mesh.triangle_areas(), 3)
    l2 = np.sum((x[e_all[:, 0]] - x[e_all[:, 1]]) ** 2, axis=1)
    quad = np.tile(_in_quads(mesh), 3) & with_shear
    share = mod.stretch - np.where(quad, mod.shear * l2**2 / (4.0 * a_t**2), mod.shear)
    return e_all, a_t, l2, share


TRIANGLE_SHEAR_WARNING = 2.0   # a spring mesh's own shear over the material's, warned above
LOOSE_TRIANGLES = 0.1          # share of the area in triangles of no quad, warned above
SKEW_WARNING = 0.26            # |cos| of a quad's corner angle (15 degrees off square)


def _spring_model_warnings(g: GarmentConfig, mesh: TriMesh,
                           edges: dict[str, np.ndarray]) -> list[str]:
    """What springs from moduli cannot give on this mesh, as warnings naming the continuum
    model: (1) triangles of no quad (a pattern, a triangulated OBJ) have no shear springs, and
    springs along triangle edges shear as any spring network does, isotropically about 3/8
    of what they give in stretch (Cauchy's relation, directions averaged), whatever the
    material's shear; (2) cells so long for their shear that a side's spring would need a
    negative stiffness (floored at 5 % of the stretch: the diagonals alone then overshoot the
    stretch, leather and rubber past about 1.6:1); (3) skewed cells, where the diagonals
    couple shear and stretch (the formulas hold on rectangular cells)."""
    mod = g.material.moduli
    if mod is None or not len(edges["structural"]):
        return []
    out = []
    area = mesh.triangle_areas()
    loose = ~_in_quads(mesh) if len(edges["shear"]) else np.ones(len(area), bool)
    own = 0.375 * max(mod.stretch - mod.shear, 0.05 * mod.stretch)
    if (area[loose].sum() > LOOSE_TRIANGLES * area.sum()
            and own > TRIANGLE_SHEAR_WARNING * mod.shear):
        what = ("a mesh of triangles without quads has" if loose.all() else
                f"{loose.sum()} of its {len(loose)} triangles are in no quad and have")
        out.append(f"garment {g.name}: {what} no shear springs; its edge springs shear at "
                   f"about {own:.3g} N/m, {own / mod.shear:.0f}x the material's shear "
                   f"({mod.shear:g} N/m), so it drapes stiffer than the material: "
                   f"material.model: continuum gives the material's shear (or give the mesh "
                   f"quads)")
    if len(edges["shear"]):
        e_all, _, _, share = _edge_shares(mesh, mod, True)
        low = e_all[share < 0.05 * mod.stretch]
        floored = len(np.unique(low, axis=0)) if len(low) else 0
        if floored:
            out.append(f"garment {g.name}: its cells are too long for springs to give both "
                       f"its stretch ({mod.stretch:g} N/m) and its shear ({mod.shear:g} N/m): "
                       f"{floored} of its {len(edges['structural'])} cell sides would need a "
                       f"negative stiffness and are floored, "
                       f"so it is stiffer in stretch along them than the material: "
                       f"material.model: continuum (or squarer cells)")
        q, x = mesh.quads, mesh.rest
        if len(q):
            a, b = x[q[:, 1]] - x[q[:, 0]], x[q[:, 3]] - x[q[:, 0]]
            cos = np.abs(np.einsum("ij,ij->i", a, b)) / np.maximum(
                np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
            skewed = np.count_nonzero(cos > SKEW_WARNING)
            if skewed > LOOSE_TRIANGLES * len(q):
                out.append(f"garment {g.name}: {skewed} of its {len(q)} quads are skewed more "
                           f"than 15 degrees from square; springs from moduli hold on "
                           f"rectangular cells (skewed diagonals couple shear and stretch): "
                           f"material.model: continuum gives the material's moduli")
    return out


def _quad_shear_scale(mesh: TriMesh, key: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Each shear spring's stiffness over the material's shear modulus: ``D² / (2 A)``, D its
    rest length and A the area of the quad it is a diagonal of (1 on a square cell, where
    the two diagonals carry C44 = shear)."""
    n = mesh.n_vertices
    x = mesh.rest
    q = mesh.quads
    d = x[e[:, 0]] - x[e[:, 1]]
    if not len(q):
        return np.ones(len(e))
    area = 0.5 * np.linalg.norm(np.cross(x[q[:, 2]] - x[q[:, 0]], x[q[:, 3]] - x[q[:, 1]]),
                                axis=1)
    diag = np.sort(np.concatenate([q[:, [0, 2]], q[:, [1, 3]]]), axis=1)
    dkey = diag[:, 0] * n + diag[:, 1]
    order = np.argsort(dkey, kind="stable")
    pos = np.clip(np.searchsorted(dkey[order], key), 0, len(dkey) - 1)
    found = dkey[order][pos] == key
    a = np.tile(area, 2)[order][pos]
    return np.where(found & (a > 0), np.sum(d * d, axis=1) / (2.0 * np.where(a > 0, a, 1.0)),
                    1.0)


def _moduli_bending(g: GarmentConfig, src: GarmentSource, offset: int) -> list[ForceTerm]:
    """Bending of a spring garment whose material gives ``moduli``: discrete-shell hinges on
    its interior edges with the bending rigidity ``moduli.bend`` (N·m), so a flat sheet bent to
    curvature κ stores ``½ bend κ²`` per unit area (``solvers.fem.HingeBending``), scaled per
    hinge by the ``bend`` map's mean over the hinge edge."""
    mesh = src.mesh
    if g.material.moduli is None:
        return []
    hinges = interior_hinges(mesh.triangles)
    if not len(hinges):
        return []
    factor = _map_factor(g, src, "bend", hinges[:, :2])
    bend = g.material.moduli.bend * (1.0 if factor is None else factor)
    return [HingeBending(hinges, mesh.rest, bend, offset=offset)]


def _continuum(g: GarmentConfig, src: GarmentSource, offset: int) -> list[ForceTerm]:
    """The membrane and hinges of a continuum garment, ``material.maps`` scaling the
    membrane per triangle (stretch: warp and weft; shear) and the hinges per hinge edge."""
    from solvers.fem import continuum_terms

    params = (g.material.continuum or ContinuumConfig()).parameters(g.material.moduli)
    tris = src.mesh.triangles
    scales = {"stretch_scale": _map_factor(g, src, "stretch", tris),
              "shear_scale": _map_factor(g, src, "shear", tris),
              "bend_scale": _map_factor(g, src, "bend", interior_hinges(tris)[:, :2])}
    return continuum_terms(src.mesh, **params, offset=offset, **scales)


def _warp_warning(g: GarmentConfig, terms: list[ForceTerm]) -> str | None:
    """A warning where an anisotropic membrane's triangles have no UVs and face the x axis
    (the default warp direction): their warp is along the next world axis instead."""
    params = (g.material.continuum or ContinuumConfig()).parameters(g.material.moduli)
    facing = sum(getattr(t, "warp_fallbacks", 0) for t in terms)
    if not facing or params["warp"] == params["weft"]:
        return None
    return (f"garment {g.name}: {facing} triangles have no UVs and face the x axis, the warp "
            f"direction without UVs; their warp is along y (or z): give the mesh UVs to "
            f"orient the weave")


def _cache_frame(cfg: ShotConfig, sources: list[GarmentSource]) -> tuple[str, float, list[str]]:
    """(up axis, m per unit, warnings) of the caches: those of the garments' mesh files when
    they agree (a cache then applies to the artist's mesh unchanged); metres, z up for grids
    and patterns, or when files disagree (with a warning)."""
    frames = {(s.loaded.up_axis, s.loaded.meters_per_unit) for s in sources
              if s.loaded is not None and s.kind == "mesh"}
    if len(frames) == 1:
        up, mpu = frames.pop()
        return up, mpu, []
    if len(frames) > 1:
        listed = ", ".join(f"{u} up at {m:g} m/unit" for u, m in sorted(frames))
        return "Z", 1.0, [f"the garments' mesh files differ in units or axes ({listed}): "
                          "caches are written in metres, z up"]
    return "Z", 1.0, []


def build_scene(cfg: ShotConfig, source: str = "<config>") -> Scene:
    """The solver model of a shot, with only the force terms it uses.

    Parameters
    ----------
    cfg : ShotConfig
        The validated shot. Errors name its file and line when it came from ``load_config``.
    source : str
        The config file, for errors about a ``cfg`` that does not know its own file.

    Raises
    ------
    ConfigError
        A mesh file that does not load, pins that do not fit their garment's mesh (all such
        problems together), or a collider the solver cannot use.
    """
    meshes = MeshFiles(cfg, source)
    sources = _garment_sources(cfg, meshes, source)
    n_total = sum(s.mesh.n_vertices for s in sources)
    up_axis, mpu, warnings = _cache_frame(cfg, sources)
    parts, rests, tris, quads, uvs, masses, pins = [], [], [], [], [], [], []
    attach: list = []
    motions: list = []
    springs: dict[str, list] = {name: [] for name in SPRING_SETS}
    continuum: list[ForceTerm] = []
    tethers: list[ForceTerm] = []
    offset = 0
    for g, src in zip(cfg.garments, sources, strict=True):
        mesh = src.mesh
        warning = size_warning(g, src)
        if warning:
            warnings.append(warning)
        if src.loaded is not None:
            warnings += [f"garment {g.name}: {note}" for note in src.loaded.notes]
        mass = _vertex_masses(g, src)
        hard, soft, pinned = _pins(g, src, offset, cfg, motions, warnings)
        pins += hard
        tethers += soft
        for a, att in enumerate(g.attachments):
            # pins first: a vertex both pinned and attached follows its pin
            chosen = select_vertices(att, src.selectable)
            idx = np.setdiff1d(chosen, pinned)
            if len(idx) < len(chosen):
                lost = len(chosen) - len(idx)
                warnings.append(
                    f"garment {g.name}: attachments.{a} (to {att.collider}): {lost} of its "
                    f"{len(chosen)} vertices are pinned, or attached by an entry before it, "
                    "and follow that instead"
                    + ("; it attaches nothing" if not len(idx) else ""))
            if not len(idx):
                continue
            if att.stiffness is None:
                pinned = np.union1d(pinned, idx)
            attach.append((idx + offset, att))
        if g.material.model == "continuum":
            own = _continuum(g, src, offset)
            continuum.extend(own)
            warning = _warp_warning(g, own)
            if warning:
                warnings.append(warning)
        else:
            edges = mesh_springs(mesh)
            for name, (k, kd) in _spring_constants(g, src, edges, mass).items():
                springs[name].append((edges[name] + offset, k, kd))
            continuum.extend(_moduli_bending(g, src, offset))
            warnings += _spring_model_warnings(g, mesh, edges)
        tethers += _sewing(g, src, offset, n_total)
        parts.append(GarmentPart(g.name, offset, mesh, pinned, src.loaded, src.selectable))
        rests.append(mesh.rest)
        tris.append(mesh.triangles + offset)
        quads.append(mesh.quads + offset)
        uvs.append(mesh.uvs if mesh.uvs is not None else np.zeros((mesh.n_vertices, 2)))
        masses.append(mass)
        offset += mesh.n_vertices

    rest = np.concatenate(rests)
    merged = TriMesh(rest, np.concatenate(tris), np.concatenate(quads), np.concatenate(uvs))
    mass = np.concatenate(masses)
    n = len(rest)
    terms: list[ForceTerm] = []
    for name in SPRING_SETS:
        if springs[name]:
            e = np.concatenate([s[0] for s in springs[name]])
            k = np.concatenate([s[1] for s in springs[name]])
            kd = np.concatenate([s[2] for s in springs[name]])
            l0 = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
            terms.append(SpringSet(name, e, l0, k, kd, n,
                                   limit_strain=name == STRAIN_LIMITED_SET))
    terms.extend(continuum)
    terms.extend(tethers)
    if np.any(np.asarray(cfg.gravity) != 0):
        terms.append(Gravity(mass, cfg.gravity))
    wind = make_wind(cfg)
    if wind is not None:
        terms.append(Wind(merged.triangles, wind.velocity, cfg.wind.drag, n,
                          velocities=wind.velocities))
    if cfg.air_drag > 0:
        terms.append(AirDrag(vertex_areas(merged), cfg.air_drag))
    colliders = None
    if attach:
        attached, springs_to, colliders = _attachments(cfg, attach, rest, n, meshes, source)
        warnings += _far_attachments(cfg, attach, rest, colliders)
        pins.extend(attached)
        terms.extend(springs_to)
    pin_set = Pins(rest, pins)
    projections, collider_infos = (), ()
    if cfg.colliders or cfg.contact.self_collision is not None:
        from pipeline.scene.colliders import contact_setup

        free = np.ones(n, bool)
        free[pin_set.indices] = False
        name, step = _contact_method(cfg, ClothModel(merged, mass, tuple(terms), pin_set))
        extra, projections, collider_infos = contact_setup(cfg, merged, mass, free, terms,
                                                            source, meshes, colliders,
                                                            integrator=name, step=step)
        terms.extend(extra)
    model = ClothModel(merged, mass, tuple(terms), pin_set, projections)
    warnings += list(dict.fromkeys(meshes.notes))
    inside, push = _starts_inside(model, collider_infos)
    for advice in (_implicit_auto_advice(cfg, model), _tether_advice(cfg, model),
                   *(inside_advice(*entry) for entry in inside)):
        if advice:
            warnings.append(advice)
    return Scene(cfg, model, tuple(parts), wind, collider_infos, str(source),
                 tuple(warnings), up_axis, mpu, inside, push)


def _contact_method(cfg: ShotConfig, cloth: ClothModel) -> tuple[str, float]:
    """(the method, the step) contact is sized for: the config's at ``cfg.dt``; under
    ``substeps: auto`` ``auto`` resolved on the cloth alone (contact adds nothing at rest)
    and, for an explicit method, the step at its stability limit, which the controller
    never exceeds (sized for the whole frame, leapfrog's penalty was 5,000x too soft and
    the cloth lay on the bare surface, its contact layer lost)."""
    name = cfg.integrator.name
    if cfg.substeps != "auto":
        return name, cfg.dt
    frame = 1.0 / cfg.fps
    if name == AUTO:
        name, _ = choose_integrator(cloth, frame, cfg.integrator.tolerance_or_default)
    cls = INTEGRATORS[name]
    if cls.implicit or cls.stability_extent is None:
        return name, frame
    return name, frame / max(1.0, np.ceil(stability_steps(cloth, frame, name)))


def _implicit_auto_advice(cfg: ShotConfig, model: ClothModel) -> str | None:
    """A warning for ``substeps: auto`` with an implicit method named where ``auto`` would
    pick leapfrog: keeping a tolerance by halving implicit steps takes hundreds to thousands
    of linear solves a frame on cloth that swings (measured: 72-1,424 a frame for 1 cm on the
    33-square hanging sheet, about 20 s a frame, where leapfrog needs about 280 steps, 13 ms),
    so the user should hear it before the bake, not after."""
    if cfg.substeps != "auto" or cfg.integrator.name == AUTO:
        return None
    if not issubclass(INTEGRATORS[cfg.integrator.name], ImplicitIntegrator):
        return None
    tolerance = cfg.integrator.tolerance_or_default
    best, why = choose_integrator(model, 1.0 / cfg.fps, tolerance)
    if best != "leapfrog":     # stiff cloth: the implicit steps are the cheaper
        return None
    return (f"substeps: auto with {cfg.integrator.name}: keeping {tolerance:g} m by halving "
            f"implicit steps can take hundreds to thousands of linear solves a frame on this "
            f"cloth; integrator.name: auto would choose {why}")


def _starts_inside(model: ClothModel, infos) -> tuple[tuple[tuple[str, int, float], ...],
                                                     float]:
    """``(collider, vertices, depth in m)`` of each collider that free cloth vertices start
    inside (signed distance below 0 at t = 0), and the strain that pushing those vertices
    out onto the surfaces adds to the start's (``x - φ ∇φ``, the gradient by central
    differences; the largest increase of an element's strain): what the first step does
    to them at any step, apart from what the start already has (pins placed away)."""
    out = []
    x0 = model.initial_state().x
    free = np.flatnonzero(model.free)
    pushed = x0.copy()
    for info in infos:
        if info.distance is None or not len(free):
            continue
        x = pushed[free]          # after the pushes out of the colliders before this one
        phi = np.asarray(info.distance(x, 0.0))
        inside = phi < 0.0
        if not inside.any():
            continue
        out.append((info.name, int(inside.sum()), float(-phi.min())))
        y, eps = x[inside], 1e-6
        grad = np.stack([(np.asarray(info.distance(y + eps * e, 0.0))
                          - np.asarray(info.distance(y - eps * e, 0.0))) / (2 * eps)
                         for e in np.eye(3)], axis=1)
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        grad = np.divide(grad, norm, out=np.zeros_like(grad), where=norm > 0)
        pushed[free[inside]] = y - phi[inside, None] * grad
    if not out:
        return (), 0.0
    added = max((np.max(t.strain(pushed) - t.strain(x0), initial=0.0)
                 for t in model.strain_terms), default=0.0)
    return tuple(out), float(added)


def inside_advice(collider: str, vertices: int, depth: float) -> str:
    """The warning for cloth that starts inside a collider: the first step puts those
    vertices back on its surface at once, whatever the step, and the springs around them
    stretch towards the push's own strain as the step shrinks (measured: a scarf started up
    to 72 mm into a head, strain 3.5-4.7 after the first step at 1/96 s to 1/3840 s, a
    divergence at every substep count under xpbd), so the user should hear it before the
    bake; a divergence in that first step says it again instead of suggesting a shorter step
    (``pipeline.run.runner.simulate``)."""
    return (f"{vertices} cloth vertices start inside collider '{collider}' (up to "
            f"{1000 * depth:.3g} mm deep): the first step puts them back on its surface at "
            f"once, and the shorter the step, the more the cloth around them stretches (up "
            f"to the push's own strain); place the garment outside it")


def _tether_advice(cfg: ShotConfig, model: ClothModel) -> str | None:
    """A warning where xpbd would build tethers but the pins may move apart (pin entries with
    different motions, a moving and a fixed one, or pins bound to a deforming body): without
    them a pass or two a step can leave the cloth overstretched near the pins."""
    if cfg.integrator.name != "xpbd" or model.pins.rigid:
        return None
    if not tethers_asked(cfg.integrator.options()):
        return None
    return ("xpbd: no tethers in this shot: its pins may move apart (pin entries with "
            "different motions, a moving and a fixed one, or pins bound to a deforming body), "
            "and tethers would fight them; at few passes a step the cloth can overstretch "
            "near the pins (raise integrator.iterations or the substeps)")


__all__ = ["Scene", "GarmentPart", "build_scene"]
