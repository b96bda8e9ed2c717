"""The integrator studies (pipeline.checks.accuracy, pipeline.checks.stability): observed
orders, the reference solver, the stability classifier and the extreme inputs. Small systems
only: the file runs in well under a minute."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.checks.accuracy import (
    ACCURACY_CONFIG,
    ODE_OPTIONS,
    accuracy_study,
    fit_order,
    reference_solution,
    study_config,
    work_precision,
)
from pipeline.checks.stability import DIVERGED, STABILITY_CONFIG, STABLE, stability_study
from pipeline.checks.study_runs import integrator_options, run_integrator
from pipeline.cli import main
from pipeline.config import load_config
from solvers.forces import Gravity, SpringSet
from solvers.integrators import INTEGRATORS
from solvers.mesh import TriMesh
from solvers.model import ClothModel, PinGroup, Pins

ROOT = Path(__file__).resolve().parents[1]
G = np.array([0.0, 0.0, -9.81])


def hanging_chain(n: int = 4, l0: float = 0.1, m: float = 0.01, k: float = 10.0):
    """A vertical chain of ``n`` vertices, the top one pinned, springs ``k`` N/m, no damping.

    Started at half its static stretch (spring s carries the weight of the vertices below it,
    ``Δl_s = (n - 1 - s) m g / k``) with a sideways velocity, so it bobs and swings with every
    spring in tension: the definite-part Jacobian the implicit methods use is then the exact
    one, and every method shows its textbook order. Out of equilibrium at t = 0 on purpose:
    from equilibrium (a = 0) symplectic Euler's O(h) start-up error vanishes and its positions
    look second order. The triangles only satisfy TriMesh.
    """
    stretch = 0.5 * np.array([(n - 1 - s) * m * 9.81 / k for s in range(n - 1)])
    z = 1.0 - np.concatenate([[0.0], np.cumsum(l0 + stretch)])
    rest = np.stack([np.zeros(n), np.zeros(n), 1.0 - l0 * np.arange(n)], axis=1)
    x0 = rest.copy()
    x0[:, 2] = z
    edges = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    tris = np.stack([np.arange(n - 2), np.arange(1, n - 1), np.arange(2, n)], axis=1)
    mass = np.full(n, m)
    terms = (SpringSet("structural", edges, l0, k, 0.0, n), Gravity(mass, G))
    model = ClothModel(TriMesh(rest, tris), mass, terms, Pins(rest, [PinGroup([0])]))
    v0 = np.zeros((n, 3))
    v0[1:, 0] = np.linspace(0.1, 0.3, n - 1)   # m/s
    return model, x0, v0


# one set for every method: each takes the options it declares (work_precision)
OPTIONS = {"linear_solver": "direct", "tolerance": 1e-12, "newton_tolerance": 1e-12,
           "max_newton_iterations": 50, "strain_limit": 0.0, "iterations": 300,
           "min_relative_decrease": 1e-12}


@pytest.fixture(scope="module")
def chain_reference():
    model, x0, v0 = hanging_chain()
    return model, x0, v0, reference_solution(model, 0.25, x0, v0)


def test_reference_agrees_with_rk4_at_a_tiny_step(chain_reference):
    # rk4's global error ~ C h^4: at h = 1/4000 s it is far below 1e-8 m on this slow chain
    model, x0, v0, x_ref = chain_reference
    run = run_integrator(model, "rk4", {}, 1 / 4000, 1000, None, x0, v0)
    assert np.max(np.linalg.norm(run.x - x_ref, axis=1)) < 1e-8


@pytest.mark.parametrize("name", sorted(INTEGRATORS))
def test_observed_order_matches_declared(name, chain_reference):
    # 0.25 s at 24 fps; steps halving from 1/384 s: every method is in its asymptotic range
    # and above the reference's noise floor (rk4 from a coarser ladder)
    model, x0, v0, x_ref = chain_reference
    subs = (4, 8, 16) if INTEGRATORS[name].order >= 4 else (16, 32, 64)
    rows = work_precision(model, 24.0, 6, [name], OPTIONS, subs, repeat=1, x_ref=x_ref,
                          x0=x0, v0=v0)
    assert all(r.ok for r in rows), [r.diverged for r in rows]
    order = fit_order([r.dt for r in rows], [r.rms_error for r in rows])
    # the chain is undamped: a method whose dampers lower its order shows its undamped one
    declared = getattr(INTEGRATORS[name], "undamped_order", INTEGRATORS[name].order)
    assert abs(order - declared) < 0.2, (name, order, [r.rms_error for r in rows])


def test_study_options_apply_to_the_methods_that_take_them():
    # stability.yaml: {name: implicit_euler_newton, max_newton_iterations: 8}: Newton capped,
    # every other option each method's default (strain limit 0.1 on the linearized methods)
    cfg = load_config(STABILITY_CONFIG)
    assert integrator_options(cfg, "implicit_euler_newton") == {"max_newton_iterations": 8}
    assert integrator_options(cfg, "backward_euler") == {} == integrator_options(cfg, "rk4")
    cfg = load_config(STABILITY_CONFIG, ["integrator.strain_limit=0.05"])
    assert integrator_options(cfg, "projective") == {"strain_limit": 0.05}
    assert integrator_options(cfg, "bdf2", **ODE_OPTIONS) == {"strain_limit": 0.0}


def test_accuracy_study_switches_the_strain_limit_off():
    cfg = study_config(ROOT / ACCURACY_CONFIG, frames=1)
    res = accuracy_study(cfg, ["rk4", "backward_euler"], substeps=(1,), repeat=1)
    assert res.notes == ("integrator.strain_limit switched off (0) for backward_euler: the "
                         "projection is not part of the ODE",)
    assert accuracy_study(cfg, ["rk4"], substeps=(1,), repeat=1).notes == ()


@pytest.fixture(scope="module")
def stiff_sweep():
    # the known cases: a 1e7 N/m sheet at 1/24 s, explicit Euler vs backward Euler
    return stability_study(ROOT / STABILITY_CONFIG,
                           integrators=["explicit_euler", "backward_euler"],
                           stiffness=(1e7,), steps=(1 / 24,), horizon=0.5, cases=())


def test_classifier_flags_explicit_euler_on_a_stiff_sheet(stiff_sweep):
    row = next(r for r in stiff_sweep if r.integrator == "explicit_euler")
    assert row.status == DIVERGED and row.step is not None and row.step < 12


def test_classifier_passes_backward_euler_on_a_stiff_sheet():
    rows = stability_study(ROOT / STABILITY_CONFIG,
                           integrators=["implicit_euler_newton", "backward_euler"],
                           stiffness=(1e5,), steps=(1 / 24,), horizon=0.5, cases=())
    assert [r.status for r in rows] == [STABLE, STABLE], [r.detail for r in rows]


def test_extreme_inputs_give_a_classification_never_a_crash(tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["study", "stability", "--quick", "--out", str(tmp_path),
                               "--project", str(ROOT),
                               "--integrators", "symplectic_euler,backward_euler",
                               "--set", "garments.0.grid.resolution=[7,7]"])
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader(open(tmp_path / "stability.csv")))
    cases = {r["case"] for r in rows}
    assert {"hurricane wind", "very light", "very heavy", "degenerate: collapsed row",
            "degenerate: sliver", "degenerate: OBJ", "crumpled", "fast start",
            "pins pulled 3x"} <= cases
    allowed = ("stable", "diverged", "energy growth", "strain beyond limit", "rejected: ")
    for r in rows:
        assert r["status"].startswith(allowed), r
        for value in r.values():
            assert "nan" not in value.lower().split() and value.lower() != "nan", r
    obj = [r for r in rows if r["case"] == "degenerate: OBJ"]
    assert all("zero-area" in r["status"] for r in obj)
    collapsed = [r for r in rows if r["case"] == "degenerate: collapsed row"]
    assert all("zero rest length" in r["status"] for r in collapsed)
    md = (tmp_path / "stability.md").read_text()
    assert "nan" not in md.lower().replace("nanos", "")
    assert (tmp_path / "stability_backward_euler.png").stat().st_size > 1000


def test_accuracy_cli_writes_table_and_figure(tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["study", "accuracy", "--out", str(tmp_path), "--frames", "6",
                               "--project", str(ROOT),
                               "--integrators", "explicit_euler,rk4", "--substeps", "1,8,16",
                               "--repeat", "1"])
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader(open(tmp_path / "accuracy.csv")))
    assert len(rows) == 6
    first = next(r for r in rows if r["integrator"] == "explicit_euler" and r["substeps"] == "1")
    assert first["status"].startswith("diverged") and first["rms_error_m"] == ""
    ok = [r for r in rows if r["status"] == "ok"]
    assert ok and all(math.isfinite(float(r["rms_error_m"])) for r in ok)
    assert "nan" not in (tmp_path / "accuracy.md").read_text().lower()
    assert (tmp_path / "accuracy.png").stat().st_size > 1000


def test_pins_pulled_3x_reach_3x_at_the_end_of_any_horizon():
    """The extreme case "pins pulled 3x" pulls the corners apart over the study's horizon:
    3x their rest distance at its end (at a fixed 0.5 s, --quick's 0.1 s run ended at
    1.21x)."""
    from pipeline.checks.stability import extreme_cases
    from pipeline.config import load_config
    from pipeline.scene.build import build_scene

    path = ROOT / "configs" / "studies" / "stability.yaml"
    for horizon in (0.1, 0.5):
        (case,) = [c for c in extreme_cases(load_config(path), horizon)
                   if c.name == "pins pulled 3x"]
        pins = build_scene(load_config(path, list(case.overrides)), str(path)).model.pins
        a, b = pins.positions(horizon)[:2]
        a0, b0 = pins.rest[:2]
        assert np.linalg.norm(a - b) == pytest.approx(3.0 * np.linalg.norm(a0 - b0), rel=1e-9)
        assert f"{horizon:g} s" in case.description
