"""Colliders and contact (solvers.colliders, solvers.contact): geometry and Jacobians against finite
differences, closed-form friction on an incline, resting contact, no tunnelling, no energy
gain, self-contact, and the stiff-cloth guarantees with contact on."""

from __future__ import annotations

import numpy as np
import pytest
from models import G, particles, sheet
from scipy.spatial.transform import Rotation

from solvers.colliders import Box, Capsule, Plane, Sphere, TriangleMeshCollider
from solvers.contact import Contact, ContactProjection, SelfContact
from solvers.forces import Gravity, SpringSet
from solvers.integrators import make_integrator
from solvers.mesh import grid, grid_springs, lumped_masses
from solvers.model import ClothModel, PinGroup, Pins, State
from solvers.monitor import DivergenceError, StabilityMonitor

_CUBE_V = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float) - 0.5
_CUBE_F = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4], [2, 6, 3],
                    [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])


def _spin(t):
    """A rigid motion with rotation and translation, both time-dependent."""
    return Rotation.from_rotvec([0.3 * t, 0.2, 0.5 * t]).as_matrix(), np.array([0.1, 0.4 * t, 0])


def _colliders(transform=None):
    rot = Rotation.from_rotvec([0.3, 0.2, 0.1]).as_matrix()
    return [Plane([0, 0, 0.1], [0.2, 0.1, 1.0], transform=transform),
            Sphere([0, 0, 0], 0.5, transform=transform),
            Capsule([0, 0, 0], [0.5, 0.2, 0.1], 0.3, transform=transform),
            Box([0, 0, 0], [0.4, 0.3, 0.2], rot, transform=transform),
            TriangleMeshCollider(_CUBE_V, _CUBE_F, transform=transform)]


KINDS = ["plane", "sphere", "capsule", "box", "mesh"]


def with_contact(model: ClothModel, colliders, h, thickness=0.01, friction=0.0, ratio=100.0,
                 self_contact=None, projection=True) -> ClothModel:
    """``model`` plus contact with the pipeline's default constants (pipeline.scene.colliders):
    ``k_c = m/h² + 10 Σ k_s``, ``η = ratio · m / h``."""
    n, m = model.n, model.mass
    ks = np.zeros(n)
    for s in model.springs:
        for c in (0, 1):
            ks += np.bincount(s.edges[:, c], s.ks, minlength=n)
    terms = list(model.terms)
    proj = []
    if colliders:
        terms.append(Contact(colliders, thickness, friction, m / h**2 + 10 * ks, n,
                             friction_damping=ratio * m / h, active=model.free))
        if projection:
            proj.append(ContactProjection(colliders, model.free, thickness))
    if self_contact is not None:
        terms.append(self_contact)
        proj.append(self_contact)
    return ClothModel(model.mesh, m, tuple(terms), model.pins, tuple(proj))


# --------------------------------------------------------------------------- derivatives
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("moving", [False, True])
def test_signed_distance_gradient_and_hessian(kind, moving):
    """∇φ = n and ∇n = ∇²φ by central differences (step 1e-6 m: error ~1e-9), away from the
    measure-zero sets where φ is not smooth (medial axes)."""
    col = _colliders(_spin if moving else None)[KINDS.index(kind)]
    rng = np.random.default_rng(1)
    x, t, e = rng.normal(size=(300, 3)) * 0.7, 0.4, 1e-6
    q = col.query(x, t, hessian=True)
    g, H = np.zeros_like(x), np.zeros((len(x), 3, 3))
    for a in range(3):
        d = np.zeros(3)
        d[a] = e
        qp, qm = col.query(x + d, t), col.query(x - d, t)
        g[:, a] = (qp.phi - qm.phi) / (2 * e)
        H[:, :, a] = (qp.normal - qm.normal) / (2 * e)
    # fraction of samples within 1e-5 of the analytic values (kinks are rare)
    assert np.mean(np.linalg.norm(g - q.normal, axis=1) < 1e-5) > 0.98
    assert np.mean(np.linalg.norm(H - q.hessian, axis=(1, 2)) < 1e-4) > 0.97


def test_surface_velocity_is_the_rigid_motion():
    """The surface velocity of a point is ω × (x − p) + ṗ of the transform: here checked
    against a difference of the world positions of a body-fixed point (step 1e-4 s)."""
    col = Sphere([0, 0, 0], 0.5, transform=_spin)
    x, t = np.array([[0.3, -0.2, 0.6]]), 0.7
    y = col.to_local(x, t)
    ref = (col.to_world(y, t + 1e-4) - col.to_world(y, t - 1e-4)) / 2e-4
    np.testing.assert_allclose(col.surface_velocity(x, t), ref, rtol=1e-6, atol=1e-8)


def test_friction_only_dissipates():
    """Per vertex, friction against one moving collider opposes the relative velocity:
    ``f_t · (v − v_c) <= 0``, in both regimes."""
    rng = np.random.default_rng(4)
    n = 200
    x, t = rng.normal(size=(n, 3)) * 0.5, 0.3
    v = rng.normal(size=(n, 3)) * np.logspace(-4, 1, n)[:, None]
    col = Sphere([0, 0, 0], 0.5, transform=_spin)
    k = rng.uniform(100, 200, n)
    f_t = (Contact([col], 0.3, 0.4, k, n, friction_damping=30.0).forces(x, v, t)
           - Contact([col], 0.3, 0.0, k, n).forces(x, v, t))
    rel = v - col.surface_velocity(x, t)
    assert np.count_nonzero(np.linalg.norm(f_t, axis=1)) > 20
    assert np.all(np.einsum("ij,ij->i", f_t, rel) <= 1e-12)


# --------------------------------------------------------------------------- dynamics
def test_sheet_settles_on_sphere_outside_radius_plus_thickness():
    """A 0.6 m sheet dropped onto a 0.15 m sphere: at every step every vertex stays at least
    r + d − tol from the centre. tol = 0.25 d: the static penetration into the layer is
    f_n / k_c ≤ (m g + tension·l/R) / (m/h² + 10 Σk) ≈ 1e-4 d here."""
    h, d, r = 1.0 / 120, 0.01, 0.15
    base = sheet(res=9, size=0.6, k=500.0, kd=0.01, total_mass=0.05, gravity=G, drag=2.0)
    center = np.array([0.3, 0.3, -r - d - 0.02])
    model = with_contact(base, [Sphere(center, r)], h, thickness=d, friction=0.3)
    integ = make_integrator("backward_euler", model, StabilityMonitor(model),
                            linear_solver="direct")
    s = model.initial_state()
    closest = np.inf
    for _ in range(250):
        s = integ.step(s, h)
        closest = min(closest, np.linalg.norm(s.x - center, axis=1).min())
    assert closest >= r + d - 0.25 * d
    assert np.abs(s.v).max() < 0.02                          # settled (2.1 s)
    assert np.linalg.norm(s.x - center, axis=1).min() < r + d + 0.002   # and resting on it


@pytest.mark.parametrize("mu, slides", [(0.8, False), (0.3, True)])
def test_incline_static_and_kinetic_friction(mu, slides):
    """Particles on a 30° plane. μ = 0.8 > tan 30° = 0.577: they stay put (the static
    regime creeps at m g sinθ / η = g sinθ h / 100 = 0.2 mm/s; tolerance 1 mm over 1 s).
    μ = 0.3: they slide with a = g (sin θ − μ cos θ) = 2.356 m/s²; backward Euler's
    position error for constant acceleration is a h T / 2 (relative h/T = 0.8 %) plus one
    step in the static regime at the start: tolerance 2 %."""
    h, T, d, theta = 1.0 / 240, 0.5 if slides else 1.0, 0.005, np.radians(30.0)
    base = particles(3)
    normal = np.array([-np.sin(theta), 0.0, np.cos(theta)])
    plane = Plane([0, 0, 0], normal)
    model = with_contact(base, [plane], h, thickness=d, friction=mu)
    k_c = model.terms[-1].k
    # start at rest on the plane at the equilibrium depth d − m g cos θ / k_c
    rng = np.random.default_rng(0)
    x = np.stack([rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3), np.zeros(3)], 1)
    x[:, 2] = x[:, 0] * np.tan(theta)                        # on the plane
    depth = d - base.mass * 9.81 * np.cos(theta) / k_c
    x += depth[:, None] * normal
    integ = make_integrator("backward_euler", model, StabilityMonitor(model),
                            linear_solver="direct")
    s = State(x, np.zeros_like(x), 0.0)
    for _ in range(round(T / h)):
        s = integ.step(s, h)
    downhill = np.array([-np.cos(theta), 0.0, -np.sin(theta)])
    travel = (s.x - x) @ downhill
    if slides:
        a = 9.81 * (np.sin(theta) - mu * np.cos(theta))
        np.testing.assert_allclose(travel, 0.5 * a * T**2, rtol=0.02)
    else:
        assert np.abs(s.x - x).max() < 1e-3


def _plate(z0, speed, h):
    """A 1 m × 1 m × 4 cm plate moving up at ``speed`` m/s from height z0."""
    return Box([0.3, 0.3, 0.0], [0.5, 0.5, 0.02],
               transform=lambda t: (np.eye(3), np.array([0.0, 0.0, z0 + speed * t])))


def test_fast_collider_does_not_pass_through_sheet():
    """A plate 4 cm thick rising at 5 m/s (5.2 cm per step at h = 1/96 s, more than its
    thickness) hits a sheet at rest: no vertex is ever inside the plate and the sheet is
    carried up on top of it."""
    h = 1.0 / 96
    base = sheet(res=7, size=0.6, k=500.0, kd=0.01, total_mass=0.05, gravity=G)
    plate = _plate(-0.3, 5.0, h)
    model = with_contact(base, [plate], h, thickness=0.005)
    integ = make_integrator("backward_euler", model, None, linear_solver="direct")
    s = model.initial_state()
    inside = 0
    for _ in range(20):                                       # the plate ends 0.74 m up
        s = integ.step(s, h)
        inside = max(inside, int(np.sum(plate.signed_distance(s.x, s.t) < -1e-9)))
    top = plate.pose(s.t)[1][2] + 0.02
    assert inside == 0
    assert s.x[:, 2].min() > top - 1e-9


def test_contact_adds_no_energy_to_a_bouncing_drop():
    """A springy sheet dropped 0.3 m onto a plane (backward Euler, no damping): the total
    energy (kinetic + springs + gravity + contact penalty) never exceeds the initial."""
    h = 1.0 / 120
    base = sheet(res=5, size=0.4, k=200.0, kd=0.0, total_mass=0.05, gravity=G)
    model = with_contact(base, [Plane([0, 0, -0.3], [0, 0, 1])], h, thickness=0.01,
                         friction=0.4)
    integ = make_integrator("backward_euler", model, None, linear_solver="direct")
    s = model.initial_state()

    def energy(st):
        return model.kinetic_energy(st.v) + model.potential_energy(st.x, st.t)

    e0, worst, lowest = energy(s), -np.inf, np.inf
    for _ in range(120):
        s = integ.step(s, h)
        worst = max(worst, energy(s))
        lowest = min(lowest, s.x[:, 2].min())
    assert lowest < -0.28                                     # it did reach the floor
    assert worst <= e0 + 1e-9 * abs(e0)


def _folded_strip(gap=0.03, length=0.4, width=0.1, nx=21, ny=6, z0=0.006):
    """A strip folded in half about a crease of radius gap/2 (an isometry of the flat
    strip, so springs are at rest except the short chords across the crease)."""
    mesh = grid((length, width), (nx, ny))
    u = mesh.rest[:, 0]
    R = gap / 2
    arc = np.pi * R
    u1 = (length - arc) / 2
    th = np.clip((u - u1) / R, 0.0, np.pi)
    X = np.where(u <= u1, u, np.where(u >= u1 + arc, u1 - (u - u1 - arc), u1 + R * np.sin(th)))
    Z = np.where(u <= u1, 0.0, np.where(u >= u1 + arc, 2 * R, R - R * np.cos(th)))
    x = np.stack([X, mesh.rest[:, 1], Z + z0], 1)
    top = u >= u1 + arc
    bottom = u <= u1
    return mesh, x, top, bottom


@pytest.mark.parametrize("self_contact", [True, False])
def test_folded_sheet_keeps_its_layers_apart(self_contact):
    """The top layer of a folded strip falls onto the bottom one (on the floor); with
    self-contact (thickness 2.5 cm > the 2 cm edge) the layers stay at least half a
    thickness apart after 1 s; without it (control) the top layer falls through."""
    h = 1.0 / 120
    mesh, x0, top, bottom = _folded_strip()
    mass = lumped_masses(mesh, 0.2)
    edges = grid_springs(21, 6)
    terms = [SpringSet.at_rest(name, edges[name], mesh.rest, k, 0.01,
                               limit_strain=name == "structural")
             for name, k in (("structural", 300.0), ("shear", 100.0), ("bend", 0.5))]
    terms.append(Gravity(mass, G))
    base = ClothModel(mesh, mass, tuple(terms), Pins(mesh.rest))
    r = 0.025
    sc = SelfContact(mesh.rest, mesh.triangles, mass, r, 0.5 * mass.min() / h**2) \
        if self_contact else None
    model = with_contact(base, [Plane([0, 0, 0], [0, 0, 1])], h, thickness=0.005, friction=0.3,
                         self_contact=sc)
    integ = make_integrator("backward_euler", model, StabilityMonitor(model),
                            linear_solver="direct")
    s = model.initial_state(x=x0)
    for _ in range(120):
        s = integ.step(s, h)
    gap = s.x[top, 2].min() - s.x[bottom, 2].max()
    if self_contact:
        assert gap > 0.5 * r
    else:
        assert gap < 0.5 * r


# --------------------------------------------------------------------------- guarantees
def test_stiff_sheet_with_contact_stays_bounded_at_film_rate():
    """The stiff case (backward Euler, k = 1e6 N/m, h = 1/24 s) hanging from two corners
    onto a sphere: the monitor never trips, strain stays bounded (< 5 % after the start-up
    step, cf. tests/test_stiff.py) and the cloth stays outside the sphere."""
    h, N = 1.0 / 24, 9
    base = sheet(res=N, k=1e6, kd=0.001, total_mass=0.1, gravity=G, pins=[PinGroup([0, N - 1])])
    ball = Sphere([0.5, 0.6, -0.45], 0.4)
    model = with_contact(base, [ball], h, thickness=0.01, friction=0.3)
    integ = make_integrator("backward_euler", model, StabilityMonitor(model),
                            linear_solver="direct")
    s, strains = model.initial_state(), []
    for _ in range(48):
        s = integ.step(s, h)
        strains.append(model.max_strain(s.x))
        assert ball.signed_distance(s.x, s.t).min() > -1e-9
    assert max(strains[1:]) < 0.05 and max(strains) < 1.0
    assert integ.solver.n_symbolic == 1                        # contact kept the pattern static


def test_divergence_monitor_still_trips_with_contact():
    """Explicit symplectic Euler at h = 1/24 s on the stiff sheet diverges, contact or not:
    the monitor stops it with a step suggestion."""
    h, N = 1.0 / 24, 9
    base = sheet(res=N, k=1e6, kd=0.001, total_mass=0.1, gravity=G, pins=[PinGroup([0, N - 1])])
    model = with_contact(base, [Plane([0, 0, -0.3], [0, 0, 1])], h, thickness=0.01, friction=0.3)
    integ = make_integrator("symplectic_euler", model, StabilityMonitor(model))
    s = model.initial_state(x=base.mesh.rest + np.random.default_rng(0).normal(0, 1e-3, (N * N, 3)))
    with pytest.raises(DivergenceError) as exc:
        for _ in range(48):
            s = integ.step(s, h)
    assert exc.value.suggested_dt is not None and exc.value.suggested_dt < h
