"""Pins: prescribed vertices land exactly on their targets for every integrator, fixed and
moving, and a moving pin drives the free vertices as the closed form says."""

from __future__ import annotations

import numpy as np
import pytest
from models import G, damped_oscillator, perturbed, run, sheet, tight

from solvers.forces import SpringSet
from solvers.integrators import INTEGRATORS, make_integrator
from solvers.mesh import TriMesh
from solvers.model import ClothModel, PinGroup, Pins
from solvers.monitor import stiffness_bounds

NAMES = sorted(INTEGRATORS)
OMEGA, AMP = 5.0, 0.05  # rad/s, m: the sinusoidal pin motion


def linear(t):
    return np.array([0.2, -0.1, 0.05]) * t  # m


def sinusoid(t):
    return np.array([0.0, 0.0, AMP * np.sin(OMEGA * t)])


def sinusoid_velocity(t):
    return np.array([0.0, 0.0, AMP * OMEGA * np.cos(OMEGA * t)])


def moving_pins_sheet():
    """A 5×5 sheet under gravity: corner 0 fixed, corner 4 moving linearly (velocity by the
    pins' own central difference), corners 20 and 24 moving sinusoidally (velocity given)."""
    return sheet(res=5, k=300.0, kd=0.2, gravity=G, pins=[
        PinGroup([0]), PinGroup([4], linear), PinGroup([20, 24], sinusoid, sinusoid_velocity)])


@pytest.mark.parametrize("name", NAMES)
def test_pins_exact_after_every_step(name):
    model = moving_pins_sheet()
    integ = make_integrator(name, model, **tight(name))
    pins = model.pins
    idx = pins.indices
    s = model.initial_state()
    h = 0.004
    checked = []

    def check(st):
        # pinned rows are the prescribed positions and velocities at the step's time, bit
        # for bit
        np.testing.assert_array_equal(st.x[idx], pins.positions(st.t))
        np.testing.assert_array_equal(st.v[idx], pins.velocities(st.t))
        checked.append(st.t)

    s = run(integ, s, h, 25, check)
    assert len(checked) == 25
    # the pins moved as prescribed: x_p = rest + motion(t)
    np.testing.assert_allclose(s.x[4], model.mesh.rest[4] + linear(s.t), rtol=0, atol=1e-15)
    np.testing.assert_allclose(s.x[20, 2], AMP * np.sin(OMEGA * s.t), rtol=0, atol=1e-15)
    assert np.all(np.isfinite(s.x))


@pytest.mark.parametrize("name", [n for n in NAMES if INTEGRATORS[n].implicit])
def test_implicit_solve_lands_the_pins(name):
    """Pins are eliminated from implicit solves with the velocity that lands them, so the
    solve's own result (before the pins are overwritten) already has them on target."""
    model = moving_pins_sheet()
    integ = make_integrator(name, model, **tight(name))
    s = perturbed(model, dx=0.01, dv=0.1)
    h = 0.01
    for _ in range(3):  # covers bdf2's backward-Euler start and its two-step formula
        raw = integ._step_impl(s, h)
        idx = model.pins.indices
        np.testing.assert_allclose(raw.x[idx], model.pins.positions(s.t + h), rtol=0,
                                   atol=1e-13)
        s = integ.step(s, h)


@pytest.mark.parametrize("name", NAMES)
def test_rigid_translation_with_moving_pins(name):
    """A sheet moving at V with two pins prescribed to move at V: every spring stays at rest
    length, so every vertex follows x0 + V t, whatever the integrator."""
    V = np.array([0.3, -0.2, 0.1])
    model = sheet(res=4, k=500.0, kd=0.5, pins=[
        PinGroup([0, 3], lambda t: V * t, lambda t: V)])
    s0 = model.initial_state(v=np.tile(V, (model.n, 1)))
    h, n = 0.2 / np.sqrt(stiffness_bounds(model)[0]), 20  # stable for the explicit methods:
    # the forces are zero only up to round-off, which an unstable step would amplify
    s = run(make_integrator(name, model, **tight(name)), s0, h, n)
    t = n * h
    np.testing.assert_allclose(s.x, model.mesh.rest + V * t, rtol=0, atol=1e-12)  # x0 + V t
    np.testing.assert_allclose(s.v, np.tile(V, (model.n, 1)), rtol=0, atol=1e-10)


# ---------------------------------------------------- base-excited oscillator

M1, K1, C1, L0, U0 = 1.0, 100.0, 2.0, 1.0, 0.1  # kg, N/m, N·s/m, m, m
W0 = np.sqrt(K1 / M1)


def base_excited(t):
    """Closed form of ``m y'' = -k (y - X0) - c (y' - X0')`` with ``X0 = A sin Ωt`` (the pin),
    ``y = X1 - l0``, ``y(0) = u0``, ``y'(0) = 0``: the steady state
    ``y_p = Im[H A e^{iΩt}]``, ``H = (k + i c Ω) / (k - m Ω² + i c Ω)``, plus the damped
    oscillator carrying the rest of the initial conditions."""
    H = (K1 + 1j * C1 * OMEGA) / (K1 - M1 * OMEGA**2 + 1j * C1 * OMEGA)
    yp, dyp = (np.imag(H * AMP * np.exp(1j * OMEGA * t)),
               np.imag(1j * OMEGA * H * AMP * np.exp(1j * OMEGA * t)))
    yp0, dyp0 = np.imag(H * AMP), np.imag(1j * OMEGA * H * AMP)
    yh, dyh = damped_oscillator(t, U0 - yp0, 0.0 - dyp0, M1, K1, C1)
    return yp + yh, dyp + dyh


def base_excited_model():
    """Vertex 0 pinned, moving A sin Ωt along x; vertex 1 on a spring along x."""
    rest = np.array([[0.0, 0.0, 0.0], [L0, 0.0, 0.0]])
    mesh = TriMesh(rest, np.array([[0, 1, 1]]))  # degenerate: TriMesh wants a triangle
    spring = SpringSet("structural", [[0, 1]], [L0], K1, C1, 2)
    pin = PinGroup([0], lambda t: np.array([AMP * np.sin(OMEGA * t), 0.0, 0.0]),
                   lambda t: np.array([AMP * OMEGA * np.cos(OMEGA * t), 0.0, 0.0]))
    return ClothModel(mesh, np.array([M1, M1]), (spring,), Pins(rest, [pin]))


def base_excited_error(name, h, T=1.0):
    model = base_excited_model()
    x = model.mesh.rest.copy()
    x[1, 0] += U0
    s = run(make_integrator(name, model, **tight(name)), model.initial_state(x=x), h, round(T / h))
    y, dy = base_excited(T)
    return abs(s.x[1, 0] - L0 - y) + abs(s.v[1, 0] - dy) / W0


def test_base_excited_closed_form_is_consistent():
    # the closed form satisfies its ODE and initial conditions (central differences)
    t, e = np.linspace(0.1, 2.0, 7), 1e-4
    y, dy = base_excited(t)
    ddy = (base_excited(t + e)[1] - base_excited(t - e)[1]) / (2 * e)
    x0, dx0 = AMP * np.sin(OMEGA * t), AMP * OMEGA * np.cos(OMEGA * t)
    np.testing.assert_allclose(M1 * ddy, -K1 * (y - x0) - C1 * (dy - dx0), rtol=0, atol=1e-5)
    y0, dy0 = base_excited(0.0)
    assert y0 == pytest.approx(U0, abs=1e-15) and dy0 == pytest.approx(0.0, abs=1e-14)


@pytest.mark.parametrize("name", NAMES)
def test_moving_pin_drives_at_declared_order(name):
    """The pinned base's motion reaches the mass with the method's full order: the log-log
    slope of the error over three halvings of h is within 0.15 of ``order``."""
    order = INTEGRATORS[name].order
    h0 = 0.05 * 2.0 ** (min(order, 3) - 1) / W0  # ω0 h0 = 0.05, 0.1, 0.2: asymptotic range
    hs = h0 / 2.0 ** np.arange(4)
    errs = [base_excited_error(name, h) for h in hs]
    slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert abs(slope - order) < 0.15, (slope, errs)


# ------------------------------------------------------------------- Pins unit

def test_pin_velocities_and_accelerations():
    rest = np.zeros((3, 3))
    pins = Pins(rest, [PinGroup([0]), PinGroup([2], linear), PinGroup([1], sinusoid)])
    t = 0.3
    np.testing.assert_array_equal(pins.indices, [0, 2, 1])
    np.testing.assert_allclose(pins.positions(t), [[0, 0, 0], linear(t), sinusoid(t)],
                               rtol=0, atol=1e-15)
    v = pins.velocities(t)
    assert np.all(v[0] == 0.0)
    # central difference with a 1e-6 s step: exact for linear motion up to round-off
    # (~1e-16 / 1e-6), O(Ω³ A ε²) for the sinusoid
    np.testing.assert_allclose(v[1], [0.2, -0.1, 0.05], rtol=0, atol=1e-9)
    np.testing.assert_allclose(v[2], sinusoid_velocity(t), rtol=0, atol=1e-8)
    a = pins.accelerations(t)
    # -Ω² A sin Ωt, by a 1e-4 s difference of the differenced velocity (round-off ~1e-6)
    np.testing.assert_allclose(a[2, 2], -OMEGA**2 * AMP * np.sin(OMEGA * t), atol=1e-5)
    np.testing.assert_allclose(a[:2], 0.0, atol=1e-5)


def test_pins_validation():
    rest = np.zeros((4, 3))
    with pytest.raises(ValueError, match="more than one"):
        Pins(rest, [PinGroup([0, 1]), PinGroup([1])])
    with pytest.raises(ValueError, match="outside"):
        Pins(rest, [PinGroup([4])])
    model = sheet(res=3, pins=[PinGroup([0, 2])])
    assert list(np.flatnonzero(~model.free)) == [0, 2]
