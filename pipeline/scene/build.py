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

import numpy as np

from pipeline.config import ConfigError, ContinuumConfig, GarmentConfig, ShotConfig
from pipeline.config.curves import make_translation, make_wind
from pipeline.config.errors import KeyPath
from pipeline.config.schema import pin_problems
from pipeline.scene.info import GarmentTopology, ShotInfo
from pipeline.scene.mesh_files import MeshFiles
from solvers.fem import HingeBending
from solvers.forces import AirDrag, ForceTerm, Gravity, SpringSet, Wind
from solvers.integrators import Integrator, make_integrator
from solvers.mesh import TriMesh, interior_hinges, mesh_springs, vertex_areas
from solvers.model import ClothModel, PinGroup, Pins
from solvers.monitor import StabilityMonitor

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
    pinned: np.ndarray   # local vertex indices


@dataclass(frozen=True)
class Scene:
    """A shot ready to simulate: the frozen model, its garments, and the time grid."""

    config: ShotConfig
    model: ClothModel
    garments: tuple[GarmentPart, ...]
    wind: object | None
    colliders: tuple = ()   # ColliderInfo per rigid collider, for the exporters
    source: str = "<config>"   # the config file, for error messages

    @property
    def term_names(self) -> list[str]:
        return [t.name for t in self.model.terms]

    @property
    def dt(self) -> float:
        return 1.0 / (self.config.fps * self.config.substeps)

    def time_of(self, frame: int) -> float:
        """Time in s of a frame: the start frame is t = 0."""
        return (frame - self.config.frames.start) / self.config.fps

    def shot_info(self) -> ShotInfo:
        cfg = self.config
        return ShotInfo(
            shot=cfg.shot, fps=float(cfg.fps), frame_start=cfg.frames.start,
            frame_end=cfg.frames.end,
            garments=tuple(GarmentTopology(g.name, g.mesh.triangles.astype(np.int32),
                                           g.mesh.rest, g.mesh.uvs, g.pinned)
                           for g in self.garments),
            colliders=self.colliders, preview=cfg.preview)

    def split(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        """Per-garment views (n_g, 3) of merged positions."""
        return tuple(x[g.offset:g.offset + g.mesh.n_vertices] for g in self.garments)

    def make_integrator(self) -> Integrator:
        cfg = self.config
        mon = cfg.monitor
        monitor = (StabilityMonitor(self.model, mon.max_strain, mon.max_speed)
                   if mon is not None else None)
        try:   # the section was validated against the method's own options
            return make_integrator(cfg.integrator.name, self.model, monitor,
                                   **cfg.integrator.options())
        except (ValueError, TypeError) as exc:
            # an integrator that cannot run this scene (projective with bending plasticity)
            raise ConfigError(self.source, None, "integrator.name",
                              f"{cfg.integrator.name} cannot run this shot: {exc}") from exc


def _garment_mesh(g: GarmentConfig, key: KeyPath, meshes: MeshFiles) -> TriMesh:
    if g.grid is not None:
        return g.grid.rest_mesh()
    m = meshes.load(g.mesh, key + ("mesh",))
    return TriMesh(m.vertices, m.triangles, m.quads, m.uvs)


def _garment_meshes(cfg: ShotConfig, meshes: MeshFiles, source: str) -> list[TriMesh]:
    """Each garment's rest mesh, its pins checked against it; every problem of every garment
    in one ``ConfigError``."""
    out, errors = [], []
    for gi, g in enumerate(cfg.garments):
        key = ("garments", gi)
        try:
            mesh = _garment_mesh(g, key, meshes)
        except ConfigError as exc:
            errors.append(exc)
            continue
        errors += [cfg.error(key + ("pins",) + where, message, source)
                   for where, message in pin_problems(g.pins, mesh)]
        out.append(mesh)
    if errors:
        raise ConfigError.collect(errors)
    return out


def _vertex_masses(g: GarmentConfig, mesh: TriMesh) -> np.ndarray:
    mat = g.material
    if mat.vertex_mass is not None:
        return np.full(mesh.n_vertices, float(mat.vertex_mass))
    area = vertex_areas(mesh)
    density = mat.density if mat.density is not None else mat.mass / float(area.sum())
    return density * area


def _spring_constants(g: GarmentConfig, mesh: TriMesh, edges: dict[str, np.ndarray],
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
    tri_area = mesh.triangle_areas()
    t = mesh.triangles
    # area of the triangles incident to each structural edge
    e_all = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    n = mesh.n_vertices
    keys, inv = np.unique(e_all[:, 0] * n + e_all[:, 1], return_inverse=True)
    inc_area = np.bincount(inv, np.tile(tri_area, 3))
    for name in ("structural", "shear"):
        e = edges[name]
        if not len(e):
            continue
        l0 = np.linalg.norm(mesh.rest[e[:, 0]] - mesh.rest[e[:, 1]], axis=1)
        if name == "structural":
            key = np.sort(e, axis=1)
            pos = np.searchsorted(keys, key[:, 0] * n + key[:, 1])
            scale = inc_area[np.clip(pos, 0, len(keys) - 1)] / l0**2
            k = max(mod.stretch - mod.shear, 0.05 * mod.stretch) * scale
        else:
            k = np.full(len(e), mod.shear)
        m_pair = 0.5 * (mass[e[:, 0]] + mass[e[:, 1]])
        out[name] = (k, mod.damping * 2.0 * np.sqrt(k * m_pair))
    return out


def _moduli_bending(g: GarmentConfig, mesh: TriMesh, offset: int) -> list[ForceTerm]:
    """Bending of a spring garment whose material gives ``moduli``: discrete-shell hinges on
    its interior edges with the bending rigidity ``moduli.bend`` (N·m), so a flat sheet bent to
    curvature κ stores ``½ bend κ²`` per unit area (``solvers.fem.HingeBending``)."""
    if g.material.moduli is None:
        return []
    hinges = interior_hinges(mesh.triangles)
    if not len(hinges):
        return []
    return [HingeBending(hinges, mesh.rest, g.material.moduli.bend, offset=offset)]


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
    garment_meshes = _garment_meshes(cfg, meshes, source)
    parts, rests, tris, quads, uvs, masses, pins = [], [], [], [], [], [], []
    springs: dict[str, list] = {name: [] for name in SPRING_SETS}
    continuum: list[ForceTerm] = []
    offset = 0
    for g, mesh in zip(cfg.garments, garment_meshes, strict=True):
        mass = _vertex_masses(g, mesh)
        pinned = []
        for pin in g.pins:
            idx = pin.vertex_indices(mesh)   # not empty, in range: checked by pin_problems
            # a vertex named by two pin entries (an edge and its corner) follows the first
            idx = np.setdiff1d(idx, np.concatenate(pinned) if pinned else [])
            pinned.append(idx)
            if pin.motion is not None:
                tr = make_translation(pin.motion, cfg.frames.start, cfg.fps)
                pins.append(PinGroup(idx + offset, tr, tr.velocity))
            else:
                pins.append(PinGroup(idx + offset))
        if g.material.model == "continuum":
            from solvers.fem import continuum_terms

            params = (g.material.continuum or ContinuumConfig()).parameters(g.material.moduli)
            continuum.extend(continuum_terms(mesh, **params, offset=offset))
        else:
            edges = mesh_springs(mesh)
            for name, (k, kd) in _spring_constants(g, mesh, edges, mass).items():
                springs[name].append((edges[name] + offset, k, kd))
            continuum.extend(_moduli_bending(g, mesh, offset))
        parts.append(GarmentPart(g.name, offset,
                                 mesh, np.sort(np.concatenate(pinned)) if pinned
                                 else np.zeros(0, np.int64)))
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
    if np.any(np.asarray(cfg.gravity) != 0):
        terms.append(Gravity(mass, cfg.gravity))
    wind = make_wind(cfg)
    if wind is not None:
        terms.append(Wind(merged.triangles, wind.velocity, cfg.wind.drag, n))
    if cfg.air_drag > 0:
        terms.append(AirDrag(vertex_areas(merged), cfg.air_drag))
    pin_set = Pins(rest, pins)
    projections, collider_infos = (), ()
    if cfg.colliders or cfg.contact.self_collision is not None:
        from pipeline.scene.colliders import contact_setup

        free = np.ones(n, bool)
        free[pin_set.indices] = False
        extra, projections, collider_infos = contact_setup(cfg, merged, mass, free, terms,
                                                            source, meshes)
        terms.extend(extra)
    model = ClothModel(merged, mass, tuple(terms), pin_set, projections)
    return Scene(cfg, model, tuple(parts), wind, collider_infos, str(source))


__all__ = ["Scene", "GarmentPart", "build_scene"]
