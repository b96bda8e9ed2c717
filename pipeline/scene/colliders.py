"""From the shot's ``colliders`` and ``contact`` config to solver objects and display info.

``contact_setup`` is called by ``build_scene`` only when the shot has colliders or
self-collision (no collider: no contact term, no projection). It returns

* the force terms: one ``Contact`` for all rigid colliders, a ``SelfContact`` if configured;
* the post-step projections: the continuous collision check and the self-contact impulses;
* one ``ColliderInfo`` per collider for the exporters (display mesh + its transform).

Contact constants, from the vertex mass ``m_i``, the solver step ``h`` and the cloth's own
springs unless given: ``k_c = m_i / h² + 10 Σ k_s`` (the sum over the springs at the vertex)
for implicit integrators, so that neither gravity (a resting vertex sinks ``< g h²`` into the
layer) nor the cloth's tension pressing it onto a curved collider (``~ k_s ε l²/R``) pushes it
through the contact layer; ``0.5 m_i / h²`` for explicit ones (their stability needs
``h² k/m < 4`` on top of the cloth's springs). Continuum (FEM) garments have no springs and
get ``m_i / h²`` only;
static-friction damper ``η_i = friction_damping · m_i / h`` (so a sticking vertex creeps at
``|f_t| h / (friction_damping m_i)``), at most ``m_i / h`` for explicit integrators.

A mesh collider with a PC2 ``cache``, or a USD mesh whose points are time-sampled, deforms
with its animation (``solvers.colliders.DeformingMeshCollider``); its ``ColliderInfo`` carries
the per-time points for the exporters.

Motions: ``translate`` and ``rotate`` (Euler XYZ degrees, extrinsic) are curves by frame; the
rotation is about the collider's pivot (sphere/box centre, capsule midpoint, plane point, mesh
bounding-box centre): ``x = R(t) (y − c) + c + T(t)``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.config import ShotConfig
from pipeline.config.curves import make_translation
from pipeline.io.animation import (
    PointSamples,
    is_usd,
    read_point_cache,
    read_usd_point_samples,
)
from pipeline.io.meshes import MeshError, y_up_to_z_up
from pipeline.scene.info import ColliderInfo
from pipeline.scene.mesh_files import MeshFiles
from solvers.colliders import (
    Box,
    Capsule,
    Collider,
    DeformingMeshCollider,
    Plane,
    Sphere,
    TriangleMeshCollider,
)
from solvers.contact import Contact, ContactProjection, SelfContact
from solvers.forces import SpringSet
from solvers.integrators import INTEGRATORS
from solvers.mesh import TriMesh

PLANE_DISPLAY_SIZE = 4.0   # m, side of the square that stands for an infinite plane


def _euler(deg) -> np.ndarray:
    return Rotation.from_euler("xyz", np.asarray(deg, np.float64), degrees=True).as_matrix()


def _motion(motion, pivot: np.ndarray, frame_start: float, fps: float) \
        -> Callable[[float], tuple[np.ndarray, np.ndarray]] | None:
    """The rigid transform ``t -> (R, p)`` of a collider motion config, or None."""
    if motion is None or (motion.translate is None and motion.rotate is None):
        return None
    tr = make_translation(motion.translate, frame_start, fps) if motion.translate else None
    rot = motion.rotate

    def transform(t: float) -> tuple[np.ndarray, np.ndarray]:
        R = _euler(rot(frame_start + t * fps)) if rot is not None else np.eye(3)
        p = pivot - R @ pivot
        if tr is not None:
            p = p + tr(t)
        return R, p

    return transform


# ---- display triangulations (collider frame) ---------------------------------------------
def _uv_sphere(n_lat: int = 10, n_lon: int = 20):
    """Unit sphere: vertices (k, 3), faces (m, 3) counter-clockwise from outside."""
    th = np.linspace(0.0, np.pi, n_lat + 1)
    ph = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    faces = []
    for i in range(n_lat):
        for j in range(n_lon):
            a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            c, d = a + n_lon, b + n_lon
            faces += [[a, c, b], [b, c, d]]
    return v, np.array(faces, np.int32)


def _box_mesh(half: np.ndarray):
    v = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], float) * half
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]], np.int32)
    return v, f


def _frame_of(axis: np.ndarray) -> np.ndarray:
    """A rotation whose third column is ``axis`` (unit)."""
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(helper, axis)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(axis, e1), axis], axis=1)


def _display(col: Collider):
    """(vertices, faces, params) of a solver collider, in its frame."""
    if isinstance(col, Sphere):
        v, f = _uv_sphere()
        return v * col.radius + col.center, f, {"center": col.center, "radius": col.radius}
    if isinstance(col, Box):
        v, f = _box_mesh(col.half)
        return v @ col.rotation.T + col.center, f, {
            "center": col.center, "half_extents": col.half, "rotation": col.rotation}
    if isinstance(col, Capsule):
        v, f = _uv_sphere()
        v = v * col.radius
        v[:, 2] += np.where(v[:, 2] > 0, col.length, 0.0)   # split the sphere along its axis
        return v @ _frame_of(col.axis).T + col.a, f, {"a": col.a, "b": col.b,
                                                       "radius": col.radius}
    if isinstance(col, Plane):
        E = _frame_of(col.normal)
        s = 0.5 * PLANE_DISPLAY_SIZE
        corners = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]])
        return corners @ E.T + col.point, np.array([[0, 1, 2], [0, 2, 3]], np.int32), {
            "point": col.point, "normal": col.normal}
    assert isinstance(col, TriangleMeshCollider | DeformingMeshCollider)
    return col.vertices, col.triangles.astype(np.int32), {}


def _collider(cfg: ShotConfig, k: int, meshes: MeshFiles, source: str) -> Collider:
    """The solver collider of ``cfg.colliders[k]``; ``ConfigError`` (its line) if unusable."""
    c = cfg.colliders[k]
    key = ("colliders", k)
    kind = c.type
    if kind == "plane":
        normal = np.asarray(c.normal)
        if not np.linalg.norm(normal) > 0:
            raise cfg.error(key + ("normal",), "plane normal must be nonzero", source)
        pivot = np.asarray(c.point)
        geom = dict(point=c.point, normal=normal)
        cls = Plane
    elif kind == "sphere":
        pivot, cls = np.asarray(c.center), Sphere
        geom = dict(center=c.center, radius=c.radius)
    elif kind == "box":
        pivot, cls = np.asarray(c.center), Box
        geom = dict(center=c.center, half_extents=0.5 * np.asarray(c.size),
                    rotation=_euler(c.rotation_deg))
    elif kind == "capsule":
        a, b = np.asarray(c.a), np.asarray(c.b)
        if np.linalg.norm(b - a) == 0:
            raise cfg.error(key + ("b",), "capsule ends a and b must differ", source)
        pivot, cls = 0.5 * (a + b), Capsule
        geom = dict(a=a, b=b, radius=c.radius)
    else:
        m = meshes.load(c, key)
        meshes.notes.extend(f"collider {c.name}: {note}" for note in m.notes)
        size = float(np.ptp(m.vertices, axis=0).max())
        lo, hi = COLLIDER_SIZE_RANGE
        if size > 0 and not lo <= size <= hi:
            from pipeline.scene.garments import scale_hint

            meshes.notes.append(f"collider {c.name} is {size:.3g} m across: "
                                + scale_hint(size, m.meters_per_unit, "scale"))
        deforming = _deforming(cfg, k, m, source, meshes.notes)
        if deforming is not None:
            return deforming
        pivot = 0.5 * (m.vertices.min(axis=0) + m.vertices.max(axis=0))
        cls = TriangleMeshCollider
        geom = dict(vertices=m.vertices, triangles=m.triangles)
    return cls(**geom, name=c.name,
               transform=_motion(c.motion, pivot, cfg.frames.start, cfg.fps))


COLLIDER_SIZE_RANGE = (0.01, 30.0)   # m across; a mesh collider outside it is a warning


def _deforming(cfg: ShotConfig, k: int, mesh, source: str,
               notes: list | None = None) -> DeformingMeshCollider | None:
    """The animated mesh collider of ``cfg.colliders[k]`` (a PC2 ``cache``, or a USD mesh
    whose points are time-sampled), or None for a rigid one. Positions are interpolated
    linearly between samples at frame ``start + t fps``, so substeps see the motion inside a
    frame; velocities are the slopes of that interpolation. The samples are in the mesh's
    units and turned Z up as it is; a USD stage's time codes are seconds at its
    ``timeCodesPerSecond``. Samples that miss the shot's frames, or cover only part of
    them, are a note in ``notes`` (the build's warnings)."""
    c = cfg.colliders[k]
    key = ("colliders", k)
    # the unit the mesh was read in (its scale, else a USD stage's metersPerUnit): its
    # animation is in the same one
    scale = c.scale if c.scale is not None else getattr(mesh, "meters_per_unit", 1.0)
    try:
        if c.cache is not None:
            samples = read_point_cache(c.cache, scale)
            where = key + ("cache",)
        elif is_usd(c.path):
            samples = read_usd_point_samples(c.path, c.prim, scale, cfg.fps)
            where = key + ("path",)
        else:
            return None
    except MeshError as exc:
        raise cfg.error(key + (("cache",) if c.cache is not None else ("path",)), str(exc),
                        source) from None
    if samples is None:
        return None
    if samples.points.shape[1] != len(mesh.vertices):
        raise cfg.error(where, f"the animation has {samples.points.shape[1]} points, the mesh "
                        f"{len(mesh.vertices)} vertices", source)
    if c.motion is not None:
        raise cfg.error(key + ("motion",), "a deforming mesh collider (time-sampled points or "
                        "a cache) moves with its animation; it takes no rigid motion", source)
    if getattr(mesh, "up_axis", "Z") == "Y":    # as the mesh's own points
        samples = PointSamples(samples.frames, y_up_to_z_up(samples.points))
    if notes is not None:
        note = _sample_range_note(c.name, samples.frames, cfg.frames.start, cfg.frames.end)
        if note:
            notes.append(note)
    start, fps = float(cfg.frames.start), float(cfg.fps)
    return DeformingMeshCollider(mesh.triangles, lambda t: samples.at(start + t * fps),
                                 lambda t: samples.rate(start + t * fps) * fps, name=c.name)


def _sample_range_note(name: str, frames: np.ndarray, start: float, end: float) -> str | None:
    """What to tell a user whose animation misses the shot's frames ``start``-``end``, or
    leaves more of them than a sample interval uncovered."""
    first, last = float(frames[0]), float(frames[-1])
    span = f"frames {first:g}-{last:g}"
    if last < start or first > end:
        pose = "last" if last < start else "first"
        return (f"collider {name}: its animation ({span}) lies outside the shot's frames "
                f"{start:g}-{end:g}: the body stands still at its {pose} pose all shot (a "
                "cache at other frame numbers: re-time it, or set frames to match)")
    spacing = float(np.diff(frames).max()) if len(frames) > 1 else 0.0
    if max(first - start, end - last) > spacing:   # (a cache every other frame may end
        # one frame short of the shot: that is not worth a warning)
        return (f"collider {name}: its animation covers {span} of the shot's {start:g}-{end:g}"
                " and holds its first or last pose outside them")
    return None


def _spring_stiffness(terms, n: int) -> np.ndarray:
    """Σ k_s (N/m) of the springs at each vertex."""
    total = np.zeros(n)
    for t in terms:
        if isinstance(t, SpringSet):
            for col in (0, 1):
                total += np.bincount(t.edges[:, col], t.ks, minlength=n)
    return total


def make_colliders(cfg: ShotConfig, meshes: MeshFiles, source: str = "<config>") \
        -> list[Collider]:
    """The solver colliders of the shot, in config order."""
    return [_collider(cfg, k, meshes, source) for k in range(len(cfg.colliders))]


# the damping ratio of the explicit methods' contact penalty along the normal (see
# contact_setup): a landing keeps (e^(-πζ/√(1-ζ²)))² = 2.7 % of its energy
CONTACT_DAMPING_RATIO = 0.5


def contact_setup(cfg: ShotConfig, mesh: TriMesh, mass: np.ndarray, free: np.ndarray,
                  terms_so_far=(), source: str = "<config>", meshes: MeshFiles | None = None,
                  colliders: list[Collider] | None = None, integrator: str | None = None,
                  step: float | None = None):
    """(terms, projections, collider infos) for a shot with colliders or self-collision;
    ``terms_so_far`` are the cloth's own terms (their springs set the default stiffness).
    Mesh colliders are read through ``meshes``, the build's ``MeshFiles`` (a new one if
    None), unless ``colliders`` (``make_colliders``) are given. ``integrator`` is the method
    the shot runs (default its config's; ``auto`` must be resolved first) and ``step`` the
    step the penalty and dampers are sized for (default ``cfg.dt``; under ``substeps: auto``
    the build gives the step the controller will take)."""
    h = cfg.dt if step is None else float(step)
    name = cfg.integrator.name if integrator is None else integrator
    # projective dynamics folds contact into its step explicitly: it takes the explicit
    # methods' m/h² scale (the implicit one, m/h² + 10 Σ k_s, threw a sheet to 834 m)
    explicit = (not INTEGRATORS[name].implicit
                or getattr(INTEGRATORS[name], "explicit_contact", False))
    ct = cfg.contact
    n = len(mass)
    terms, projections, infos = [], [], []
    meshes = meshes if meshes is not None else MeshFiles(cfg, source)
    if colliders is None:
        colliders = make_colliders(cfg, meshes, source)
    if colliders:
        k_c = np.full(n, ct.stiffness) if ct.stiffness is not None else \
            (0.5 * mass / h**2 if explicit
             else mass / h**2 + 10.0 * _spring_stiffness(terms_so_far, n))
        ratio = min(ct.friction_damping, 1.0) if explicit else ct.friction_damping
        # explicit methods: the penalty half-critically damped along the normal (c h / m =
        # 0.71 at k = m / (2 h²), inside the explicit dampers' limit), so cloth lands
        # instead of bouncing back; backward Euler's numerical damping does that itself
        damping = CONTACT_DAMPING_RATIO * 2.0 * np.sqrt(k_c * mass) if explicit else None
        terms.append(Contact(colliders, [c.thickness for c in cfg.colliders],
                             [c.friction for c in cfg.colliders], k_c, n,
                             friction_damping=ratio * mass / h, active=free,
                             normal_damping=damping, stop_damping=mass / h))
        projections.append(ContactProjection(colliders, free,
                                              [c.thickness for c in cfg.colliders],
                                              friction=[c.friction for c in cfg.colliders]))
        for col, c in zip(colliders, cfg.colliders):
            v, f, params = _display(col)
            infos.append(ColliderInfo(col.name, col.kind, np.asarray(v, np.float64), f, params,
                                      col.transform, getattr(col, "points", None),
                                      thickness=c.thickness, distance=col.signed_distance))
    sc = ct.self_collision
    if sc is not None:
        k_s = sc.stiffness if sc.stiffness is not None else 0.5 * float(mass.min()) / h**2
        self_term = SelfContact(mesh.rest, mesh.triangles, mass, sc.thickness, k_s,
                                friction=sc.friction, rings=sc.rings, free=free)
        terms.append(self_term)
        projections.append(self_term)
    return terms, tuple(projections), tuple(infos)
