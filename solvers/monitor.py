"""Divergence detection after every step, and the largest stable step of explicit methods."""

from __future__ import annotations

import numpy as np

from .forces import AirDrag
from .mesh import _unique_edges
from .model import ClothModel, State


class DivergenceError(RuntimeError):
    """A simulation left the physically meaningful range.

    Attributes
    ----------
    step : index of the step (0-based, counted by the integrator) that tripped.
    time : s, the time the diverged state would have had.
    kind : what tripped: ``"nan"``, ``"strain"`` or ``"energy"``.
    reason : the same in words, with the numbers.
    max_strain : the largest structural strain of the diverged state (nan if not finite).
    suggested_dt : a step (s) that should be stable, or None where no step is (explicit Euler
        on undamped springs).
    advice : one sentence for the user.
    cause : None where the step is to blame, else what is (``"starts_inside"``: cloth that
        starts inside a collider, ``"pins"``: pins pulled farther apart than the cloth
        between them can stretch; no step helps either).
    """

    def __init__(self, step: int, time: float, kind: str, reason: str, max_strain: float,
                 dt: float, suggested_dt: float | None, advice: str = "",
                 cause: str | None = None):
        self.step, self.time, self.kind, self.reason = step, time, kind, reason
        self.max_strain, self.dt = max_strain, dt
        self.suggested_dt, self.advice, self.cause = suggested_dt, advice, cause
        hint = (f"; try a step of at most {suggested_dt:.3g} s" if suggested_dt
                else "")
        # advice that goes on the hint ("or use an implicit integrator") follows it in one
        # sentence
        joint = ", " if hint and advice.startswith("or ") else ". "
        super().__init__(
            f"diverged at step {step} (t = {time:.4g} s, dt = {dt:.3g} s): {reason}; "
            f"max strain {max_strain:.3g}{hint}{joint + advice if advice else ''}")


def stiffness_bounds(model: ClothModel) -> tuple[float, float]:
    """Estimates of the fastest mode of the free vertices: ``(ω_max² in 1/s², γ at that
    vertex in 1/s)``.

    Per vertex ``ω² ≈ 2 Σ k_s / m`` and ``γ ≈ (2 Σ k_d + drag) / m`` over the springs at the
    vertex (exact for the highest mode of a uniform chain, an upper bound in the Gershgorin
    sense for a grid). Only free vertices count: pinned ones are not integrated.
    """
    n = model.n
    ks, kd = np.zeros(n), np.zeros(n)
    for s in model.springs:
        for col in (0, 1):
            ks += np.bincount(s.edges[:, col], s.ks, minlength=n)
            kd += np.bincount(s.edges[:, col], s.kd, minlength=n)
    for term in model.terms:
        if isinstance(term, AirDrag):
            kd += 0.5 * term.c
    w2 = 2.0 * ks / model.mass
    gamma = 2.0 * kd / model.mass
    free = model.free
    if not free.any() or not np.any(w2[free] > 0):
        return 0.0, 0.0
    i = np.flatnonzero(free)[np.argmax(w2[free])]
    return float(w2[i]), float(gamma[i])


PIN_SAMPLE = 200   # pinned vertices compared pairwise at most (the most moved, and evenly)


def pins_pulled_apart(model: ClothModel, t: float, max_strain: float):
    """Two pinned vertices farther apart at time ``t`` than ``1 + max_strain / 2`` times the
    shortest rest path between them along the mesh's edges, the farthest so, as ``(i, j,
    distance, path)``; None if there are none. The cloth between them must then stretch by
    half the monitor's limit on average whatever the step, and more where it is pulled: the
    pins' motion is to blame (as cloth that starts inside a collider is, where pushing it
    out alone strains it by half the limit)."""
    idx = np.asarray(model.pins.indices, np.int64)
    if len(idx) < 2:
        return None
    at = model.pins.positions(t)
    if len(idx) > PIN_SAMPLE:
        # the pins moved farthest from rest, and the others evenly (a pin dragged among
        # hundreds of fixed ones must be among those compared)
        moved = np.linalg.norm(at - model.mesh.rest[idx], axis=1)
        far = np.argsort(-moved, kind="stable")[:PIN_SAMPLE // 2]
        even = np.linspace(0, len(idx) - 1, PIN_SAMPLE - len(far)).astype(np.int64)
        chosen = np.unique(np.concatenate([far, even]))
        idx, at = idx[chosen], at[chosen]
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    # the triangles' edges and the quads' other diagonals: paths along them are at most
    # 8 % longer than the cloth's straight line on a grid (the triangle edges alone: √2)
    tri, q = model.mesh.triangles, model.mesh.quads
    pairs = [tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]
    if len(q):
        pairs += [q[:, [0, 2]], q[:, [1, 3]]]
    e = _unique_edges(np.concatenate(pairs))
    rest = model.mesh.rest
    length = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    graph = coo_matrix((length, (e[:, 0], e[:, 1])), shape=(model.n, model.n)).tocsr()
    path = dijkstra(graph, directed=False, indices=idx)[:, idx]
    d = np.linalg.norm(at[:, None] - at[None], axis=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(np.isfinite(path) & (path > 0), d / path, 0.0)
    a, b = np.unravel_index(np.argmax(ratio), ratio.shape)
    if ratio[a, b] <= 1.0 + 0.5 * max_strain:
        return None
    return int(idx[a]), int(idx[b]), float(d[a, b]), float(path[a, b])


class StabilityMonitor:
    """Checks a state after a step: finite numbers, structural strain below ``max_strain``,
    kinetic energy below ``½ M max_speed²``.

    Parameters
    ----------
    max_strain : dimensionless; 1.0 means a spring stretched to twice its rest length.
    max_speed : m/s; the kinetic-energy limit is that of the whole cloth moving this fast.
    """

    def __init__(self, model: ClothModel, max_strain: float = 1.0, max_speed: float = 100.0):
        self.model = model
        self.max_strain = float(max_strain)
        self.energy_limit = 0.5 * float(np.sum(model.mass)) * float(max_speed) ** 2

    def check(self, state: State, step: int, dt: float, integrator) -> None:
        model = self.model
        finite = bool(np.all(np.isfinite(state.x)) and np.all(np.isfinite(state.v)))
        strain = model.max_strain(state.x) if finite else float("nan")
        reason = None
        if not finite:
            reason = "nan"
        elif strain > self.max_strain:
            reason = "strain"
        elif model.kinetic_energy(state.v) > self.energy_limit:
            reason = "energy"
        if reason is None:
            return
        suggested, advice = integrator.suggest_step(dt)
        cause = None
        pulled = pins_pulled_apart(model, state.t, self.max_strain)
        if pulled is not None:
            # a smaller step cannot help: the cloth is stretched by where its pins are
            i, j, d, path = pulled
            suggested, cause = None, "pins"
            advice = (f"the pins pull the cloth apart: pinned vertices {i} and {j} are "
                      f"{d:.3g} m apart, {d / path:.3g}x the {path:.3g} m of cloth between "
                      f"them, so no step holds it; check the pins' motion")
        raise DivergenceError(step, state.t, reason, {
            "nan": "positions or velocities are not finite",
            "strain": f"strain {strain:.3g} beyond the limit {self.max_strain:.3g}",
            "energy": f"kinetic energy beyond {self.energy_limit:.3g} J",
        }[reason], strain, dt, suggested, advice, cause)


def fastest_frequency(model: ClothModel, x: np.ndarray, t: float = 0.0,
                      iterations: int = 200, start: np.ndarray | None = None,
                      rtol: float = 1e-4, min_iterations: int = 10) -> tuple[float, np.ndarray]:
    """The angular frequency ω_max (1/s) of the fastest mode of the free vertices at
    positions ``x`` (n, 3), and its shape (n, 3), by power iteration on ``M⁻¹ K`` without
    assembling ``K``: ``K u ≈ -(f(x + εu) - f(x - εu)) / 2ε`` at zero velocity, pinned rows
    held.

    The Rayleigh quotient converges to ω_max² from below; iterations stop once it changes by
    less than ``rtol`` relatively, after at least ``min_iterations`` (or after
    ``iterations``). ``start`` (a previous shape) makes a re-estimate after a frame converge
    in a few iterations. Explicit integrators are
    stable up to ``h ω_max = stability_extent`` (2 for Verlet, 2√2 for RK4).
    """
    free = model.free
    n = model.n
    u = np.array(start, np.float64) if start is not None else \
        np.random.default_rng(0).standard_normal((n, 3))
    u[~free] = 0.0
    if not free.any():
        return 0.0, u
    tri = model.mesh.triangles
    rest = model.mesh.rest
    scale = float(np.mean(np.linalg.norm(rest[tri[:, 0]] - rest[tri[:, 1]], axis=1)))
    zero = np.zeros_like(x)
    w2 = 0.0
    for k in range(int(iterations)):
        # M-weighted normalisation: the iteration runs on M^-1 K, symmetric in the M inner product
        norm = float(np.sqrt(np.sum(model.mass[:, None] * u * u)))
        if norm == 0.0:
            break
        u /= norm
        eps = 1e-6 * scale / max(float(np.max(np.abs(u))), 1e-300)
        ku = -(model.forces(x + eps * u, zero, t) - model.forces(x - eps * u, zero, t)) / (2 * eps)
        ku[~free] = 0.0
        w2_new = float(np.sum(u * ku))
        u = ku / model.mass[:, None]
        done = k + 1 >= min_iterations and w2 > 0 and abs(w2_new - w2) <= rtol * w2_new
        w2 = w2_new
        if done:
            break
    return float(np.sqrt(max(w2, 0.0))), u


def mode_damping(model: ClothModel, x: np.ndarray, v: np.ndarray, t: float, mode: np.ndarray,
                 omega: float) -> float:
    """The damping ratio ζ of a mode (n, 3) of angular frequency ``omega`` at positions
    ``x`` and velocities ``v``: ``ζ = uᵀ C u / 2ω`` with ``u`` the mode M-normalised and
    ``C u ≈ -(f(x, v + εu) - f(x, v - εu)) / 2ε`` (every velocity-dependent force: the
    springs' dampers, air drag), pinned rows held; 0 for an undamped mode."""
    u = np.array(mode, np.float64)
    u[~model.free] = 0.0
    norm = float(np.sqrt(np.sum(model.mass[:, None] * u * u)))
    if norm == 0.0 or not omega > 0:
        return 0.0
    u /= norm
    speed = max(float(np.max(np.abs(v))), 1.0)
    eps = 1e-6 * speed / max(float(np.max(np.abs(u))), 1e-300)
    cu = -(model.forces(x, v + eps * u, t) - model.forces(x, v - eps * u, t)) / (2 * eps)
    cu[~model.free] = 0.0
    return max(float(np.sum(u * cu)) / (2.0 * omega), 0.0)


def damped_extent(zeta: float) -> float:
    """The stable ``h ω`` of leapfrog (the dampers half a step behind) and central
    differences on ``ẍ = -ω² x - 2ζω ẋ``, as a fraction of the undamped 2:
    ``√(1 + ζ²) - ζ`` (Schur–Cohn on ``z² - (2 - 2ζhω - h²ω²) z + 1 - 2ζhω``)."""
    return float(np.sqrt(1.0 + zeta * zeta) - zeta)
