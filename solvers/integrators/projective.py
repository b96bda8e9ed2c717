"""Projective dynamics for cloth: implicit Euler as minimization of the incremental potential,
with a constant matrix factored once per shot, for mass-spring and continuum models.

Liu, Bargteil, O'Brien, Kavan (2013), "Fast Simulation of Mass-Spring Systems"; Bouaziz,
Martin, Liu, Kavan, Pauly (2014), "Projective Dynamics"; acceleration by L-BFGS with the
projective matrix as initial Hessian after Liu, Bouaziz, Kavan (2017), "Quasi-Newton Methods
for Real-Time Simulation of Hyperelastic Materials", or Chebyshev after Wang (2015), "A
Chebyshev Semi-Iterative Approach for Accelerating Projective and Position-based Dynamics".
Continuum bending is the quadratic model of Bergou, Wardetzky, Harmon, Zorin & Grinspun (2006),
"A quadratic bending model for inextensible surfaces", and Wardetzky, Bergou, Harmon, Zorin &
Grinspun (2007), "Discrete quadratic curvature energies".
"""

from __future__ import annotations

from collections import deque

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from solvers import kernels
from solvers.contact import Contact
from solvers.fem import HingeBending, Membrane
from solvers.forces import AirDrag, SpringSet, Wind
from solvers.model import State

from .base import Integrator
from .options import STRAIN_LIMIT, Option, declare
from .strain_limit import model_limiter

# terms with a Jacobian that projective dynamics deliberately keeps explicit (see the class)
_EXPLICIT = (Wind, Contact)


def membrane_modulus(membrane: Membrane) -> float:
    """The PD membrane's modulus ``k_m = ½ (C0000 + C1111) = ½ (warp + weft)`` in N/m: the
    isotropic co-rotated energy ``½ A k_m |F - R|²`` then has the membrane's mean tensile
    stiffness along the threads (exactly its stiffness for ``warp = weft``); see
    ``Projective`` for what it leaves out."""
    C = membrane.C
    return 0.5 * float(C[0, 0, 0, 0] + C[1, 1, 1, 1])


def hinge_weights(rest: np.ndarray, hinges: np.ndarray) -> np.ndarray:
    """Quadratic-bending weights ``c`` (h, 4) of hinges ``(e0, e1, o0, o1)`` at rest positions
    ``rest`` (n, 3), 1/m.

    In the hinge unfolded flat (intrinsic lengths only), with the edge of length L along ê
    and each wing vertex ``o`` at distance ``a_o`` along ê from ``e0`` and height ``h_o`` off
    the edge line: ``c_o = 1/h_o``, ``c_e1 = -(a_0/h_0 + a_1/h_1)/L``,
    ``c_e0 = -(c_e1 + c_o0 + c_o1)``. Then ``Σ c = 0`` and ``Σ c_a X_a = 0`` for the flat
    rest (affine motions cost nothing), and folding one wing by a small θ moves it by
    ``θ h_o`` normal to the sheet, so ``Σ c_a x_a = θ n``: ``c ⊗ n`` is ``∇θ`` at the flat rest
    (``solvers.fem.dihedral_angles``). With cotangents, ``c_o = (cot α_o,0 + cot α_o,1)/L``
    (Bergou et al. 2006; Wardetzky et al. 2007), up to their scale."""
    X = rest[hinges]
    e = X[:, 1] - X[:, 0]
    length = np.linalg.norm(e, axis=1)
    axis = e / length[:, None]
    c = np.empty((len(X), 4))
    along = []
    for k in (2, 3):
        d = X[:, k] - X[:, 0]
        a = np.einsum("ij,ij->i", d, axis)
        height = np.linalg.norm(d - a[:, None] * axis, axis=1)
        if np.any(~(height > 1e-12 * length)):
            raise ValueError("projective: hinge with a degenerate (zero-height) wing")
        c[:, k] = 1.0 / height
        along.append(a / height)
    c[:, 1] = -(along[0] + along[1]) / length
    c[:, 0] = -(c[:, 1] + c[:, 2] + c[:, 3])
    return c


def closest_rotation(F: np.ndarray) -> np.ndarray:
    """The 3×2 matrices R with orthonormal columns closest to F (m, 3, 2) in the Frobenius
    norm: the polar factor ``F (FᵀF)^-½ = U Vᵀ`` of the thin SVD ``F = U Σ Vᵀ``.

    Closed form per element: the eigenvectors ``v₁, v₂`` of the 2×2 ``FᵀF`` at angle
    ``φ = ½ atan2(2 F₀·F₁, |F₀|² - |F₁|²)``, then ``u₁ = F v₁/|F v₁|``, ``u₂`` the unit part
    of ``F v₂`` orthogonal to u₁ (Gram–Schmidt, so RᵀR = I to round-off) and ``R = u₁ v₁ᵀ +
    u₂ v₂ᵀ``. Degenerate F (a triangle collapsed to a segment or a point, where R is not
    unique but ``|F - R|`` is) take for the missing u's a unit vector orthogonal to the
    others. There is no reflection to exclude: 3×2 frames of either in-plane orientation are
    rotations of each other in space."""
    Ft = np.ascontiguousarray(np.swapaxes(F, 1, 2)).reshape(-1, 3)
    return np.swapaxes(_polar_stacked(Ft).reshape(-1, 2, 3), 1, 2)


def _orthogonal_unit(u: np.ndarray) -> np.ndarray:
    """A unit vector orthogonal to each unit row of u (k, 3): the coordinate axis least
    aligned with it, made orthogonal."""
    k = np.argmin(np.abs(u), axis=1)
    w = -u[np.arange(len(u)), k][:, None] * u
    w[np.arange(len(u)), k] += 1.0
    return w / np.linalg.norm(w, axis=1)[:, None]


def _polar_stacked(Ft: np.ndarray) -> np.ndarray:
    """``closest_rotation`` on stacked transposes: rows ``2t, 2t + 1`` of Ft (2m, 3) are the
    columns of F_t; returns R in the same layout."""
    f0, f1 = Ft[0::2], Ft[1::2]
    a = np.einsum("ij,ij->i", f0, f0)
    b = np.einsum("ij,ij->i", f0, f1)
    c = np.einsum("ij,ij->i", f1, f1)
    phi = 0.5 * np.arctan2(2.0 * b, a - c)
    cs, sn = np.cos(phi)[:, None], np.sin(phi)[:, None]
    g1 = cs * f0 + sn * f1
    g2 = cs * f1 - sn * f0
    # |F v₁| = σ₁ >= |F|/√2, zero only for F = 0; then any unit u₁ does
    n1 = np.sqrt(np.einsum("ij,ij->i", g1, g1))
    ok = n1 > 0
    u1 = g1 / np.where(ok, n1, 1.0)[:, None]
    if not np.all(ok):
        u1[~ok] = (1.0, 0.0, 0.0)
    g2 = g2 - np.einsum("ij,ij->i", u1, g2)[:, None] * u1
    n2 = np.sqrt(np.einsum("ij,ij->i", g2, g2))
    ok = n2 > 1e-13 * n1
    u2 = g2 / np.where(ok, n2, 1.0)[:, None]
    if not np.all(ok):                          # σ₂ ~ 0: rank-deficient F
        u2[~ok] = _orthogonal_unit(u1[~ok])
    R = np.empty_like(Ft)
    R[0::2] = cs * u1 - sn * u2
    R[1::2] = sn * u1 + cs * u2
    return R


class Projective(Integrator):
    """Implicit Euler by projective dynamics, for springs and the continuum terms of
    ``solvers.fem``.

    One step minimizes over the free positions ``x`` the incremental potential (J)

    ``Φ(x) = 1/(2h²) (x - y)ᵀ M (x - y) + 1/(2h) (x - xₙ)ᵀ B (x - xₙ)
    + Σ_s [½ k_s (|e_s| - l0_s)² + ½ (k_d,s / h) ((e_s - eₙ,s)·n_s)²]
    + Σ_t [½ w_t |F_t - R_t|² + ½ (β_t w_t / h) |sym(R*_tᵀ (F_t - Fₙ,t))|²]
    + ½ tr(xᵀ L_b x) + ½ (1/h) tr((x - xₙ)ᵀ L_βb (x - xₙ))``

    with ``e_s = x_i - x_j``, ``eₙ,s`` the spring at the start of the step, ``n_s = eₙ,s/|eₙ,s|``,
    ``B`` the lumped air-drag coefficients and the inertial target
    ``y = xₙ + h vₙ + h² M⁻¹ f_ext``. Stationarity is backward Euler,
    ``M (v' - vₙ) = h [f(x') + f_ext - B v' - f_damp(v')]`` with ``v' = (x' - xₙ)/h``.

    Every non-quadratic term is the squared distance of a linear function of ``x`` to a set
    (Liu et al. 2013; Bouaziz et al. 2014): for a spring, ``e_s`` to the sphere of radius ``l0``
    (elastic) and, for the dashpot, to the plane through ``eₙ,s`` orthogonal to ``n_s``; for a
    triangle, ``F_t`` to the 3×2 matrices with orthonormal columns and, for its dashpot,
    ``F_t - Fₙ,t`` to the rotation-like changes. The local step projects onto them, the global
    step solves

    ``A x = M y + h B xₙ + h L_βb xₙ + Σ_s A_s (h² k_s p_s + h k_d,s q_s)
    + Gᵀ W (h² R + h β P)``,
    ``A = M + h B + h k_d-Laplacian + h² k_s-Laplacian + (h² + h β) Gᵀ W G + h² L_b + h L_βb``

    for the three coordinate columns at once. ``A`` does not depend on the state: it is
    factored once per shot and refactored only when ``h`` changes (``n_factorizations``).
    ``A x - (right-hand side)`` is ``h² ∇Φ`` (``potential_gradient``), so the same two pieces
    also drive L-BFGS.

    Continuum membrane (``solvers.fem.Membrane``): per triangle t, ``F_t = Σ_a x_a ⊗ B_t,a``
    (3×2, ``F = G x`` with G the constant (2m × n) gradient operator), ``R_t`` its closest
    matrix with orthonormal columns (the polar factor ``F (FᵀF)^-½``, ``closest_rotation``) and
    ``w_t = A_t k_m`` with ``k_m = ½ (warp + weft)`` (``membrane_modulus``): the co-rotated
    ("as-rigid-as-possible") strain energy of Bouaziz et al. 2014. Its small-strain energy is
    ``A_t ½ k_m (ε₁₁² + ε₂₂² + 2 ε₁₂²)``, against StVK's
    ``A_t [½ C11 ε₁₁² + ½ C22 ε₂₂² + C12 ε₁₁ ε₂₂ + 2 G ε₁₂²]``: the two agree for
    ``warp = weft = k_m``, ``shear = k_m / 2`` and ``poisson = 0``, and ``k_m`` matches the
    tensile stiffness along the threads (exactly, for the presets' ``warp = weft = stretch``).
    What the PD membrane does not represent:

    - anisotropy: warp and weft both get ``k_m`` (each is off by ``±(warp - weft)/(warp +
      weft)``); the warp direction and UVs play no part;
    - weight maps: a stretch map (``Membrane.stretch_scale``) scales each triangle's ``k_m``;
      a shear map plays no part (there is no separate shear modulus);
    - the shear modulus: PD's in-plane shear stiffness is ``k_m / 2`` per radian, not ``shear``
      (cotton: 750 against 40 N/m), so PD cloth is far stiffer in shear and on the bias;
    - Poisson coupling ``C12`` (PD has none, like a λ = 0 isotropic material);
    - the large-strain law: the co-rotated energy is quadratic in the principal stretches,
      ``(σ - 1)²``, StVK's in ``(σ² - 1)/2`` (which stiffens in tension and softens in
      compression); the two agree to second order at rest.

    Continuum bending (``solvers.fem.HingeBending``), for a flat rest shape: the quadratic model
    of Bergou et al. 2006 / Wardetzky et al. 2007. Per hinge a constant 4-vector ``c`` of
    cotangent weights annihilates the affine functions of the (flattened) rest hinge; scaled so
    that ``Σ_a c_a z_a = θ`` for a small fold, ``½ k_h |Σ_a c_a x_a|²`` matches HingeBending's
    ``½ k_h θ²`` to leading order (an isometric fold gives ``|Σ c x| = 2 sin(θ/2)``). The energy
    is ``½ tr(xᵀ L_b x)``, ``L_b = Σ_h k_h c cᵀ``: quadratic, so it is all in the constant
    matrix (no local step). It also resists non-affine in-plane motion, at the bending
    stiffness (negligible next to the membrane). Rest angles away from 0 or plasticity raise
    ValueError: PD bends only elastically about a flat rest shape.

    Continuum damping (β in s, per term): linearized Rayleigh damping with the constant
    matrices, stiffness-proportional as in ``solvers.fem``. Bending: the quadratic dashpot
    ``R = ½ β ẋᵀ L_b ẋ`` (``L_βb = β L_b``), the Hessian of HingeBending's ``½ β k_h θ̇²`` at
    the flat rest. Membrane: ``R = ½ β w_t |sym(R*ᵀ Ḟ)|²`` with ``Ḟ = (F - Fₙ)/h``: the strain
    rate in a frame ``R*`` fixed for the step, the polar factor of ``½ (Fₙ + F(y))`` (half-way
    to the inertial target). For ``F ≈ R*`` it is StVK's ``Ė = sym(Fᵀ Ḟ)``, and in the
    isotropic case above ``½ β A0 Ė : C : Ė`` exactly. It is the squared distance of
    ``F - Fₙ`` to the subspace of changes that leave the strain unchanged (``R* W`` with W
    skew, plus anything out of the triangle's plane), so its matrix ``h β Gᵀ W G`` is constant
    and the local step projects onto the subspace. The plain dashpot
    ``½ (β/h) (x - xₙ)ᵀ (Gᵀ W G) (x - xₙ)`` would damp rigid rotation (``Gᵀ W G ⊗ I₃`` is not
    rotation-invariant: a sheet of side L spinning in its plane would lose energy at
    ``24 β k_m / (ρ L²)``, 360/s for cotton at β = 0.002 s), and the frame ``Rₙ`` of the start
    of the step would leave a spurious strain rate ``ω² h / 2`` (the chord of the rotation)
    that strongly damps fast rotation; the mid-step frame reduces it to ``O(ω⁴ h³)``.

    Convergence on stiff cloth. ``A`` is as stiff across a spring as along it (``k_s I₃`` per
    spring), where a taut spring's Hessian has almost no stiffness across it
    (``k_s (1 - l0/|e|)``). Motions that turn springs, such as the fall and swing of a sheet
    hanging from pins and its folds, are therefore first resisted as if the cloth were a drum
    skin under tension, and they converge only at the rate of the iteration's slowest modes:
    with few iterations a stiff sheet falls in slow motion, although it reaches the same rest
    pose. For stiff cloth, raise ``iterations`` or the substeps, or use ``backward_euler``
    (README, Speed, has the measured rates).

    Modelling choices, which differ from ``implicit_euler_newton``:

    - the springs' dashpot directions ``n_s`` are lagged at the start of the step and the
      membrane's dashpot frame ``R*`` at the predicted mid-step (Newton takes both at the
      end), which keeps the damping terms quadratic and the matrix constant;
    - the continuum terms are replaced by the PD energies above (same minimizers only for
      the isotropic, Poisson-free membrane at small strain and small folds);
    - gravity, wind, self-contact and rigid contact (``solvers.contact.Contact``, whose
      penalty is meant for ``m/h²``-scale stiffness and is backed by its post-step projection)
      are external forces evaluated once per step at ``(xₙ, vₙ, tₙ + h)`` and folded into
      ``y``: explicit in position and velocity. Any other term with a Jacobian (a stiffness or
      damping that would silently become explicit) is refused with TypeError;
    - pins are eliminated: their columns go to the right-hand side with the prescribed
      positions at ``tₙ + h``, and they are set exactly.

    Options
    -------
    iterations : iterations per step (count, default 10); each costs one local step and one
        solve with the prefactored matrix (L-BFGS: plus a line-search evaluation where the
        full step does not lower Φ).
    min_relative_decrease : the early stop (dimensionless, default 0 = run all iterations):
        stop once an iteration lowers Φ by less than this fraction of the step's total
        decrease so far; a step that reaches ``iterations`` first counts in
        ``n_unconverged`` (with 0, a fixed iteration count, none does).
    acceleration : "lbfgs" (quasi-Newton, the default), "chebyshev" (Wang 2015, spectral
        radius estimated from the contraction of the first plain iterations, restarted where
        Φ rises) or "none" (plain local/global alternation, Φ decreases at every iteration).
    compiled : None, True or False: the numba local step (None: where available).
    strain_limit : the implicit methods' post-step strain limiter
        (``solvers.integrators.strain_limit``; dimensionless, default 0 = off): positions
        projected onto ``strain <= strain_limit``, velocities ``(x - xₙ)/h`` of the step
        then without the stretching rate of the elements at the limit.

    Work counters (``counters()``): the base ones, ``n_iterations`` (total),
    ``n_linear_solves`` (solves with the factorization), ``n_factorizations``, ``n_restarts``
    (Chebyshev restarts, L-BFGS steps that needed backtracking); ``last_iterations`` is the
    last step's iteration count, ``last_residual`` its last relative decrease of Φ and
    ``last_potentials`` its Φ (J) at every iterate.
    """

    name, order = "projective", 1
    implicit = True
    # contact is folded into the step's target explicitly (see the class): its penalty must
    # have the explicit methods' stiffness scale
    explicit_contact = True
    options = declare(
        Option("iterations", int, "count", 10, "Local/global iterations per step.", minimum=1),
        Option("min_relative_decrease", float, "dimensionless", 0.0,
               "Early stop: end a step's iterations once one lowers the incremental potential "
               "by less than this fraction of the step's total decrease so far; 0 runs all "
               "iterations.", minimum=0.0),
        Option("acceleration", str, "name", "lbfgs",
               "lbfgs (quasi-Newton), chebyshev (Wang 2015) or none (plain local/global "
               "iterations).", choices=("lbfgs", "chebyshev", "none")),
        Option("compiled", bool, "flag", None,
               "Use the numba local step: true, false, or null for where available.",
               nullable=True),
        STRAIN_LIMIT.with_default(0.0, STRAIN_LIMIT.description.replace(
            "0 = off.", "0 = off (the default for projective).")))

    # plain iterations before Chebyshev starts; its contraction estimate is taken over them
    chebyshev_delay = 3
    # L-BFGS history length (pairs) and Armijo constant
    lbfgs_history = 5
    _armijo = 1e-4
    # largest |rest angle| (rad) the flat-rest quadratic bending accepts
    flat_tolerance = 1e-6

    def __init__(self, model, monitor=None, **options):
        super().__init__(model, monitor, **options)
        self.compiled = kernels.use_compiled(self.opts["compiled"])
        n = model.n
        handled = (SpringSet, Membrane, HingeBending)
        odd = [t.name for t in model.terms if isinstance(t, handled) and type(t) not in handled]
        if odd:
            raise TypeError(f"projective: subclasses {odd} of the spring / continuum terms "
                            f"are not supported")
        springs = [t for t in model.terms if type(t) is SpringSet]
        membranes = [t for t in model.terms if type(t) is Membrane]
        hinges = [t for t in model.terms if type(t) is HingeBending]
        self._drag = [t for t in model.terms if isinstance(t, AirDrag)]
        self._external = [t for t in model.terms
                          if not isinstance(t, (SpringSet, AirDrag, Membrane, HingeBending))]
        stiff = [t.name for t in self._external if not isinstance(t, _EXPLICIT)
                 and (t.pattern_x is not None or t.pattern_v is not None)]
        if stiff:
            raise TypeError(f"projective: terms {stiff} have a Jacobian (stiffness or damping) "
                            f"that projective dynamics does not treat implicitly; only springs, "
                            f"Membrane, HingeBending and air drag are implicit, gravity, wind "
                            f"and contact explicit")

        def cat(arrs, dtype):
            return np.ascontiguousarray(np.concatenate(arrs) if arrs else np.zeros(0), dtype)

        self._i = cat([s.edges[:, 0] for s in springs], np.int64)
        self._j = cat([s.edges[:, 1] for s in springs], np.int64)
        self._l0 = cat([s.l0 for s in springs], np.float64)
        self._ks = cat([s.ks for s in springs], np.float64)
        self._kd = cat([s.kd for s in springs], np.float64)
        k = len(self._i)
        cols = np.arange(k)
        self._C = sp.csr_matrix(
            (np.concatenate([np.ones(k), -np.ones(k)]),
             (np.concatenate([self._i, self._j]), np.concatenate([cols, cols]))), shape=(n, k))
        self._Lk = (self._C @ sp.diags(self._ks) @ self._C.T).tocsr()
        self._Ld = (self._C @ sp.diags(self._kd) @ self._C.T).tocsr()
        self._drag_c = sum((t.c for t in self._drag), np.zeros(n))
        self._setup_membrane(membranes, n)
        self._setup_bending(hinges, n)
        self._free = np.flatnonzero(model.free)
        self._pinned = model.pins.indices
        self._h = None
        self._lu = None
        self.n_factorizations = 0
        self.n_iterations = 0
        self.n_linear_solves = 0
        self.n_restarts = 0
        self.last_potentials: list[float] = []
        self.limiter = model_limiter(model, self.opts["strain_limit"])

    # -- continuum terms ----------------------------------------------------------------
    def _setup_membrane(self, membranes, n: int) -> None:
        """The gradient operator ``G`` (2m × n; row ``2t + α`` of ``G x`` is column α of F_t),
        the weights ``w_t = A_t k_m`` in J (per unit ``|F - R|²``), the dashpot weights
        ``β w_t`` (J·s) and the matrices ``Gᵀ W G``, ``Gᵀ (β W) G``."""
        self._membrane = bool(membranes)
        if not membranes:
            return
        tris = np.concatenate([t.tris for t in membranes])
        B = np.concatenate([t.B for t in membranes])                    # (m, 3 a, 2 α)
        m = len(tris)
        rows = np.broadcast_to(2 * np.arange(m)[:, None, None] + np.arange(2), (m, 3, 2))
        cols = np.broadcast_to(tris[:, :, None], (m, 3, 2))
        self._G = sp.csr_matrix((B.ravel(), (rows.ravel(), cols.ravel())), shape=(2 * m, n))
        self._GT = self._G.T.tocsr()
        # the stretch map scales k_m (its warp and weft); PD has no separate shear modulus
        wm = np.concatenate([t.area * membrane_modulus(t) * (1.0 if t.stretch_scale is None
                                                             else t.stretch_scale)
                             for t in membranes])
        bm = np.concatenate([np.full(len(t.tris), t.beta) for t in membranes])
        # per triangle, for the compiled local step
        self._tris_m = np.ascontiguousarray(tris, np.int64)
        self._B_m = np.ascontiguousarray(B, np.float64)
        self._wm, self._bwm = wm, bm * wm
        self._Fn = self._Rs = np.zeros((2 * m, 3))    # the dashpot's Fₙ, R* (``_begin``)
        self._wm2 = np.repeat(wm, 2)                  # per row of G
        self._Lm = (self._GT @ sp.diags(self._wm2) @ self._G).tocsr()
        self._membrane_damped = bool(np.any(bm > 0))
        self._bwm2 = np.repeat(bm * wm, 2)
        self._Lbm = (self._GT @ sp.diags(self._bwm2) @ self._G).tocsr()

    def _setup_bending(self, hinges, n: int) -> None:
        """The (h × n) operator ``K`` with rows ``√k_h c_h`` (``Σ_h |K_h x|²`` is the quadratic
        bending energy, doubled) and the bending matrices ``L_b = Kᵀ K``, ``L_βb``."""
        self._bending = bool(hinges)
        if not hinges:
            return
        for t in hinges:
            if t.yield_angle is not None and t.rate > 0:
                raise ValueError(f"projective: {t.name} has plasticity (yield_angle "
                                 f"{t.yield_angle} rad, rate {t.rate}/s); projective dynamics "
                                 f"supports continuum bending only elastically, about a flat "
                                 f"rest shape")
            worst = float(np.max(np.abs(t.rest_angle), initial=0.0))
            if worst > self.flat_tolerance:
                raise ValueError(f"projective: {t.name} has a non-flat rest shape (rest angles "
                                 f"up to {worst:.3g} rad); projective dynamics supports "
                                 f"continuum bending only about a flat rest shape")
        idx = np.concatenate([t.hinges for t in hinges])
        c = np.concatenate([hinge_weights(self.model.mesh.rest, t.hinges) for t in hinges])
        kh = np.concatenate([t.k for t in hinges])
        beta = np.concatenate([np.full(len(t.hinges), t.beta) for t in hinges])
        rows = np.repeat(np.arange(len(idx)), 4)
        K = sp.csr_matrix(((np.sqrt(kh)[:, None] * c).ravel(), (rows, idx.ravel())),
                          shape=(len(idx), n))
        self._K = K
        self._Lb = (K.T @ K).tocsr()
        self._bending_damped = bool(np.any(beta > 0))
        self._beta_b = beta
        self._Lbb = (K.T @ sp.diags(beta) @ K).tocsr() if self._bending_damped else None

    def _begin(self, x0: np.ndarray, y: np.ndarray) -> None:
        """Per-step constants of the membrane dashpot: ``Fₙ`` and the frame ``R*``, the polar
        factor of ``½ (Fₙ + F(y))``, F half-way to the inertial target (stacked (2m, 3), row
        ``2t + α`` = column α of the 3×2 matrix)."""
        if self._membrane and self._membrane_damped:
            self._Fn = self._G @ x0
            self._Rs = _polar_stacked(0.5 * (self._Fn + self._G @ y))

    def _continuum(self, x, x0, rhs) -> float:
        """Add the membrane's local-step terms ``Gᵀ W (h² R + h β P)`` to ``rhs`` (n, 3), with
        ``R`` the closest rotations of F and ``P = F - R* sym(R*ᵀ (F - Fₙ))`` the dashpot
        projections; return the continuum share of Φ at ``x`` (J)."""
        h = self._h
        phi = 0.0
        if self._membrane and self.compiled:
            phi += kernels.membrane_projection_rhs(x, self._tris_m, self._B_m, self._wm,
                                                   self._hw, self._bwh, self._hbw, self._Fn,
                                                   self._Rs, rhs)
        elif self._membrane:
            F = self._G @ x                                     # (2m, 3), stacked Fᵀ
            R = _polar_stacked(F)
            d = F - R
            phi += 0.5 * float(np.einsum("i,ij,ij->", self._wm2, d, d))
            target = ((h * h) * self._wm2)[:, None] * R
            if self._membrane_damped:
                # S = sym(R*ᵀ D), D = F - Fₙ, from the rows r_k of R*ᵀ and d_l of Dᵀ
                D = F - self._Fn
                r0, r1, d0, d1 = self._Rs[0::2], self._Rs[1::2], D[0::2], D[1::2]
                s00 = np.einsum("ij,ij->i", r0, d0)
                s11 = np.einsum("ij,ij->i", r1, d1)
                s01 = 0.5 * (np.einsum("ij,ij->i", r0, d1) + np.einsum("ij,ij->i", r1, d0))
                bw = self._bwm2[0::2]
                sq = s00 * s00 + s11 * s11 + 2.0 * s01 * s01          # |S|²
                phi += 0.5 / h * float(np.einsum("i,i->", bw, sq))
                # P = F - R* S, stacked: row l of (R* S)ᵀ is Σ_k S_kl r_k
                hbw = (h * bw)[:, None]
                target[0::2] += hbw * (F[0::2] - s00[:, None] * r0 - s01[:, None] * r1)
                target[1::2] += hbw * (F[1::2] - s01[:, None] * r0 - s11[:, None] * r1)
            rhs += self._GT @ target
        if self._bending:
            Kx = self._K @ x
            phi += 0.5 * _dot(Kx, Kx)
            if self._bending_damped:
                Kd = self._K @ (x - x0)
                phi += 0.5 / h * float(np.einsum("i,ij,ij->", self._beta_b, Kd, Kd))
        return phi

    def continuum_energy(self, x: np.ndarray) -> float:
        """The PD continuum energy at positions x (n, 3) in J, ``½ Σ_t w_t |F_t - R_t|² +
        ½ tr(xᵀ L_b x)``: what this method puts in place of ``Membrane.energy +
        HingeBending.energy`` (dashpots excluded)."""
        x = np.asarray(x, np.float64)
        energy = 0.0
        if self._membrane:
            F = self._G @ x
            d = F - _polar_stacked(F)
            energy += 0.5 * float(np.einsum("i,ij,ij->", self._wm2, d, d))
        if self._bending:
            Kx = self._K @ x
            energy += 0.5 * _dot(Kx, Kx)
        return energy

    # -- the constant matrix ------------------------------------------------------------
    def system_matrix(self, h: float) -> sp.csr_matrix:
        """``A = M + h B + h L_d + h² L_k`` plus, for continuum terms,
        ``(h² + h β) Gᵀ W G + h² L_b + h L_βb``, over all vertices (n × n, one coordinate)."""
        M = sp.diags(self.model.mass + h * self._drag_c)
        A = M + h * self._Ld + (h * h) * self._Lk
        if self._membrane:
            A = A + (h * h) * self._Lm
            if self._membrane_damped:
                A = A + h * self._Lbm
        if self._bending:
            A = A + (h * h) * self._Lb
            if self._bending_damped:
                A = A + h * self._Lbb
        return A.tocsr()

    def _factor(self, h: float) -> None:
        """Factor ``A`` with the pins eliminated. The pinned rows and columns are replaced by
        the identity (their couplings move to the right-hand side, ``_A_FP``), so the solve
        works on whole (n, 3) arrays: the free-free block is ``A_FF`` and a pinned row just
        returns its prescribed position, without gathering and scattering the free rows."""
        A = self.system_matrix(h).tocsr()
        pinned = np.zeros(self.model.n, bool)
        pinned[self._pinned] = True
        keep = sp.diags((~pinned).astype(np.float64))
        self._A_FP = (keep @ A[:, self._pinned]).tocsr()
        self._A_FP.eliminate_zeros()
        self._A = (keep @ A @ keep + sp.diags(pinned.astype(np.float64))).tocsr()
        # SPD: symmetric-mode SuperLU (minimum degree on Aᵀ + A, diagonal pivots), which solves
        # three right-hand sides faster than PARDISO (README, Speed)
        self._lu = spla.splu(self._A.tocsc(), permc_spec="MMD_AT_PLUS_A",
                             diag_pivot_thresh=0.0, options={"SymmetricMode": True}) \
            if len(self._free) else None
        self._w = (h * h) * self._ks
        self._wd = h * self._kd
        self._kdh = self._kd / h
        if self._membrane:
            self._hw, self._bwh, self._hbw = (h * h) * self._wm, self._bwm / h, h * self._bwm
        self._h = h
        self.n_factorizations += 1

    # -- local step -------------------------------------------------------------------
    def _local(self, x, x0, rhs) -> float:
        """Add ``Σ_s A_s (h² k_s p_s + h k_d q_s)`` to ``rhs`` (n, 3); return the springs'
        share of Φ at ``x`` (J)."""
        if self.compiled:
            return kernels.spring_projection_rhs(x, x0, self._i, self._j, self._l0, self._ks,
                                                 self._kdh, self._w, self._wd, rhs)
        e = x[self._i] - x[self._j]
        length = np.sqrt(np.einsum("ij,ij->i", e, e))
        c = np.divide(self._w * self._l0, length, out=np.zeros_like(length), where=length > 0)
        p = c[:, None] * e
        a = x0[self._i] - x0[self._j]
        la = np.sqrt(np.einsum("ij,ij->i", a, a))
        n0 = np.divide(a, la[:, None], out=np.zeros_like(a), where=la[:, None] > 0)
        rate = np.einsum("ij,ij->i", e - a, n0)
        p += self._wd[:, None] * (e - rate[:, None] * n0)
        rhs += self._C @ p
        return 0.5 * float(np.sum(self._ks * (length - self._l0) ** 2)
                           + np.sum(self._kdh * rate**2))

    def _evaluate(self, x, x0, y, base):
        """Φ(x) (J) and the right-hand side ``b(x)`` (n, 3) of the global step; pinned rows of
        ``b`` hold the prescribed positions (those of ``base``). Pinned vertices add a
        constant to Φ."""
        h = self._h
        b = np.zeros_like(x)
        phi = self._local(x, x0, b)
        if self._membrane or self._bending:
            phi += self._continuum(x, x0, b)
        b += base
        if len(self._pinned):
            b[self._pinned] = base[self._pinned]
        dx = x - y
        phi += 0.5 / (h * h) * float(np.einsum("i,ij,ij->", self.model.mass, dx, dx))
        if self._drag:
            dd = x - x0
            phi += 0.5 / h * float(np.einsum("i,ij,ij->", self._drag_c, dd, dd))
        return phi, b

    def inertial_target(self, s: State, h: float) -> np.ndarray:
        """``y = xₙ + h vₙ + h² M⁻¹ f_ext`` (n, 3), f_ext at ``(xₙ, vₙ, tₙ + h)``."""
        f = np.zeros_like(s.x)
        for term in self._external:
            f += term.forces(s.x, s.v, s.t + h)
        self.n_force_evals += 1
        return s.x + h * s.v + (h * h) * f / self.model.mass[:, None]

    def incremental_potential(self, x, s: State, h: float) -> float:
        """Φ(x) in J of a step of ``h`` from state ``s`` (pinned rows of ``x`` as given)."""
        return self.potential_gradient(x, s, h)[0]

    def potential_gradient(self, x, s: State, h: float) -> tuple[float, np.ndarray]:
        """Φ(x) in J of a step of ``h`` from state ``s`` and ``A x - b(x)`` (n, 3), which is
        ``h² ∇Φ`` on the free rows and ``x - x_pin(tₙ + h)`` on the pinned ones."""
        if self._h != h:
            self._factor(h)
        y = self.inertial_target(s, h)
        x0 = np.ascontiguousarray(s.x, dtype=np.float64)
        self._begin(x0, y)
        x = np.ascontiguousarray(x, dtype=np.float64)
        base = self._base(x0, y, self.model.pins.positions(s.t + h))
        phi, b = self._evaluate(x, x0, y, base)
        return phi, self._A @ x - b

    def _base(self, x0, y, x_pinned):
        """The state-independent part of the right-hand side (n, 3), pinned columns moved over
        and pinned rows set to ``x_pinned``."""
        h = self._h
        pinned = self._pinned
        base = self.model.mass[:, None] * y
        if self._drag:
            base += h * self._drag_c[:, None] * x0
        if self._bending and self._bending_damped:
            base += h * (self._Lbb @ x0)
        if len(pinned):
            base -= self._A_FP @ x_pinned
            base[pinned] = x_pinned
        return base

    # -- the step ---------------------------------------------------------------------
    def _step_impl(self, s, h):
        if self._h != h:
            self._factor(h)
        model = self.model
        x0 = np.ascontiguousarray(s.x, dtype=np.float64)
        t_new = s.t + h
        y = self.inertial_target(s, h)
        pinned = self._pinned
        x = y.copy()
        if len(pinned):
            x[pinned] = model.pins.positions(t_new)
        if self._lu is None:
            return State(x, (x - x0) / h, t_new)
        self._begin(x0, y)
        base = self._base(x0, y, x[pinned])
        method = {"lbfgs": self._lbfgs, "chebyshev": self._chebyshev, "none": self._plain}[
            self.opts["acceleration"]]
        phis, rel, done = method(x, x0, y, base)
        tol = float(self.opts["min_relative_decrease"])
        if tol > 0 and rel > tol:
            # an early stop was asked for and the iteration cap came first
            self.n_unconverged += 1
        self.n_iterations += done
        self.last_iterations = done
        self.last_residual = float(rel)
        self.last_potentials = phis
        return State(x, (x - x0) / h, t_new)

    def get_state(self, state):
        """The base state plus the counters ``n_iterations``, ``n_linear_solves``,
        ``n_factorizations``, ``n_restarts``, ``last_potentials`` and the step ``h`` of the
        factorization (NaN before the first step). The iterations themselves carry nothing
        from one step to the next."""
        return {**super().get_state(state), "n_iterations": int(self.n_iterations),
                "n_linear_solves": int(self.n_linear_solves),
                "n_factorizations": int(self.n_factorizations),
                "n_restarts": int(self.n_restarts),
                "last_potentials": np.array(self.last_potentials, np.float64),
                "h": np.nan if self._h is None else float(self._h)}

    def set_state(self, saved, state):
        """As ``Integrator.set_state``; the matrix is factored here for the saved ``h`` and
        ``n_factorizations`` then set to the saved count, so the counters stay those of one
        uninterrupted run."""
        super().set_state(saved, state)
        h = float(saved["h"])
        if not np.isnan(h):
            self._factor(h)
        self.n_iterations = int(saved["n_iterations"])
        self.n_linear_solves = int(saved["n_linear_solves"])
        self.n_factorizations = int(saved["n_factorizations"])
        self.n_restarts = int(saved["n_restarts"])
        self.last_potentials = [float(p) for p in saved["last_potentials"]]

    def counters(self) -> dict[str, int]:
        """The base counters plus ``n_iterations``, ``n_linear_solves``, ``n_factorizations``
        and ``n_restarts`` (see the class docstring)."""
        return {**super().counters(), "n_iterations": int(self.n_iterations),
                "n_linear_solves": int(self.n_linear_solves),
                "n_factorizations": int(self.n_factorizations),
                "n_restarts": int(self.n_restarts)}

    def _stop(self, phis) -> tuple[bool, float]:
        """Relative decrease of the last iteration, and whether it is below
        ``min_relative_decrease``."""
        if len(phis) < 2:
            return False, 0.0
        total = phis[0] - phis[-1]
        rel = (phis[-2] - phis[-1]) / total if total > 0 else 0.0
        tol = float(self.opts["min_relative_decrease"])
        return tol > 0 and rel <= tol, rel

    def _plain(self, x, x0, y, base):
        """Local/global alternation (Liu et al. 2013): block coordinate descent, so Φ never
        rises. ``x`` (n, 3) is updated in place."""
        phis, rel, done = [], 0.0, 0
        for _ in range(int(self.opts["iterations"])):
            phi, b = self._evaluate(x, x0, y, base)
            phis.append(phi)
            stop, rel = self._stop(phis)
            if stop:
                break
            x[:] = self._lu.solve(b)
            self.n_linear_solves += 1
            done += 1
        return phis, rel, done

    def _chebyshev(self, x, x0, y, base):
        """Wang (2015): ``x_{k+1} = ω_{k+1} (x̂_{k+1} - x_{k-1}) + x_{k-1}`` after
        ``chebyshev_delay`` plain iterations, ``ω`` from the spectral radius ρ estimated as the
        contraction ``|x̂_{k+1} - x_k| / |x_k - x_{k-1}|`` of the last plain iteration. Where Φ
        rises the iterate is discarded and plain iterations restart (ρ lowered by 10 %)."""
        phis, rel, done = [], 0.0, 0
        x_prev = x.copy()
        step_prev, rho, omega, plain = 0.0, 0.0, 1.0, 0
        for _ in range(int(self.opts["iterations"])):
            phi, b = self._evaluate(x, x0, y, base)
            if phis and phi > phis[-1] and omega != 1.0:
                self.n_restarts += 1
                x[:] = x_prev
                phi, b = self._evaluate(x, x0, y, base)
                phis.pop()
                plain, omega, step_prev, rho = 0, 1.0, 0.0, 0.9 * rho
            phis.append(phi)
            stop, rel = self._stop(phis)
            if stop:
                break
            x_cur = x.copy()
            x_hat = self._lu.solve(b)
            self.n_linear_solves += 1
            done += 1
            if plain >= self.chebyshev_delay and rho > 0:
                omega = 2.0 / (2.0 - rho * rho) if omega == 1.0 else \
                    4.0 / (4.0 - rho * rho * omega)
                x[:] = omega * (x_hat - x_prev) + x_prev
            else:
                step = float(np.linalg.norm(x_hat - x_cur))
                if step_prev > 0:
                    rho = min(step / step_prev, 0.999)
                step_prev = step
                plain += 1
                x[:] = x_hat
            x_prev = x_cur
        return phis, rel, done

    def _lbfgs(self, x, x0, y, base):
        """L-BFGS on Φ with ``A⁻¹`` (the factorization) as initial inverse Hessian (Liu et al.
        2017); its first iteration is exactly a local/global iteration. The gradient is
        ``h² ∇Φ = A x - b(x)`` (zero on pinned rows). Backtracking (Armijo) keeps Φ
        decreasing; when no decrease is found, the step has converged to round-off and
        iterations stop."""
        h2 = self._h * self._h
        hist: deque = deque(maxlen=self.lbfgs_history)
        phi, b = self._evaluate(x, x0, y, base)
        g = self._A @ x - b
        phis, rel, done = [phi], 0.0, 0
        for _ in range(int(self.opts["iterations"])):
            # two-loop recursion, newest pair first
            q = g.copy()
            alphas = []
            for s_k, y_k, r_k in reversed(hist):
                a = r_k * _dot(s_k, q)
                q -= a * y_k
                alphas.append(a)
            r = self._lu.solve(q)
            self.n_linear_solves += 1
            for (s_k, y_k, r_k), a in zip(hist, reversed(alphas)):
                r += (a - r_k * _dot(y_k, r)) * s_k
            slope = -_dot(g, r) / h2                   # dΦ/dα along -r at α = 0
            if not slope < 0:                          # not a descent direction: reset
                hist.clear()
                r = self._lu.solve(g)
                self.n_linear_solves += 1
                slope = -_dot(g, r) / h2
            x_old = x.copy()
            alpha, accepted = 1.0, False
            for trial in range(8):
                np.subtract(x_old, alpha * r, out=x)
                phi_new, b_new = self._evaluate(x, x0, y, base)
                if phi_new <= phi + self._armijo * alpha * slope:
                    accepted = True
                    break
                alpha *= 0.5
                if trial == 0:
                    self.n_restarts += 1
            done += 1
            if not accepted:                           # round-off level: converged
                x[:] = x_old
                break
            g_new = self._A @ x - b_new
            s_k, y_k = x - x_old, g_new - g
            sy = _dot(s_k, y_k)
            if sy > 0:
                hist.append((s_k, y_k, 1.0 / sy))
            g, phi = g_new, phi_new
            phis.append(phi)
            stop, rel = self._stop(phis)
            if stop:
                break
        return phis, rel, done


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """Inner product of two (n, 3) arrays; einsum, not BLAS, whose threads thrash on shared
    cores."""
    return float(np.einsum("ij,ij->", a, b))
