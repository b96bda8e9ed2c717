"""The assembled implicit matrix against the dense sum of the terms' blocks."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
from models import G, dense_terms, perturbed, sheet

from solvers.assembly import SystemAssembler
from solvers.model import PinGroup

_HAS_COMPILED = "compiled" in inspect.signature(SystemAssembler).parameters


def _compiled_variants():
    variants = [None]
    if _HAS_COMPILED:
        from solvers.kernels import HAVE_NUMBA

        variants = [False] + ([True] if HAVE_NUMBA else [])
    return variants


def make_assembler(model, compiled):
    return SystemAssembler(model) if compiled is None else SystemAssembler(model, compiled)


def full_model():
    """Every term with a Jacobian (springs with damping, drag, wind) plus gravity and pins."""
    return sheet(res=5, k=800.0, kd=0.5, gravity=G, drag=0.4,
                 wind=lambda t: np.array([1.0, 0.5, 2.0 * t]), wind_coefficient=0.9,
                 pins=[PinGroup([0, 4])])


@pytest.mark.parametrize("compiled", _compiled_variants())
def test_system_equals_dense_sum_and_is_spd(compiled):
    model = full_model()
    s = perturbed(model, dx=0.05, dv=0.5)
    asm = make_assembler(model, compiled)
    h, t = 1.0 / 48, 0.3
    K, D = asm.jacobians(s.x, s.v, t)
    K_dense, D_dense = dense_terms(model, s.x, s.v, t)
    scale = np.max(np.abs(K_dense))
    np.testing.assert_allclose(asm.full(K).toarray(), K_dense, rtol=0, atol=1e-13 * scale)
    np.testing.assert_allclose(asm.full(D).toarray(), D_dense, rtol=0,
                               atol=1e-13 * np.max(np.abs(D_dense)))
    # A = M - h D - h² K, M = diag(m ⊗ 1₃)
    A_dense = np.diag(np.repeat(model.mass, 3)) - h * D_dense - h * h * K_dense
    A = asm.system(K, D, h, h * h)
    np.testing.assert_allclose(asm.full(A).toarray(), A_dense, rtol=0,
                               atol=1e-13 * np.max(np.abs(A_dense)))
    # the reduced matrix is the free-free block, symmetric positive definite
    free = np.repeat(model.free, 3)
    A_ff = asm.reduced(A).toarray()
    np.testing.assert_allclose(A_ff, A_dense[free][:, free], rtol=0,
                               atol=1e-13 * np.max(np.abs(A_dense)))
    assert asm.n_free == 3 * (model.n - 2)
    assert np.max(np.abs(A_ff - A_ff.T)) <= 1e-14 * np.max(np.abs(A_ff))
    np.linalg.cholesky(A_ff)  # raises unless positive definite
    assert np.linalg.eigvalsh(A_ff).min() > 0


@pytest.mark.parametrize("compiled", _compiled_variants())
def test_pattern_is_fixed_across_assemblies(compiled):
    model = full_model()
    asm = make_assembler(model, compiled)
    shapes = []
    for seed in range(3):
        s = perturbed(model, dx=0.05, dv=0.5, seed=seed)
        K, D = asm.jacobians(s.x, s.v, 0.0)
        assert len(K) == len(D) == asm.nnz
        R = asm.reduced(asm.system(K, D, 0.02, 0.0004))
        shapes.append((R.indptr.copy(), R.indices.copy()))
    assert asm.n_assemblies == 3
    for indptr, indices in shapes[1:]:
        np.testing.assert_array_equal(indptr, shapes[0][0])
        np.testing.assert_array_equal(indices, shapes[0][1])


def test_gravity_only_system_is_the_mass_matrix():
    model = sheet(res=3, sets=(), gravity=G)
    asm = SystemAssembler(model)
    K, D = asm.jacobians(model.mesh.rest, np.zeros((model.n, 3)), 0.0)
    assert K is None and D is None
    A = asm.full(asm.system(K, D, 0.1, 0.01)).toarray()
    np.testing.assert_array_equal(A, np.diag(np.repeat(model.mass, 3)))  # A = M


@pytest.mark.skipif(not (_HAS_COMPILED and True in _compiled_variants()),
                    reason="numba kernel not available")
def test_compiled_assembly_matches_numpy_oracle():
    model = full_model()
    s = perturbed(model, dx=0.05, dv=0.5)
    Kn, Dn = SystemAssembler(model, False).jacobians(s.x, s.v, 0.1)
    Kc, Dc = SystemAssembler(model, True).jacobians(s.x, s.v, 0.1)
    # same blocks, only the order of floating-point sums may differ
    np.testing.assert_allclose(Kc, Kn, rtol=0, atol=1e-13 * np.max(np.abs(Kn)))
    np.testing.assert_allclose(Dc, Dn, rtol=0, atol=1e-13 * np.max(np.abs(Dn)))
    # the compiled system combination is the numpy one, bit for bit, with and without terms
    an, ac = SystemAssembler(model, False), SystemAssembler(model, True)
    for K, D, a, b in ((Kn, Dn, 0.04, 0.0016), (Kn, None, 0.04, 0.0016), (None, Dn, 0.04, 0.0),
                       (None, None, 0.1, 0.01)):
        np.testing.assert_array_equal(ac.system(K, D, a, b), an.system(K, D, a, b))
