"""The solver state a checkpoint carries: ``Integrator.get_state`` / ``set_state`` and the
force terms' ``get_state`` / ``set_state``.

A run interrupted after k steps and continued by a fresh integrator on a freshly built model,
with the saved integrator and term states restored, must give exactly (bit for bit) the states
and work counters of the run that was never interrupted. Every registered integrator is checked
on a pinned spring sheet; the implicit ones use CG, whose warm start is part of the state, and
the stepping never rebuilds the state, so BDF2's history crosses the checkpoint. Bending
plasticity (rest angles that creep) is checked on a continuum sheet.
"""

from __future__ import annotations

import numpy as np
import pytest
from models import G, perturbed, sheet

from solvers.fem import continuum_terms
from solvers.forces import Gravity
from solvers.integrators import INTEGRATORS, ImplicitIntegrator, make_integrator
from solvers.mesh import grid, lumped_masses
from solvers.model import ClothModel, PinGroup, Pins

H = 1.0 / 96.0
STEPS, CUT = 12, 5


def spring_model():
    return sheet(res=5, k=1000.0, kd=0.01, gravity=G, pins=[PinGroup([0, 4])])


def plastic_model():
    """A continuum sheet with plastic bending (yield 0.01 rad, rate 50/s), pinned at two
    corners: its folds exceed the yield within the first steps."""
    mesh = grid((1.0, 1.0), (5, 5))
    mass = lumped_masses(mesh, 0.1)
    terms = continuum_terms(mesh, warp=500.0, weft=500.0, shear=50.0, bend=1e-3,
                            damping=0.002, yield_angle=0.01, plastic_rate=50.0)
    return ClothModel(mesh, mass, (*terms, Gravity(mass, G)), Pins(mesh.rest, [PinGroup([0, 4])]))


def options(name):
    return {"linear_solver": "cg", "tolerance": 1e-8} \
        if issubclass(INTEGRATORS[name], ImplicitIntegrator) else {}


def run_with_checkpoint(make_model, name):
    """The states of STEPS steps uninterrupted, and of CUT steps, a checkpoint, and the rest
    by a fresh integrator on a fresh model; both runs' counters; the saved integrator state."""
    model = make_model()
    integ = make_integrator(name, model, **options(name))
    state = perturbed(model)
    whole = []
    for _ in range(STEPS):
        state = integ.step(state, H)
        whole.append(state)

    model = make_model()
    integ = make_integrator(name, model, **options(name))
    state = perturbed(model)
    for _ in range(CUT):
        state = integ.step(state, H)
    saved = integ.get_state(state)
    terms = [t.get_state() for t in model.terms]
    x, v, t = state.x.copy(), state.v.copy(), state.t

    model = make_model()
    fresh = make_integrator(name, model, **options(name))
    state = type(state)(x, v, t)
    fresh.set_state(saved, state)
    for term, s in zip(model.terms, terms, strict=True):
        term.set_state(s)
    resumed = []
    for _ in range(STEPS - CUT):
        state = fresh.step(state, H)
        resumed.append(state)
    return whole, resumed, integ.counters(), fresh.counters(), saved


@pytest.mark.parametrize("name", sorted(INTEGRATORS))
def test_resumed_integrator_repeats_the_uninterrupted_run(name):
    whole, resumed, _, counters, saved = run_with_checkpoint(spring_model, name)
    for a, b in zip(whole[CUT:], resumed, strict=True):
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.v, b.v)
        assert a.t == b.t
    model = spring_model()
    reference = make_integrator(name, model, **options(name))
    state = perturbed(model)
    for _ in range(STEPS):
        state = reference.step(state, H)
    assert counters == reference.counters()
    for value in saved.values():
        assert isinstance(value, (int, float, np.ndarray)), type(value)
        if isinstance(value, np.ndarray):
            assert value.dtype != object


def test_bdf2_history_crosses_the_checkpoint():
    """The saved state says the next step is a BDF2 step; without the history (a fresh
    integrator given only x, v, t) the continuation differs."""
    whole, resumed, _, _, saved = run_with_checkpoint(spring_model, "bdf2")
    assert saved["history"] == 1 and saved["prev_x"].shape == (25, 3)
    model = spring_model()
    bare = make_integrator("bdf2", model, **options("bdf2"))
    start = whole[CUT - 1]
    after = bare.step(type(start)(start.x.copy(), start.v.copy(), start.t), H)
    np.testing.assert_array_equal(resumed[0].x, whole[CUT].x)
    assert not np.array_equal(after.x, whole[CUT].x)


def test_bdf2_history_follows_its_own_arrays():
    """A frame-end state rebuilt with the exact frame time (the shot runner's) holds the
    integrator's own arrays and keeps the history; a state made from copies is not one this
    integrator produced, is saved without history, and its next step is backward Euler."""
    model = spring_model()
    integ = make_integrator("bdf2", model)
    state = integ.step(integ.step(perturbed(model), H), H)
    rebuilt = type(state)(state.x, state.v, 2 * H)
    assert integ.get_state(rebuilt)["history"] == 1
    copied = type(state)(state.x.copy(), state.v.copy(), state.t)
    assert integ.get_state(copied)["history"] == 0


@pytest.mark.parametrize("name", ["backward_euler", "bdf2"])
def test_plastic_rest_angles_cross_the_checkpoint(name):
    whole, resumed, _, _, _ = run_with_checkpoint(plastic_model, name)
    for a, b in zip(whole[CUT:], resumed, strict=True):
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.v, b.v)
    # the rest angles did creep by the checkpoint (from 0, the flat rest shape)
    model = plastic_model()
    integ = make_integrator(name, model, **options(name))
    state = perturbed(model)
    for _ in range(CUT):
        state = integ.step(state, H)
    hinge = next(t for t in model.terms if t.plastic)
    assert np.abs(hinge.get_state()["rest_angle"]).max() > 0


def test_wrong_state_keys_are_refused():
    model = spring_model()
    integ = make_integrator("backward_euler", model)
    state = perturbed(model)
    saved = integ.get_state(state)
    other = make_integrator("symplectic_euler", spring_model())
    with pytest.raises(ValueError, match="warm_start"):
        other.set_state(saved, state)
