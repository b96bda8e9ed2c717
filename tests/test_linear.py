"""Linear solvers on the implicit system: accuracy to their tolerance, honest reporting of a
capped solve, and symbolic work done once per pattern."""

from __future__ import annotations

import numpy as np
import pytest
from models import G, perturbed, run, sheet, tight

from solvers.assembly import SystemAssembler
from solvers.integrators import make_integrator
from solvers.linear import (
    LINEAR_SOLVERS,
    CGSolver,
    DirectSolver,
    make_linear_solver,
    pardiso_available,
)
from solvers.model import PinGroup

HAVE_PARDISO = pardiso_available()
SOLVERS = [pytest.param(name, marks=pytest.mark.skipif(
    name == "pardiso" and not HAVE_PARDISO, reason="pypardiso / MKL not installed"))
    for name in LINEAR_SOLVERS]


def system(seed=0, h=1 / 24, k=1000.0):
    """The reduced implicit matrix A = (M - h D - h² K)_FF of a pinned 6×6 sheet, a
    right-hand side, and the assembler."""
    model = sheet(res=6, k=k, kd=0.1, gravity=G, drag=0.3, pins=[PinGroup([0, 5])])
    s = perturbed(model, dx=0.02, dv=0.2, seed=seed)
    asm = SystemAssembler(model)
    K, D = asm.jacobians(s.x, s.v, 0.0)
    A = asm.reduced(asm.system(K, D, h, h * h))
    b = np.random.default_rng(seed).standard_normal(A.shape[0])
    return A, b, asm


@pytest.mark.parametrize("name", SOLVERS)
def test_solves_spd_system_to_tolerance(name):
    A, b, asm = system()
    tol = 1e-8
    solver = make_linear_solver(name, tolerance=tol, max_iterations=5000)
    x = solver.solve(A, b, pattern=asm.pattern_id)
    res = np.linalg.norm(A @ x - b) / np.linalg.norm(b)
    assert solver.info.converged and solver.info.residual == pytest.approx(res, rel=1e-6)
    assert res <= tol  # |A x - b| <= tol |b|
    # forward error <= cond(A) × residual
    x_ref = np.linalg.solve(A.toarray(), b)
    cond = np.linalg.cond(A.toarray())
    assert np.linalg.norm(x - x_ref) <= 2 * cond * max(res, 1e-16) * np.linalg.norm(x_ref)
    assert solver.n_solves == 1 and solver.n_failed == 0 and solver.n_symbolic == 1
    if name != "cg":
        assert res < 1e-12  # direct methods: round-off, far below the tolerance


def test_cg_reports_iterations_and_a_capped_solve():
    A, b, asm = system()
    cg = CGSolver(tolerance=1e-10, max_iterations=10_000)
    x = cg.solve(A, b, pattern=asm.pattern_id)
    n_it = cg.info.iterations
    assert cg.info.converged and 1 < n_it < 10_000 and cg.total_iterations == n_it
    # warm-started from its own answer it has nothing left to do
    cg.solve(A, b, x0=x, pattern=asm.pattern_id)
    assert cg.info.iterations == 0 and cg.info.converged
    # capped well below what it needs: kept, flagged, counted
    capped = CGSolver(tolerance=1e-10, max_iterations=3)
    y = capped.solve(A, b, pattern=asm.pattern_id)
    assert capped.info.iterations == 3 and not capped.info.converged
    assert capped.n_failed == 1 and capped.info.residual > 1e-10
    assert np.linalg.norm(A @ y - b) / np.linalg.norm(b) == pytest.approx(capped.info.residual)
    capped.solve(A, b, pattern=asm.pattern_id)
    assert capped.n_failed == 2 and capped.n_solves == 2


def test_direct_solver_reports_a_single_pass():
    A, b, asm = system()
    solver = DirectSolver()
    x = solver.solve(A, b, pattern=asm.pattern_id)
    assert solver.info.converged and solver.info.iterations == 1
    assert np.allclose(A @ x, b, rtol=0, atol=1e-12 * np.abs(b).max())


@pytest.mark.parametrize("name", SOLVERS)
def test_symbolic_work_reused_across_values(name):
    """Same pattern, new values: still correct, and the analysis is not redone."""
    A1, b, asm = system(seed=0)
    model = asm.model
    s = perturbed(model, dx=0.05, dv=0.5, seed=9)
    K, D = asm.jacobians(s.x, s.v, 0.0)
    A2 = asm.reduced(asm.system(K, D, 0.01, 1e-4))
    solver = make_linear_solver(name, tolerance=1e-10, max_iterations=5000)
    for A in (A1, A2, A1):
        x = solver.solve(A, b, pattern=asm.pattern_id)
        assert np.linalg.norm(A @ x - b) <= 1e-10 * np.linalg.norm(b)
    assert solver.n_symbolic == 1
    # another pattern (another assembler) is analysed afresh
    A3, b3, asm3 = system(seed=1)
    asm3 = SystemAssembler(asm3.model)
    solver.solve(A3, b3, pattern=asm3.pattern_id)
    assert solver.n_symbolic == 2


@pytest.mark.parametrize("solver", [pytest.param("pardiso", marks=pytest.mark.skipif(
    not HAVE_PARDISO, reason="pypardiso / MKL not installed")), "cg"])
@pytest.mark.parametrize("method", ["backward_euler", "bdf2", "implicit_euler_newton"])
def test_pattern_analysed_once_per_shot(solver, method):
    model = sheet(res=6, k=1000.0, kd=0.1, gravity=G, pins=[PinGroup([0, 5])])
    integ = make_integrator(method, model, linear_solver=solver, tolerance=1e-8)
    run(integ, model.initial_state(), 1 / 120, 6)
    assert integ.solver.n_symbolic == 1  # one analysis for the whole shot
    assert integ.solver.n_solves == integ.n_linear_solves >= 6
    assert integ.assembler.n_assemblies >= 6


def test_make_linear_solver():
    auto = make_linear_solver("auto")
    assert auto.name == ("pardiso" if HAVE_PARDISO else "direct")
    s = make_linear_solver("cg", tolerance=1e-3, max_iterations=7)
    assert (s.tolerance, s.max_iterations) == (1e-3, 7)
    with pytest.raises(ValueError, match="unknown linear solver"):
        make_linear_solver("umfpack")


def test_empty_system():
    import scipy.sparse as sp

    for name in LINEAR_SOLVERS:
        if name == "pardiso" and not HAVE_PARDISO:
            continue
        x = make_linear_solver(name).solve(sp.csr_matrix((0, 0)), np.zeros(0))
        assert x.shape == (0,)


def test_tight_options_use_direct():
    integ = make_integrator("backward_euler", sheet(res=3), **tight("backward_euler"))
    assert isinstance(integ.solver, DirectSolver)
