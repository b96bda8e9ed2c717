"""The ForceTerm contract, checked for every force-term class in ``solvers``.

The classes are discovered (every subclass of ``ForceTerm`` defined in a ``solvers`` module),
so a new class is covered as soon as ``CASES`` has a small instance factory for it, and fails
``test_every_force_term_class_has_cases`` until it has. Each factory returns a few small,
seeded configurations (``Case``) that exercise the term's branches (damped and undamped,
friction regimes, ...).

Derivatives are compared with central differences of step ε = 1e-6 on quantities of order one:
truncation O(ε² f''') and round-off O(u |f| / ε) (u = 2.2e-16) are both about 1e-9 relative,
so a right derivative passes the 1e-6 relative test by two to three orders of magnitude and one
with a wrong term (a missing factor, a transposed block) fails it by many.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import solvers
from solvers.attachments import AttachmentSpring
from solvers.colliders import Box, Capsule, Plane, Sphere, TriangleMeshCollider
from solvers.contact import Contact, SelfContact
from solvers.fem import HingeBending, Membrane
from solvers.forces import (
    AirDrag,
    BlockPattern,
    ForceTerm,
    Gravity,
    SpringSet,
    Wind,
    dense_jacobian,
)
from solvers.mesh import grid, grid_springs, interior_hinges, vertex_areas
from solvers.tethers import SoftPins, Stitches

EPS = 1e-6
RTOL = 1e-6


@dataclass
class Case:
    """One configuration of a term: positions ``x`` (n, 3) m, velocities ``v`` (n, 3) m/s at
    time ``t`` s.

    rest : (n, 3) the rest shape, for terms that measure a strain.
    internal : forces between the cloth's own vertices (translation invariant, summing to 0).
    lagged : derivatives the term leaves out by design: ``"x"`` where ``jacobian_x(exact=True)``
        omits a documented position dependence (contact friction), ``"t"`` where
        ``force_rate`` omits a documented time dependence (the normals' rotation), ``"v"``
        where ``jacobian_v`` is kinetic friction's secant for pairs it would stop within the
        step (``Contact`` with ``stop_damping``: the derivative plus ``-μ|f_n|/|u| t tᵀ`` for
        each, checked as such).
    """

    label: str
    term: ForceTerm
    x: np.ndarray
    v: np.ndarray
    t: float = 0.0
    rest: np.ndarray | None = None
    internal: bool = False
    lagged: frozenset = frozenset()

    @property
    def n(self) -> int:
        return len(self.x)


# --------------------------------------------------------------------------- configurations
def _sheet(seed: int, shape=(4, 4), dx=0.08):
    """A 1 m grid jittered by up to ``dx`` m (not flat; springs both compressed and
    stretched) and random velocities up to 1 m/s."""
    rng = np.random.default_rng(seed)
    mesh = grid((1.0, 1.0), shape)
    x = mesh.rest + rng.uniform(-dx, dx, mesh.rest.shape)
    v = rng.uniform(-1.0, 1.0, x.shape)
    return mesh, x, v, rng


def _spring_cases():
    mesh, x, v, rng = _sheet(0)
    e = grid_springs(4, 4)
    edges = np.concatenate([e["structural"], e["shear"], e["bend"]])
    k = rng.uniform(50.0, 150.0, len(edges))
    cases = []
    for kd, limited in ((0.3, True), (0.0, False)):
        s = SpringSet.at_rest("springs", edges, mesh.rest, k, kd, limit_strain=limited)
        cases.append(Case(f"kd={kd}", s, x, v, rest=mesh.rest, internal=True))
    strain = cases[0].term.strain(x)
    assert strain.min() < 0 < strain.max()     # both the clamped and the exact regime
    return cases


def _gravity_cases():
    mesh, x, v, _ = _sheet(1)
    m = np.linspace(0.1, 0.4, mesh.n_vertices)
    return [Case("g", Gravity(m, [0.3, -1.0, -9.81]), x, v)]


def _drag_cases():
    mesh, x, v, _ = _sheet(2)
    return [Case("drag", AirDrag(vertex_areas(mesh), 0.7), x, v)]


def _wind_cases():
    mesh, x, v, _ = _sheet(3)
    wind = Wind(mesh.triangles, lambda t: np.array([2.0 + t, -1.0, 3.0]), 0.8, mesh.n_vertices)
    return [Case("wind", wind, x, v, t=0.5)]


def _membrane_cases():
    mesh, x, v, rng = _sheet(4, shape=(4, 3))
    m = len(mesh.triangles)
    # per-triangle stiffness factors (weight maps) and per-corner UVs (a UV seam)
    scaled = dict(stretch_scale=rng.uniform(0.3, 3.0, m), shear_scale=rng.uniform(0.3, 3.0, m),
                  uvs=mesh.uvs[mesh.triangles] @ np.array([[0.0, 1.0], [-1.0, 0.0]]))
    return [Case(f"beta={beta}{' scaled' if extra else ''}",
                 Membrane(mesh.triangles, mesh.rest, warp=1000.0, weft=400.0, shear=30.0,
                          poisson=0.3, damping=beta, **({"uvs": mesh.uvs} | extra)),
                 x, v, rest=mesh.rest, internal=True)
            for beta in (0.05, 0.0) for extra in ({}, scaled)]


def _hinge_cases():
    mesh, x, v, rng = _sheet(5, shape=(4, 3))
    hinges = interior_hinges(mesh.triangles)
    rest_angle = 0.2 * rng.standard_normal(len(hinges))
    return [Case("damped", HingeBending(hinges, mesh.rest, 0.01, damping=0.05,
                                        rest_angle=rest_angle), x, v, internal=True),
            Case("elastic", HingeBending(hinges, mesh.rest, 0.01), x, v, internal=True),
            Case("plastic", HingeBending(hinges, mesh.rest, 0.01, yield_angle=0.05, rate=2.0),
                 x, v, internal=True)]


def _spin(t):
    """A rigid motion rotating and translating with time."""
    return Rotation.from_rotvec([0.3 * t, 0.2, 0.5 * t]).as_matrix(), np.array([0.1, 0.4 * t, 0])


_CUBE_V = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float) - 0.5
_CUBE_F = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4], [2, 6, 3],
                    [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])


def _five_colliders(transform):
    tilt = Rotation.from_rotvec([0.3, 0.2, 0.1]).as_matrix()
    return [Plane([0, 0, 0.1], [0.2, 0.1, 1.0], transform=transform),
            Sphere([0, 0, 0], 0.5, transform=transform),
            Capsule([0, 0, 0], [0.5, 0.2, 0.1], 0.3, transform=transform),
            Box([0, 0, 0], [0.4, 0.3, 0.2], tilt, transform=transform),
            TriangleMeshCollider(_CUBE_V, _CUBE_F, transform=transform)]


def _contact_cases():
    n, t = 40, 0.3
    rng = np.random.default_rng(2)
    x, v = rng.normal(size=(n, 3)) * 0.5, rng.normal(size=(n, 3))
    k = rng.uniform(100, 200, n)
    cases = [
        # the exact Jacobian of penalty and curvature on all five kinds; force_rate leaves
        # out the rotation of the normals (∂n/∂t)
        Case("frictionless, moving", Contact(_five_colliders(_spin), 0.3, 0.0, k, n), x, v, t,
             lagged=frozenset("t")),
        Case("frictionless, static", Contact(_five_colliders(None), 0.3, 0.0, k, n), x, v, t),
        # a translating plane: its normal is fixed, so ∂f/∂t is force_rate exactly
        Case("translating plane",
             Contact([Plane([0, 0, 0.1], [0.2, 0.1, 1.0],
                            transform=lambda s: (np.eye(3), np.array([0.2, -0.1, 0.3]) * s))],
                     0.3, 0.0, k, n), x, v, t)]
    # static colliders for the static regime (moving ones drag every vertex along)
    for regime, speed, motion in (("static", 1e-4, None), ("kinetic", 5.0, _spin),
                                  ("mixed", 0.05, _spin)):
        # friction's position dependence (through n and |f_n|) is lagged by design
        term = Contact(_five_colliders(motion), 0.3, [0.3, 0.5, 0.2, 0.4, 0.6], k, n,
                       friction_damping=rng.uniform(20, 50, n))
        cases.append(Case(f"friction {regime}", term, x, rng.normal(size=(n, 3)) * speed, t,
                          lagged=frozenset("xt")))
    # stopping pairs: the secant (a step of 1/100 s: s = m/h with m uniform in 1e-4..1e-2 kg)
    term = Contact(_five_colliders(_spin), 0.3, [0.3, 0.5, 0.2, 0.4, 0.6], k, n,
                   friction_damping=rng.uniform(20, 50, n),
                   stop_damping=rng.uniform(1e-2, 1.0, n))
    cases.append(Case("friction, some stopping", term, x, rng.normal(size=(n, 3)) * 0.3, t,
                      lagged=frozenset("xtv")))
    in_contact = np.any(cases[0].term.forces(x, v, t) != 0, axis=1)
    assert np.count_nonzero(in_contact) > n // 2          # many vertices in contact
    return cases


def _self_contact_cases():
    """Two 3×3 layers 5 m apart at rest, brought to 2-4 cm of each other: every vertex of
    each layer is in contact (vertex–triangle) with the other within the 6 cm thickness, and
    edges above edges are in edge–edge contact."""
    rng = np.random.default_rng(6)
    sheet = grid((1.0, 1.0), (3, 3))
    layer, tris = sheet.rest, sheet.triangles
    rest = np.concatenate([layer, layer + [0.0, 0.0, 5.0]])
    triangles = np.concatenate([tris, tris + len(layer)])
    x = np.concatenate([layer, layer + [0.0, 0.0, 0.03]]) + rng.uniform(-0.005, 0.005,
                                                                        rest.shape)
    v = rng.uniform(-1.0, 1.0, x.shape)
    term = SelfContact(rest, triangles, np.ones(len(rest)), 0.06, 500.0)
    ids = term.pairs(x)[0]
    assert np.array_equal(np.unique(ids), np.arange(len(rest)))
    upper = ids >= len(layer)
    assert np.all(upper.any(axis=1) & ~upper.all(axis=1))     # every pair joins the layers
    return [Case("two layers", term, x, v, internal=True)]


def _soft_pin_cases():
    mesh, x, v, rng = _sheet(7)
    idx = np.array([0, 3, 5, 9, 15])
    k, c = rng.uniform(10.0, 200.0, len(idx)), rng.uniform(0.1, 2.0, len(idx))
    target = mesh.rest[idx] + rng.uniform(-0.1, 0.1, (len(idx), 3))
    # cubic motion: the central differences of its velocity are exact
    motion = lambda t: np.array([0.3 * t**3, -0.2 * t**2, 0.5 * t])   # noqa: E731
    return [Case("fixed", SoftPins(idx, target, k), x, v),
            Case("fixed, damped", SoftPins(idx, target, k, c), x, v),
            Case("moving, damped", SoftPins(idx, target, k, c, motion), x, v, t=0.7),
            Case("moving", SoftPins(idx, target, k, 0.0, motion,
                                    lambda t: np.array([0.9 * t**2, -0.4 * t, 0.5])), x, v,
                 t=0.4)]


def _stitch_cases():
    mesh, x, v, rng = _sheet(8)
    pairs = np.array([[0, 15], [1, 14], [2, 13], [3, 12], [4, 7]])
    k = rng.uniform(50.0, 150.0, len(pairs))
    gap = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    cap = k * gap * np.array([0.5, 2.0, 0.7, 3.0, 0.2])     # capped and uncapped stitches
    return [Case("uncapped", Stitches(pairs, k, None, mesh.n_vertices), x, v, internal=True),
            Case("capped", Stitches(pairs, k, cap, mesh.n_vertices), x, v, internal=True),
            Case("capped, damped", Stitches(pairs, k, cap, mesh.n_vertices,
                                            rng.uniform(0.1, 1.0, len(pairs))), x, v,
                 internal=True)]


def _attachment_cases():
    """Six vertices of a jittered sheet on zero-length springs to anchors moving along a
    curve (so the explicit rate ``force_rate`` is exercised)."""
    mesh, x, v, rng = _sheet(7)
    idx = np.array([0, 3, 5, 9, 12, 15])
    base = rng.uniform(-0.5, 0.5, (len(idx), 3))

    def anchors(t):
        return base + np.array([np.sin(t), 0.3 * t * t, 0.1])

    def velocities(t):
        return np.broadcast_to(np.array([np.cos(t), 0.6 * t, 0.0]), base.shape)

    term = AttachmentSpring(idx, rng.uniform(50.0, 150.0, len(idx)), anchors, velocities,
                            mesh.n_vertices)
    return [Case("moving anchors", term, x, v, t=0.4)]


CASES: dict[type, Callable[[], list[Case]]] = {
    SoftPins: _soft_pin_cases, Stitches: _stitch_cases,
    SpringSet: _spring_cases, Gravity: _gravity_cases, AirDrag: _drag_cases, Wind: _wind_cases,
    Membrane: _membrane_cases, HingeBending: _hinge_cases, Contact: _contact_cases,
    SelfContact: _self_contact_cases, AttachmentSpring: _attachment_cases,
}


def _force_term_classes() -> list[type]:
    """Every subclass of ForceTerm defined in a module of the ``solvers`` package."""
    for info in pkgutil.walk_packages(solvers.__path__, "solvers."):
        importlib.import_module(info.name)
    found, todo = set(), [ForceTerm]
    while todo:
        for sub in todo.pop().__subclasses__():
            todo.append(sub)
            if sub.__module__.startswith("solvers."):
                found.add(sub)
    return sorted(found, key=lambda c: (c.__module__, c.__qualname__))


CLASSES = _force_term_classes()


def _cases(cls) -> list[Case]:
    if cls not in CASES:
        pytest.fail(f"{cls.__module__}.{cls.__qualname__} has no instance factory in CASES")
    return CASES[cls]()


# --------------------------------------------------------------------------- helpers
def _fd(fun, z):
    """Central differences of ``fun`` (array or scalar valued) over the entries of z:
    (fun.size, z.size)."""
    flat = np.asarray(z, np.float64).ravel()
    cols = []
    for k in range(flat.size):
        zp, zm = flat.copy(), flat.copy()
        zp[k] += EPS
        zm[k] -= EPS
        cols.append((np.ravel(fun(zp.reshape(z.shape))) - np.ravel(fun(zm.reshape(z.shape))))
                    / (2 * EPS))
    return np.stack(cols, axis=1)


def _rel(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


def _check_pattern(pattern: BlockPattern, raw, n: int, what: str):
    e = len(pattern.rows)
    for arr in (pattern.rows, pattern.cols, pattern.src, pattern.sign):
        assert arr.shape == (e,), what
    for arr in (pattern.rows, pattern.cols, pattern.src):
        assert np.issubdtype(arr.dtype, np.integer), what
    assert pattern.rows.min() >= 0 and pattern.rows.max() < n, what
    assert pattern.cols.min() >= 0 and pattern.cols.max() < n, what
    assert np.all(np.abs(pattern.sign) == 1.0), what
    assert raw is not None and raw.ndim == 3 and raw.shape[1:] == (3, 3), what
    assert np.all(np.isfinite(raw)), what
    # every raw block is used, none is missing
    np.testing.assert_array_equal(np.unique(pattern.src), np.arange(len(raw)), err_msg=what)


def _ids(cls):
    return cls.__qualname__


# --------------------------------------------------------------------------- the contract
def test_every_force_term_class_has_cases():
    assert {SpringSet, Gravity, AirDrag, Wind, Membrane, HingeBending, Contact,
            SelfContact} <= set(CLASSES)
    missing = [c.__qualname__ for c in CLASSES if c not in CASES]
    assert not missing, f"force terms without an instance factory in CASES: {missing}"
    assert set(CASES) <= set(CLASSES)


def test_base_hooks_do_nothing():
    base = ForceTerm()
    x, v = np.zeros((3, 3)), np.ones((3, 3))
    with pytest.raises(NotImplementedError):
        base.forces(x, v, 0.0)
    assert base.energy(x, 0.0) == 0.0 and base.dissipation(x, v) == 0.0
    assert base.jacobian_x(x, v, 0.0) is None and base.jacobian_x(x, v, 0.0, exact=True) is None
    assert base.jacobian_v(x, v, 0.0) is None
    assert base.pattern_x is None and base.pattern_v is None and base.pattern_x_exact is None
    assert base.strain(x).shape == (0,)
    assert base.force_rate(x, v, 0.0) is None
    assert base.update_plasticity(x, 0.1) is None
    assert base.get_state() == {} and base.set_state({}) is None
    with pytest.raises(ValueError, match="keeps no state"):
        base.set_state({"rest_angle": np.zeros(3)})
    assert base.potential_form and not base.limit_strain and not base.plastic


@pytest.mark.parametrize("cls", CLASSES, ids=_ids)
def test_shapes_and_patterns(cls):
    """Forces (n, 3); each Jacobian is None exactly where its pattern is, else raw (k, 3, 3)
    blocks that its pattern (entries within the n vertices, signs ±1) uses every one of."""
    for case in _cases(cls):
        term, x, v, t, n = case.term, case.x, case.v, case.t, case.n
        assert isinstance(term.name, str) and term.name
        f = term.forces(x, v, t)
        assert f.shape == (n, 3) and np.all(np.isfinite(f)), case.label
        assert np.any(f != 0), f"{case.label}: a case without force checks nothing"
        assert np.isfinite(term.energy(x, t)) and np.isfinite(term.dissipation(x, v))
        for what, pattern, raw in (
                ("jacobian_x", term.pattern_x, term.jacobian_x(x, v, t)),
                ("jacobian_x exact", term.pattern_x_exact, term.jacobian_x(x, v, t, exact=True)),
                ("jacobian_v", term.pattern_v, term.jacobian_v(x, v, t))):
            label = f"{case.label}: {what}"
            if pattern is None:
                assert raw is None, label
            else:
                _check_pattern(pattern, raw, n, label)


# the classes whose force is a potential's (wind is not: Newton's merit function lags it)
POTENTIAL = [cls for cls in CLASSES if any(c.term.potential_form for c in _cases(cls))]


@pytest.mark.parametrize("cls", POTENTIAL, ids=_ids)
def test_force_is_minus_energy_and_dissipation_gradients(cls):
    """``potential_form`` terms: ``f(x, v) = -dU/dx (x) - dR/dv (x, v)``."""
    cases = [c for c in _cases(cls) if c.term.potential_form]
    for case in cases:
        term, x, v, t = case.term, case.x, case.v, case.t
        f = term.forces(x, v, t)
        grad_u = _fd(lambda y: term.energy(y, t), x).reshape(x.shape)
        grad_r = _fd(lambda w: term.dissipation(x, w), v).reshape(v.shape)
        np.testing.assert_allclose(f, -grad_u - grad_r, rtol=0,
                                   atol=RTOL * np.abs(f).max(), err_msg=case.label)


def _kinetic_secant_part(term: Contact, x, v, t) -> np.ndarray:
    """What Contact's kinetic friction block adds to its derivative: ``-μ|f_n|/|u| t tᵀ``
    per sliding pair (the secant's part along the sliding direction, which the derivative of
    a force of constant magnitude lacks)."""
    out = np.zeros((3 * len(x), 3 * len(x)))
    kinetic = 0
    for c, i, q in term._contacts(x, t):
        if term.friction[c] == 0:
            continue
        u, speed, cap, static = term._friction(c, i, q, v)
        for j, uj, sj, cj, st in zip(i, u, speed, cap, static):
            if not st and sj > 0 and cj >= term.stop[j] * sj:
                d = uj / sj
                out[3 * j:3 * j + 3, 3 * j:3 * j + 3] -= cj / sj * np.outer(d, d)
                kinetic += 1
    return out


def test_kinetic_friction_secant_cannot_reverse_a_sliding_vertex():
    """One vertex sliding at 1 m/s into a floor's layer, one backward-Euler step of its
    linearized friction: its friction would stop it within the step (3.5 N on 1 g for 10 ms
    is 35 m/s), so the block is the secant and the step slows it (|u'| < |u|, same
    direction); the derivative's step would apply the whole kinetic force and send it back
    at 34 m/s."""
    from solvers.colliders import Plane

    term = Contact([Plane([0, 0, 0], [0, 0, 1])], 0.005, 0.5, 1.0e4, 1,
                   friction_damping=1.0e3, stop_damping=1e-3 / 0.01)
    x, v, m, h = np.array([[0.0, 0.0, 0.0043]]), np.array([[1.0, 0.0, 0.0]]), 1e-3, 0.01
    f = term.forces(x, v)
    assert f[0, 0] == pytest.approx(-0.5 * 1.0e4 * 0.0007)            # kinetic: μ k depth
    J = term.jacobian_v(x, v)[0]
    dv = np.linalg.solve(m * np.eye(3) - h * J, h * f[0])
    assert 0.0 < v[0, 0] + dv[0] < 1.0
    exact = J + 0.5 * 1.0e4 * 0.0007 * np.outer([1, 0, 0], [1, 0, 0])   # no t tᵀ part
    np.testing.assert_allclose(
        Contact([Plane([0, 0, 0], [0, 0, 1])], 0.005, 0.5, 1.0e4, 1,
                friction_damping=1.0e3).jacobian_v(x, v)[0], exact, atol=1e-12)   # without
    assert v[0, 0] + np.linalg.solve(m * np.eye(3) - h * exact, h * f[0])[0] < -30.0


@pytest.mark.parametrize("cls", CLASSES, ids=_ids)
def test_jacobians_match_finite_differences(cls):
    """``jacobian_x(exact=True)`` and ``jacobian_v`` are the derivatives of ``forces``; a term
    without a velocity pattern has forces that do not depend on v (the implicit matrix would
    silently treat that dependence explicitly)."""
    for case in _cases(cls):
        term, x, v, t, n = case.term, case.x, case.v, case.t, case.n
        if term.pattern_x_exact is not None and "x" not in case.lagged:
            J = dense_jacobian(term.pattern_x_exact, term.jacobian_x(x, v, t, exact=True), n)
            assert _rel(J, _fd(lambda y: term.forces(y, v, t), x)) < RTOL, case.label
        if term.pattern_v is not None:
            D = dense_jacobian(term.pattern_v, term.jacobian_v(x, v, t), n)
            F = _fd(lambda w: term.forces(x, w, t), v)
            if "v" in case.lagged:
                F = F + _kinetic_secant_part(term, x, v, t)
            assert _rel(D, F) < RTOL, case.label
        else:
            np.testing.assert_array_equal(term.forces(x, v, t),
                                          term.forces(x, np.zeros_like(v), t), case.label)


@pytest.mark.parametrize("cls", CLASSES, ids=_ids)
def test_assembled_jacobians_are_symmetric_negative_semidefinite(cls):
    """What goes into ``M - h D - h² K``: K (``exact=False``) and D symmetric negative
    semi-definite, so the matrix stays SPD. Where the force is ``-dU/dx`` alone
    (potential-form, no velocity pattern) the exact K is a Hessian: symmetric."""
    for case in _cases(cls):
        term, x, v, t, n = case.term, case.x, case.v, case.t, case.n
        for pattern, raw in ((term.pattern_x, term.jacobian_x(x, v, t)),
                             (term.pattern_v, term.jacobian_v(x, v, t))):
            if pattern is None:
                continue
            A = dense_jacobian(pattern, raw, n)
            scale = np.abs(A).max()
            assert scale > 0, case.label
            # round-off of the blocks and of eigvalsh on these (3n)² matrices: ~1e-16 · scale
            assert np.abs(A - A.T).max() <= 1e-14 * scale, case.label
            assert np.linalg.eigvalsh(A).max() <= 1e-14 * scale, case.label
        if term.potential_form and term.pattern_v is None and term.pattern_x_exact is not None:
            K = dense_jacobian(term.pattern_x_exact, term.jacobian_x(x, v, t, exact=True), n)
            assert np.abs(K - K.T).max() <= 1e-14 * np.abs(K).max(), case.label


# the classes with internal cases (gravity, wind, drag and contact act from outside the cloth)
INTERNAL = [cls for cls in CLASSES if any(c.internal for c in _cases(cls))]


@pytest.mark.parametrize("cls", INTERNAL, ids=_ids)
def test_internal_forces_are_translation_invariant(cls):
    """Internal forces and energies do not change when the cloth is translated or given a
    uniform velocity; the forces sum to zero and K maps a translation to zero force."""
    cases = [c for c in _cases(cls) if c.internal]
    shift = np.array([0.3, -1.2, 2.0])
    for case in cases:
        term, x, v, t, n = case.term, case.x, case.v, case.t, case.n
        f = term.forces(x, v, t)
        scale = np.abs(f).max()
        np.testing.assert_allclose(term.forces(x + shift, v, t), f, rtol=0, atol=1e-9 * scale,
                                   err_msg=case.label)
        np.testing.assert_allclose(term.forces(x, v + shift, t), f, rtol=0, atol=1e-9 * scale,
                                   err_msg=case.label)
        assert term.energy(x + shift, t) == pytest.approx(term.energy(x, t), rel=1e-9)
        assert np.abs(f.sum(axis=0)).max() <= 1e-10 * np.abs(f).sum(), case.label
        for pattern, exact in ((term.pattern_x, False), (term.pattern_x_exact, True)):
            if pattern is not None:
                K = dense_jacobian(pattern, term.jacobian_x(x, v, t, exact=exact), n)
                assert np.abs(K @ np.tile(shift, n)).max() <= 1e-9 * np.abs(K).max() * n, \
                    case.label


@pytest.mark.parametrize("cls", CLASSES, ids=_ids)
def test_hooks(cls):
    """The optional hooks: a term that does not override one gets the base's no-op; one that
    does honours its documented meaning.

    * ``strain``: empty unless overridden; an overriding term measures engineering strain, 0 at
      rest and 0.1 under a uniform 10 % dilation; ``limit_strain`` needs it.
    * ``force_rate``: None unless overridden; otherwise None or ``∂f/∂t`` at fixed x and v.
    * ``update_plasticity``: changes nothing unless ``plastic``; a plastic term's rest state
      creeps toward a deformation beyond its yield, so its energy there drops.
    """
    rates_checked = plastic_checked = 0
    for case in _cases(cls):
        term, x, v, t, n = case.term, case.x, case.v, case.t, case.n
        strain = term.strain(x)
        if cls.strain is ForceTerm.strain:
            assert strain.shape == (0,) and not term.limit_strain, case.label
        else:
            assert strain.ndim == 1 and len(strain) > 0 and np.all(np.isfinite(strain))
            assert case.rest is not None, f"{case.label}: a strain case needs its rest shape"
            np.testing.assert_allclose(term.strain(case.rest), 0.0, atol=1e-12)
            np.testing.assert_allclose(term.strain(1.1 * case.rest), 0.1, rtol=1e-12)
        rate = term.force_rate(x, v, t)
        if cls.force_rate is ForceTerm.force_rate:
            assert rate is None, case.label
        elif rate is not None:
            assert rate.shape == (n, 3), case.label
            if "t" not in case.lagged:
                fd = _fd(lambda s: term.forces(x, v, float(s)), np.array(t)).reshape(n, 3)
                np.testing.assert_allclose(rate, fd, rtol=0, atol=RTOL * np.abs(fd).max(),
                                           err_msg=case.label)
                rates_checked += 1
        f, energy = term.forces(x, v, t), term.energy(x, t)
        term.update_plasticity(x, 0.1)
        if term.plastic:
            assert term.energy(x, t) < energy, case.label
            plastic_checked += 1
        else:
            np.testing.assert_array_equal(term.forces(x, v, t), f, case.label)
            assert term.energy(x, t) == energy, case.label
    # an overridden hook is exercised by at least one case
    assert rates_checked or cls.force_rate is ForceTerm.force_rate
    assert plastic_checked or cls.update_plasticity is ForceTerm.update_plasticity


@pytest.mark.parametrize("cls", CLASSES, ids=_ids)
def test_state_hook(cls):
    """``get_state``: unless ``plastic``, only the work counters (``counters()``, where the
    term keeps any: self-contact's), which ``set_state`` restores; a plastic term's are numpy
    arrays, copies, which ``set_state`` puts into a term built the same way so that it then
    gives the forces and energy of the term they were taken from."""
    for case, fresh in zip(_cases(cls), _cases(cls), strict=True):
        term, x, v, t = case.term, case.x, case.v, case.t
        term.update_plasticity(x, 0.1)
        saved = term.get_state()
        if not term.plastic:
            counters = term.counters() if hasattr(term, "counters") else {}
            assert {k: int(a) for k, a in saved.items()} == counters, case.label
            if counters:
                fresh.term.set_state({k: np.int64(7) for k in counters})
                assert fresh.term.counters() == dict.fromkeys(counters, 7), case.label
                with pytest.raises(ValueError, match="state keys"):   # an older checkpoint's
                    fresh.term.set_state({})
            continue
        assert saved and all(isinstance(a, np.ndarray) for a in saved.values()), case.label
        f = term.forces(x, v, t)
        assert not np.array_equal(fresh.term.forces(x, v, t), f), case.label
        fresh.term.set_state(saved)
        term.update_plasticity(1.01 * x, 0.1)            # the saved arrays are copies
        np.testing.assert_array_equal(fresh.term.forces(x, v, t), f, case.label)
        with pytest.raises(ValueError):
            fresh.term.set_state({})
