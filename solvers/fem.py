"""Continuum cloth: a triangle membrane (orthotropic StVK) and dihedral-angle hinge bending.

Two force terms replace the structural/shear/bend springs when a material says
``model: continuum``; ``continuum_terms`` builds them from a mesh. Both follow the conventions
of ``solvers.forces``: exact forces, raw 3×3 Jacobian blocks of the *force* on a block pattern
fixed at construction, ``exact=False`` giving a positive-semi-definite part of ``-df/dx`` so
that ``M - h D - h² K`` stays SPD. It is built in closed form per element, with no eigensolves:
the membrane keeps its material stiffness and only the positive part of the stress in its
geometric stiffness (the continuum analogue of clamping a compressed spring's transverse
stiffness, see ``Membrane.jacobian_x``), the hinges keep the Gauss–Newton part
``k w ∇θ ∇θᵀ`` (see ``HingeBending.jacobian_x``). Both are exact where the dropped part
vanishes: a membrane in tension, a hinge at its rest angle.

Strain limiting is not a force term: the implicit integrators' ``strain_limit`` option
projects each membrane triangle's principal stretches (solvers.integrators.strain_limit). Without it
large strains are only resisted by the StVK energy, which stiffens in tension; compression of
StVK softens and can invert, which cloth tolerates since bending carries out-of-plane
compression.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from . import kernels
from .forces import BlockPattern, ForceTerm
from .mesh import TriMesh, interior_hinges


def _element_pattern(elements: np.ndarray) -> BlockPattern:
    """All ``k²`` blocks of k-vertex elements (m, k); raw block ``k² e + k a + b`` is the
    block (elements[e, a], elements[e, b])."""
    m, k = elements.shape
    a, b = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    a, b = a.ravel(), b.ravel()
    rows = elements[:, a].T.ravel()          # entry order: (a, b) major, element minor
    cols = elements[:, b].T.ravel()
    src = (k * k * np.arange(m)[None, :] + (k * a + b)[:, None]).ravel()
    return BlockPattern(rows, cols, src, np.ones(len(src)))


def _scatter(elements: np.ndarray, f: np.ndarray, n: int) -> np.ndarray:
    """Per-element vertex forces f (m, k, 3) summed onto n vertices (n, 3)."""
    idx = (3 * elements[:, :, None] + np.arange(3)).ravel()
    return np.bincount(idx, f.ravel(), minlength=3 * n).reshape(n, 3)


def _blocks(J: np.ndarray, k: int) -> np.ndarray:
    """(m, 3k, 3k) element matrices (vertex-major dofs) -> (m k², 3, 3) raw blocks."""
    m = len(J)
    return J.reshape(m, k, 3, k, 3).transpose(0, 1, 3, 2, 4).reshape(-1, 3, 3)


# --------------------------------------------------------------------------- membrane
def _orthotropic_tensor(warp: float, weft: float, shear: float, poisson: float) -> np.ndarray:
    """Plane-stress stiffness C (2, 2, 2, 2) in N/m with ``S = C : E``:
    C0000 = warp, C1111 = weft, C0011 = C1100 = poisson·√(warp·weft), C0101 = ... = shear."""
    C = np.zeros((2, 2, 2, 2))
    C[0, 0, 0, 0], C[1, 1, 1, 1] = warp, weft
    C[0, 0, 1, 1] = C[1, 1, 0, 0] = poisson * np.sqrt(warp * weft)
    C[0, 1, 0, 1] = C[0, 1, 1, 0] = C[1, 0, 0, 1] = C[1, 0, 1, 0] = shear
    return C


_VOIGT = ((0, 0), (1, 1), (0, 1))


def _voigt(C: np.ndarray) -> np.ndarray:
    """C (2, 2, 2, 2) as the symmetric 3×3 matrix on ``(E00, E11, 2 E01)``, so that
    ``E : C : E = eᵀ C_v e``. For ``_orthotropic_tensor`` it is ``[[warp, C12, 0], [C12, weft,
    0], [0, 0, shear]]``: positive definite for positive stiffnesses and poisson in [0, 1)
    (``warp·weft - C12² = (1 - poisson²) warp·weft > 0``)."""
    return np.array([[C[a + b] for b in _VOIGT] for a in _VOIGT])


def _positive_part_2x2(a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Positive part ``S₊ = Σ max(λ, 0) v vᵀ`` of the symmetric 2×2 matrices
    ``S = [[a, b], [b, c]]`` (arrays of one shape), in closed form, as ``(a₊, b₊, c₊)``.

    With eigenvalues ``λ± = μ ± r`` (``μ = (a + c)/2``, ``r = hypot((a - c)/2, b)``), S₊ is S
    where ``λ- >= 0``, 0 where ``λ+ <= 0``, and otherwise ``λ+`` times the projector onto its
    eigenvector, ``λ+ (S - λ- I) / (2 r)`` (r > |μ| >= 0 there). Continuous in S, so nothing
    jumps as a stress turns from tension to compression."""
    mean, r = 0.5 * (a + c), np.hypot(0.5 * (a - c), b)
    hi, lo = mean + r, mean - r
    mixed = (hi > 0) & (lo < 0)
    scale = (lo >= 0).astype(np.float64)            # S₊ = scale S + shift I
    shift = np.zeros_like(scale)
    w = hi[mixed] / (2 * r[mixed])
    scale[mixed], shift[mixed] = w, -w * lo[mixed]
    return scale * a + shift, scale * b, scale * c + shift


class Membrane(ForceTerm):
    """Orthotropic St. Venant–Kirchhoff membrane on linear triangles (constant strain).

    Per triangle, ``F = Ds Dm⁻¹`` (3×2) maps rest material coordinates to world space (Sifakis
    & Barbič 2012, "FEM simulation of 3D deformable solids: a practitioner's guide"), the Green
    strain is ``E = ½(FᵀF - I)`` and the energy, in the orthotropic plane-stress form used for
    woven cloth by Volino, Magnenat-Thalmann & Faure 2009 ("A simple approach to nonlinear
    tensile stiffness for accurate cloth simulation"), is

    ``U = A0 [½ C11 E11² + ½ C22 E22² + C12 E11 E22 + 2 G E12²]``,

    ``C11 = warp``, ``C22 = weft``, ``C12 = poisson·√(warp·weft)``, ``G = shear``; ``2 E12`` is
    the engineering shear angle for small strains, so ``G`` is per radian as in the presets.
    For an isotropic plate of Young's modulus E, thickness h and Poisson ratio ν:
    ``warp = weft = E h / (1 - ν²)``, ``poisson = ν``, ``shear = E h / (2 (1 + ν))``.

    Damping (optional) is stiffness-proportional on the strain rate, ``S_v = β C : Ė`` with
    ``Ė = sym(Fᵀ Ḟ)``; its Rayleigh dissipation is ``R = A0 · ½ β Ė : C : Ė``.

    Rest frame (material coordinates, m): each rest triangle gets an orthonormal frame in its
    plane whose first axis (warp) is the direction of increasing u of the texture coordinates
    when ``uvs`` are given and non-degenerate, else ``warp_direction`` projected onto the
    triangle (else its first edge). The metric always comes from the 3-D rest shape; UVs only
    orient the weave. The second axis (weft) is ``n × warp``.

    Parameters
    ----------
    triangles : (m, 3) int vertex indices.
    rest : (n, 3) rest positions in m.
    warp, weft : stretch stiffness C11, C22 along the first / second material axis, N/m, > 0.
    shear : in-plane shear stiffness G, N/m (per radian), > 0.
    poisson : coupling ratio ``C12 / √(C11 C22)``, in [0, 1).
    damping : β in s, >= 0.
    uvs : (n, 2) texture coordinates per vertex, (m, 3) x 2 per triangle corner (a mesh with
        UV seams), or None.
    warp_direction : (3,) fallback warp direction in world space.
    offset : the term acts on vertices ``offset + triangles`` of the full state (one garment
        of a merged scene); ``rest`` and ``uvs`` are indexed by ``triangles``.
    limit_strain : whether the triangles' stretch is measured and limited (see
        ``solvers.forces.ForceTerm``).
    stretch_scale, shear_scale : (m,) factors >= 0 per triangle on C11, C22, C12 / on G
        (weight maps of stiffness), or None for 1. They enter as ``C_t = W ∘ C ∘ W`` with
        ``W = [[√a, √b], [√b, √a]]`` on the strain's and the stress's components (a stretch,
        b shear factor): in Voigt form ``diag(√a, √a, √b) C_v diag(√a, √a, √b)``, positive
        semi-definite like ``C_v``.
    """

    name = "membrane"

    def __init__(self, triangles, rest, warp, weft, shear, poisson=0.0, damping=0.0,
                 uvs=None, warp_direction=(1.0, 0.0, 0.0), offset=0, limit_strain=True,
                 stretch_scale=None, shear_scale=None):
        self.limit_strain = bool(limit_strain)
        local = np.ascontiguousarray(triangles, np.int64).reshape(-1, 3)
        self.tris = local + int(offset)
        rest = np.asarray(rest, np.float64)
        if not (warp > 0 and weft > 0 and shear > 0):
            raise ValueError("membrane: warp, weft and shear stiffness must be positive")
        if not 0.0 <= poisson < 1.0:
            raise ValueError(f"membrane: poisson must be in [0, 1), got {poisson}")
        if damping < 0:
            raise ValueError("membrane: damping must be non-negative")
        self.C = _orthotropic_tensor(float(warp), float(weft), float(shear), float(poisson))
        self._voigt = _voigt(self.C)
        w, V = np.linalg.eigh(self._voigt)
        self._voigt_root = V * np.sqrt(np.maximum(w, 0.0))     # C_v = R Rᵀ, (3, 3)
        self.beta = float(damping)
        m = len(local)
        self._W = None
        # the per-triangle factors as given (None for 1), for the methods that rebuild the
        # energy from the moduli (projective's co-rotated membrane)
        self.stretch_scale = None if stretch_scale is None else \
            np.array(stretch_scale, np.float64).reshape(-1)
        self.shear_scale = None if shear_scale is None else \
            np.array(shear_scale, np.float64).reshape(-1)
        if stretch_scale is not None or shear_scale is not None:
            a = np.ones(m) if stretch_scale is None else np.asarray(stretch_scale, np.float64)
            b = np.ones(m) if shear_scale is None else np.asarray(shear_scale, np.float64)
            if a.shape != (m,) or b.shape != (m,) or np.any(~(a >= 0)) or np.any(~(b >= 0)):
                raise ValueError("membrane: stretch and shear scales must be (m,) and >= 0")
            ra, rb = np.sqrt(a), np.sqrt(b)
            self._W = np.stack([np.stack([ra, rb], 1), np.stack([rb, ra], 1)], 1)  # (m, 2, 2)
            self._voigt_scale = np.stack([ra, ra, rb])                             # (3, m)

        X = rest[local]
        d1, d2 = X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]
        normal = np.cross(d1, d2)
        twice_area = np.linalg.norm(normal, axis=1)
        if np.any(twice_area <= 1e-14 * np.einsum("ij,ij->i", d1, d1)):
            raise ValueError("membrane: degenerate (zero-area) rest triangles")
        normal /= twice_area[:, None]
        self.area = 0.5 * twice_area

        axis = np.broadcast_to(np.asarray(warp_direction, np.float64), d1.shape).copy()
        if uvs is not None:
            uvs = np.asarray(uvs, np.float64)
            # per vertex (n, 2), or per triangle corner (m, 3, 2) where UV seams split vertices
            du = uvs if uvs.ndim == 3 else uvs[local]
            du1, du2 = du[:, 1] - du[:, 0], du[:, 2] - du[:, 0]
            det = du1[:, 0] * du2[:, 1] - du2[:, 0] * du1[:, 1]
            ok = np.abs(det) > 1e-12
            # [d1 d2] = [T_u T_v] [du1 du2]: T_u is the first column of [d1 d2] [du1 du2]⁻¹
            t_u = (d1 * du2[:, 1:2] - d2 * du1[:, 1:2]) / np.where(ok, det, 1.0)[:, None]
            axis[ok] = t_u[ok]
        axis = self._in_plane(axis, normal, ~ok if uvs is not None else None)
        e1 = axis / np.linalg.norm(axis, axis=1)[:, None]
        e2 = np.cross(normal, e1)
        E12 = np.stack([e1, e2], axis=1)                       # (m, 2, 3)
        Dm = np.einsum("mki,mci->mkc", E12, np.stack([d1, d2], axis=1))
        Dm_inv = np.linalg.inv(Dm)
        # F = Σ_a x_a ⊗ B_a: B (m, 3, 2) the rest shape-function gradients
        self.B = np.stack([-(Dm_inv[:, 0] + Dm_inv[:, 1]), Dm_inv[:, 0], Dm_inv[:, 1]], axis=1)
        # element-minor copies for the definite Jacobian: vertex indices (3, m), B and √A0 B
        # as (3 a, 2 α, m)
        self._tris_t = np.ascontiguousarray(self.tris.T)
        self._B_t = np.ascontiguousarray(self.B.transpose(1, 2, 0))
        self._B_t_scaled = self._B_t * np.sqrt(self.area)
        self.pattern_x = _element_pattern(self.tris)
        self.pattern_v = self.pattern_x if self.beta > 0 else None

    # a warp direction whose in-plane part is below this is facing the triangle (only then
    # is its projection undefined: 0.1 turned the warp in a band of a tube around y)
    FACING = 1e-6

    def _in_plane(self, axis, normal, fallback):
        """``axis`` (m, 3) projected into each triangle's plane. Where a triangle has no UVs
        (``fallback``: those rows, or all where None) and faces ``warp_direction`` (its
        in-plane part under ``FACING`` of it), the next world axis after it that does not
        (x, y, z in turn), so that a flat panel facing it still has one warp throughout
        (it took each triangle's first edge: a warp turning from triangle to triangle).
        ``warp_fallbacks`` counts those triangles."""
        m = len(axis)
        fallback = np.ones(m, bool) if fallback is None else fallback
        norm0 = np.linalg.norm(axis, axis=1)
        out = axis - np.einsum("ij,ij->i", axis, normal)[:, None] * normal
        facing = fallback & (np.linalg.norm(out, axis=1) < self.FACING * norm0)
        self.warp_fallbacks = int(facing.sum())
        for k in (0, 1, 2):
            if not facing.any():
                break
            e = np.zeros(3)
            e[k] = 1.0
            trial = e - (normal[facing] @ e)[:, None] * normal[facing]
            take = np.linalg.norm(trial, axis=1) >= 0.5
            rows = np.flatnonzero(facing)[take]
            out[rows] = trial[take]
            facing[rows] = False
        return out

    # kinematics -------------------------------------------------------------------------
    def deformation_gradient(self, x: np.ndarray) -> np.ndarray:
        """F (m, 3, 2) at positions x (n, 3)."""
        return np.einsum("mai,mak->mik", x[self.tris], self.B)

    def green_strain(self, x: np.ndarray) -> np.ndarray:
        """E (m, 2, 2), dimensionless, in the warp/weft frame."""
        F = self.deformation_gradient(x)
        return 0.5 * (np.einsum("mik,mil->mkl", F, F) - np.eye(2))

    def strain(self, x: np.ndarray) -> np.ndarray:
        """Largest principal stretch minus one per triangle (m,) (engineering strain)."""
        F = self.deformation_gradient(x)
        return np.sqrt(np.linalg.eigvalsh(np.einsum("mik,mil->mkl", F, F))[:, -1]) - 1.0

    def _stress(self, F, v):
        """Second Piola–Kirchhoff stress S (m, 2, 2) in N/m, elastic plus viscous, and Ḟ."""
        E = 0.5 * (np.einsum("mik,mil->mkl", F, F) - np.eye(2))
        S = self._stress_of(E)
        Fdot = None
        if self.beta > 0 and v is not None:
            Fdot = np.einsum("mai,mak->mik", v[self.tris], self.B)
            G = np.einsum("mik,mil->mkl", F, Fdot)
            S = S + self.beta * self._stress_of(0.5 * (G + G.transpose(0, 2, 1)))
        return S, Fdot

    # ForceTerm ----------------------------------------------------------------------------
    def _scaled(self, E):
        """``W ∘ E`` (m, 2, 2) where the stiffness is scaled per triangle, else E."""
        return E if self._W is None else self._W * E

    def _stress_of(self, E):
        """``C_t : E`` per triangle (m, 2, 2) (see ``stretch_scale``)."""
        S = np.einsum("abcd,mcd->mab", self.C, self._scaled(E))
        return self._scaled(S)

    def energy(self, x, t=0.0):
        E = self._scaled(self.green_strain(x))
        return 0.5 * float(np.einsum("m,mab,abcd,mcd->", self.area, E, self.C, E))

    def dissipation(self, x, v):
        if self.beta == 0:
            return 0.0
        F = self.deformation_gradient(x)
        G = np.einsum("mik,mil->mkl", F, np.einsum("mai,mak->mik", v[self.tris], self.B))
        Ed = self._scaled(0.5 * (G + G.transpose(0, 2, 1)))
        return 0.5 * self.beta * float(np.einsum("m,mab,abcd,mcd->", self.area, Ed, self.C, Ed))

    def forces(self, x, v, t=0.0):
        F = self.deformation_gradient(x)
        S, _ = self._stress(F, v)
        P = np.einsum("mik,mkl->mil", F, S)                         # first Piola–Kirchhoff
        f = -self.area[:, None, None] * np.einsum("mil,mal->mai", P, self.B)
        return _scatter(self.tris, f, len(x))

    def _material(self, F, G):
        """``F_iγ C_γαβε G_jε`` (m, 3, 2, 3, 2), with ``C_t`` where scaled."""
        if self._W is not None:
            return np.einsum("mig,mga,gabe,mbe,mje->miajb", F, self._W, self.C, self._W, G,
                             optimize=True)
        return np.einsum("mig,gabe,mje->miajb", F, self.C, G, optimize=True)

    def _to_vertices(self, dPdF):
        """``A0 B_aα dP_iα/dF_jβ B_bβ`` as (m, 9, 9) over vertex-major dofs (a, i)."""
        H = np.einsum("maz,mizjy,mby->maibj", self.B, dPdF, self.B, optimize=True)
        return (self.area[:, None, None, None, None] * H).reshape(-1, 9, 9)

    def jacobian_x(self, x, v, t=0.0, exact=False):
        """``df/dx`` blocks (9 m, 3, 3), per triangle ``-A0 Bᵀ (dP/dF) B`` with
        ``dP_iα/dF_jβ = F_iγ C_γαβε F_jε + δ_ij S_βα`` (material + geometric stiffness).

        ``exact``: the true derivative, adding the viscous stress's position derivative
        ``δ_ij S_v,βα + β F_iγ C_γαβε Ḟ_jε``.

        Otherwise the negative-semi-definite part ``-A0 Bᵀ (F C Fᵀ + δ_ij S₊) B``: the elastic
        stress only, with ``S₊`` the positive part of the 2×2 second Piola–Kirchhoff stress
        (``_positive_part_2x2``). The material term is the Gram matrix ``Dᵀ C_v D`` of the
        strain variations ``D = δE/δx`` (``C_v`` from ``_voigt``, positive definite) and the
        geometric term ``A0 (B S₊ Bᵀ) ⊗ I₃``, so the sum is PSD for every F. It equals the
        exact elastic Hessian wherever the membrane is in tension (S PSD) and only drops the
        negative stiffness of compressed directions: the continuum analogue of clamping a
        compressed spring's transverse stiffness (``solvers.forces.SpringSet``).
        """
        if exact:
            F = self.deformation_gradient(x)
            S, Fdot = self._stress(F, v)
            dPdF = self._material(F, F) + np.einsum("ij,mba->miajb", np.eye(3), S)
            if Fdot is not None:
                dPdF = dPdF + self.beta * self._material(F, Fdot)
            return _blocks(-self._to_vertices(dPdF), 3)
        return self._definite_blocks(x)

    def _definite_blocks(self, x):
        """``-A0 Bᵀ (F C Fᵀ + δ_ij S₊) B`` as (9 m, 3, 3) raw blocks (see ``jacobian_x``),
        computed element-minor (every array ends in the m elements, so each numpy operation
        runs over all elements at once) and transposed to element-major at the end."""
        Bt, Bs = self._B_t, self._B_t_scaled                  # (3 a, 2 α, m)
        m = Bt.shape[2]
        F = np.einsum("iam,agm->igm", x.T[:, self._tris_t], Bt)          # (3 i, 2 γ, m)
        # Green strain (E00, E11, 2 E01) and elastic stress (S00, S11, S01), Voigt
        e = np.stack([0.5 * (np.einsum("im,im->m", F[:, 0], F[:, 0]) - 1.0),
                      0.5 * (np.einsum("im,im->m", F[:, 1], F[:, 1]) - 1.0),
                      np.einsum("im,im->m", F[:, 0], F[:, 1])])
        if self._W is not None:
            e = e * self._voigt_scale
        s00, s11, s01 = self._voigt @ e
        if self._W is not None:
            s00, s11, s01 = (s00, s11, s01) * self._voigt_scale
        s00, s01, s11 = _positive_part_2x2(s00, s01, s11)
        # geometric stiffness A0 (B S₊ Bᵀ)_ab
        T0 = Bs[:, 0] * s00 + Bs[:, 1] * s01                              # (B S₊)_a0
        T1 = Bs[:, 0] * s01 + Bs[:, 1] * s11
        G = T0[:, None] * Bs[None, :, 0] + T1[:, None] * Bs[None, :, 1]   # (3 a, 3 b, m)
        # √A0 δe/δx_ai (Voigt) per vertex dof, (3 v, 3 a, 3 i, m), then R = √C_vᵀ δe
        D = np.empty((3, 3, 3, m))
        np.multiply(Bs[:, None, 0], F[None, :, 0], out=D[0])
        np.multiply(Bs[:, None, 1], F[None, :, 1], out=D[1])
        np.multiply(Bs[:, None, 1], F[None, :, 0], out=D[2])
        D[2] += Bs[:, None, 0] * F[None, :, 1]
        if self._W is not None:
            D *= self._voigt_scale[:, None, None, :]
        R = (self._voigt_root.T @ D.reshape(3, -1)).reshape(3, 3, 3, m)
        H = np.empty((3, 3, 3, 3, m))                                     # (a, b, i, j, m)
        tmp = np.empty_like(H)
        np.multiply(R[0, :, None, :, None], R[0, None, :, None, :], out=H)
        for w in (1, 2):
            H += np.multiply(R[w, :, None, :, None], R[w, None, :, None, :], out=tmp)
        for i in range(3):
            H[:, :, i, i] += G
        out = np.empty((m, 81))
        np.negative(H.reshape(81, m).T, out=out)
        return out.reshape(-1, 3, 3)

    def jacobian_v(self, x, v, t=0.0):
        """``df/dv`` blocks (9 m, 3, 3): ``-β A0 Bᵀ (F C F) B``, symmetric negative
        semi-definite."""
        if self.pattern_v is None:
            return None
        F = self.deformation_gradient(x)
        return _blocks(-self.beta * self._to_vertices(self._material(F, F)), 3)


# --------------------------------------------------------------------------- bending
class _Jet:
    """A scalar per element with its gradient and (optionally) Hessian over 12 inputs:
    ``val`` (h,), ``g`` (h or 1, 12), ``H`` (h or 1, 12, 12) or None for zero. Exact second-
    order forward differentiation of the dihedral angle, so the Hessian needs no hand-derived
    formula (and is tested against finite differences)."""

    __slots__ = ("val", "g", "H")

    def __init__(self, val, g, H=None):
        self.val, self.g, self.H = val, g, H

    @staticmethod
    def _add_h(a, b, sign=1.0):
        if a is None:
            return None if b is None else sign * b
        return a if b is None else a + sign * b

    def __add__(self, o):
        return _Jet(self.val + o.val, self.g + o.g, self._add_h(self.H, o.H))

    def __sub__(self, o):
        return _Jet(self.val - o.val, self.g - o.g, self._add_h(self.H, o.H, -1.0))

    def mul(self, o, hessian):
        g = self.val[:, None] * o.g + o.val[:, None] * self.g
        H = None
        if hessian:
            H = self.g[:, :, None] * o.g[:, None, :]
            H = H + np.swapaxes(H, 1, 2)
            if o.H is not None:
                H = H + self.val[:, None, None] * o.H
            if self.H is not None:
                H = H + o.val[:, None, None] * self.H
        return _Jet(self.val * o.val, g, H)

    def chain(self, f, df, d2f, hessian):
        """``f(self)`` given the values of f, f', f''."""
        H = None
        if hessian:
            H = d2f[:, None, None] * (self.g[:, :, None] * self.g[:, None, :])
            if self.H is not None:
                H = H + df[:, None, None] * self.H
        return _Jet(f, df[:, None] * self.g, H)


def _cross(a, b, hess):
    return [a[1].mul(b[2], hess) - a[2].mul(b[1], hess),
            a[2].mul(b[0], hess) - a[0].mul(b[2], hess),
            a[0].mul(b[1], hess) - a[1].mul(b[0], hess)]


def _dot(a, b, hess):
    return a[0].mul(b[0], hess) + a[1].mul(b[1], hess) + a[2].mul(b[2], hess)


def _atan2(y: _Jet, x: _Jet, hessian: bool) -> _Jet:
    r2 = x.val**2 + y.val**2
    fy, fx = x.val / r2, -y.val / r2
    g = fy[:, None] * y.g + fx[:, None] * x.g
    H = None
    if hessian:
        r4 = r2**2
        fyy, fxx, fxy = -2 * x.val * y.val / r4, 2 * x.val * y.val / r4, (y.val**2 - x.val**2) / r4
        gy, gx = y.g, x.g
        H = (fyy[:, None, None] * gy[:, :, None] * gy[:, None, :]
             + fxx[:, None, None] * gx[:, :, None] * gx[:, None, :]
             + fxy[:, None, None] * (gx[:, :, None] * gy[:, None, :]
                                     + gy[:, :, None] * gx[:, None, :]))
        for c, Hc in ((fy, y.H), (fx, x.H)):
            if Hc is not None:
                H = H + c[:, None, None] * Hc
    return _Jet(np.arctan2(y.val, x.val), g, H)


_ONEHOT = np.eye(9)
# (e, d2, d3) = L x over the stacked hinge coordinates (x0, x1, x2, x3)
_EDGE_MAP = np.kron(np.array([[-1.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 1.0, 0.0],
                              [-1.0, 0.0, 0.0, 1.0]]), np.eye(3))      # (9, 12)


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def dihedral_angles(x: np.ndarray, hinges: np.ndarray, order: int = 0):
    """Signed dihedral angles of hinges ``(e0, e1, o0, o1)`` (h, 4), in rad, 0 when flat.

    With ``e = x1 - x0``, ``d2 = x2 - x0``, ``d3 = x3 - x0`` and the wing normals
    ``N0 = e × d2``, ``N1 = d3 × e``: ``θ = atan2((N0 × N1)·ê, N0·N1)``, evaluated through the
    identities ``(N0 × N1)·ê = -|e| e·(d2 × d3)`` and
    ``N0·N1 = (e·d2)(e·d3) - |e|² d2·d3``. ``order`` 1 or 2 also returns the gradient (h, 12)
    over the stacked hinge coordinates, and 2 the Hessian (h, 12, 12).

    Order 1 uses the closed-form gradient (Bridson, Marino & Fedkiw 2003): the wing vertices
    move θ along their triangle normals by the inverse of their heights over the edge,
    ``∇₂θ = -|e| N0/|N0|²``, ``∇₃θ = -|e| N1/|N1|²``, and the edge vertices take the opposite
    in the proportions ``αᵢ = dᵢ·e/|e|²`` of the wing vertices' projections on the edge,
    ``∇₁θ = -(α₂ ∇₂θ + α₃ ∇₃θ)``, ``∇₀θ = -(∇₁θ + ∇₂θ + ∇₃θ)``.
    Order 2 differentiates forward to second order in the nine edge-vector coordinates
    (``_Jet``), then maps by the constant ``L``: ``g L``, ``Lᵀ H L``; its gradient equals the
    closed form to round-off (tested).
    """
    if order >= 2:
        return _dihedral_jet(x, hinges)
    X = x[hinges]                                   # (h, 4, 3)
    x0 = X[:, 0]
    e, d2, d3 = X[:, 1] - x0, X[:, 2] - x0, X[:, 3] - x0
    ee = _dot3(e, e)
    le = np.sqrt(ee)
    theta = np.arctan2(-le * _dot3(e, np.cross(d2, d3)),
                       _dot3(e, d2) * _dot3(e, d3) - ee * _dot3(d2, d3))
    if order == 0:
        return theta
    N0, N1 = np.cross(e, d2), np.cross(d3, e)
    g = np.empty((len(X), 4, 3))
    # a wing collapsing onto the edge line has no normal: its height floored at 1e-3 |e|
    # (|N|² at 1e-6 |e|⁴), so that the gradient stays bounded and vanishes with N rather
    # than going to inf and NaN (a legal state: an inverted triangle passes through it)
    floor = 1e-6 * ee * ee
    for wing, N in ((2, N0), (3, N1)):
        den = np.maximum(_dot3(N, N), floor)   # 0 only for a zero-length edge (le = 0)
        g[:, wing] = (-le / np.where(den > 0, den, 1.0))[:, None] * N
    ee = np.where(ee > 0, ee, 1.0)   # (a zero-length edge: its hinge has g = 0 already)
    g[:, 1] = -((_dot3(d2, e) / ee)[:, None] * g[:, 2] + (_dot3(d3, e) / ee)[:, None] * g[:, 3])
    g[:, 0] = -(g[:, 1] + g[:, 2] + g[:, 3])
    return theta, g.reshape(-1, 12)


def _dihedral_jet(x: np.ndarray, hinges: np.ndarray):
    """``dihedral_angles(x, hinges, order=2)`` by second-order forward differentiation."""
    hess = True                                     # the _Jet operations' Hessian switch
    X = x[hinges]                                   # (h, 4, 3)
    D = [X[:, 1] - X[:, 0], X[:, 2] - X[:, 0], X[:, 3] - X[:, 0]]
    e, d2, d3 = ([_Jet(D[a][:, k], _ONEHOT[3 * a + k][None, :]) for k in range(3)]
                 for a in range(3))
    ee = _dot(e, e, hess)
    le = np.sqrt(ee.val)
    elen = ee.chain(le, 0.5 / le, -0.25 / le**3, hess)
    y = elen.mul(_dot(e, _cross(d2, d3, hess), hess), hess)
    y = _Jet(-y.val, -y.g, None if y.H is None else -y.H)
    xx = _dot(e, d2, hess).mul(_dot(e, d3, hess), hess) - ee.mul(_dot(d2, d3, hess), hess)
    theta = _atan2(y, xx, hess)
    return theta.val, theta.g @ _EDGE_MAP, _EDGE_MAP.T @ theta.H @ _EDGE_MAP


class HingeBending(ForceTerm):
    """Discrete-shell bending on interior edges (Grinspun, Hirani, Desbrun & Schröder 2003,
    "Discrete shells"; Bridson, Marino & Fedkiw 2003).

    ``U = Σ_hinges ½ k w (θ - θ̄)²`` with ``w = |ē|² / (Ā0 + Ā1)`` from the rest edge length
    and the two rest triangle areas; for a sheet bent to a cylinder of curvature κ this tends to
    ``½ k κ² · area`` (k the bending rigidity in N·m, as in the presets; the cylinder test in
    tests/test_fem.py checks it) for folds along a grid's axes or its diagonals, but not
    across them: on a grid cut along one diagonal, a fold whose axis is the other diagonal
    costs 2.97× that at 81², and refining does not help (a review's measurement; hinge
    energies depend on the triangulation where triangles are not equilateral). ``θ`` is the
    signed dihedral angle of ``dihedral_angles``
    and ``θ̄`` the rest angle (taken from the rest shape, or given).

    Damping (optional) is stiffness-proportional on the fold rate: ``R = ½ β k w θ̇²``.

    Plasticity (optional, ``plastic`` where ``yield_angle`` and a positive ``rate`` are given):
    ``update_plasticity(x, dt)``, called by the integrators after each step, moves θ̄ toward θ
    wherever ``|θ - θ̄|`` exceeds ``yield_angle``, by ``min(1, rate·dt)`` of the excess, so a
    crease sets in over about ``1/rate`` seconds. θ̄ is the only state a term changes
    (``get_state``); the Jacobian pattern does not depend on it.

    Parameters
    ----------
    hinges : (h, 4) int, rows ``(e0, e1, o0, o1)`` as from ``solvers.mesh.interior_hinges``.
    rest : (n, 3) rest positions in m.
    stiffness : bending rigidity k in N·m, >= 0, a scalar or one per hinge (h,).
    damping : β in s, >= 0.
    rest_angle : (h,) rest angles in rad, or None for those of ``rest``.
    yield_angle : plastic yield in rad (> 0), or None for purely elastic bending.
    rate : plastic flow rate in 1/s, >= 0.
    offset : the term acts on vertices ``offset + hinges`` of the full state; ``rest`` is
        indexed by ``hinges``.
    rest_area : (h,) the two wings' rest areas summed (m²), for hinges whose wings do not
        meet at rest (across an open seam); default from ``rest``.
    compiled : None, True or False: forces by the numba kernel (None: where available; the
        vectorized numpy version is the oracle, equal to round-off).
    """

    name = "hinge_bending"

    def __init__(self, hinges, rest, stiffness, damping=0.0, rest_angle=None,
                 yield_angle=None, rate=0.0, offset=0, rest_area=None, compiled=None):
        self.compiled = kernels.use_compiled(compiled)
        local = np.ascontiguousarray(hinges, np.int64).reshape(-1, 4)
        self.hinges = local + int(offset)
        rest = np.asarray(rest, np.float64)
        stiffness = np.asarray(stiffness, np.float64)
        if np.any(stiffness < 0) or damping < 0 or rate < 0:
            raise ValueError("hinge_bending: stiffness, damping and rate must be non-negative")
        if yield_angle is not None and not yield_angle > 0:
            raise ValueError("hinge_bending: yield_angle must be positive")
        X = rest[local]
        e = X[:, 1] - X[:, 0]
        a0 = 0.5 * np.linalg.norm(np.cross(e, X[:, 2] - X[:, 0]), axis=1)
        a1 = 0.5 * np.linalg.norm(np.cross(e, X[:, 3] - X[:, 0]), axis=1)
        area = a0 + a1 if rest_area is None else np.asarray(rest_area, np.float64)
        if np.any(area <= 0):
            raise ValueError("hinge_bending: hinge with zero rest area")
        self.k = stiffness * np.einsum("ij,ij->i", e, e) / area
        self.beta = float(damping)
        self.rest_angle = (dihedral_angles(rest, local) if rest_angle is None else
                           np.broadcast_to(np.asarray(rest_angle, np.float64),
                                           (len(self.hinges),)).copy())
        self.yield_angle = yield_angle
        self.rate = float(rate)
        self.plastic = yield_angle is not None and self.rate > 0
        self.pattern_x = _element_pattern(self.hinges)
        self.pattern_v = self.pattern_x if self.beta > 0 else None

    def _rate(self, g, v):
        return np.einsum("hk,hk->h", g, v[self.hinges].reshape(-1, 12))

    def energy(self, x, t=0.0):
        d = dihedral_angles(x, self.hinges) - self.rest_angle
        return 0.5 * float(np.sum(self.k * d**2))

    def dissipation(self, x, v):
        if self.beta == 0:
            return 0.0
        _, g = dihedral_angles(x, self.hinges, order=1)
        return 0.5 * self.beta * float(np.sum(self.k * self._rate(g, v) ** 2))

    def forces(self, x, v, t=0.0):
        if self.compiled:
            out = np.zeros((len(x), 3))
            with_v = self.beta > 0 and v is not None
            kernels.hinge_forces(np.ascontiguousarray(x, np.float64),
                                 np.ascontiguousarray(v, np.float64) if with_v else x,
                                 self.hinges, self.k, self.rest_angle, self.beta, with_v, out)
            return out
        theta, g = dihedral_angles(x, self.hinges, order=1)
        s = self.k * (theta - self.rest_angle)
        if self.beta > 0 and v is not None:
            s = s + self.beta * self.k * self._rate(g, v)
        return _scatter(self.hinges, (-s[:, None] * g).reshape(-1, 4, 3), len(x))

    def jacobian_x(self, x, v, t=0.0, exact=False):
        """``df/dx`` blocks (16 h, 3, 3).

        ``exact``: ``-k w (∇θ ∇θᵀ + (θ - θ̄) ∇²θ)`` per hinge plus the damping force's position
        derivative ``-β k w (∇θ (∇²θ v)ᵀ + θ̇ ∇²θ)``.

        Otherwise the Gauss–Newton part ``-k w ∇θ ∇θᵀ``: negative semi-definite (rank one),
        exact at the rest angle, and needing only the gradient of θ, not its Hessian. The
        dropped ``(θ - θ̄) ∇²θ`` is indefinite and grows with the fold away from θ̄."""
        if not exact:
            _, g = dihedral_angles(x, self.hinges, order=1)
            g = g.reshape(-1, 4, 3)
            # block (a, b) entry (i, j) = -k g_ai g_bj, laid out as 9-vectors per block so
            # the outer product runs over 9 contiguous entries, not 3 x 3
            kg = np.repeat(-self.k[:, None, None] * g, 3, axis=2)       # (h, a, 9): g_ai
            return (kg[:, :, None] * np.tile(g, (1, 1, 3))[:, None]).reshape(-1, 3, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            theta, g, Hth = dihedral_angles(x, self.hinges, order=2)
        # a wing collapsed onto its edge has no second derivative either: left out
        bad = ~(np.isfinite(g).all(axis=1) & np.isfinite(Hth).all(axis=(1, 2)))
        if bad.any():
            g, Hth = np.where(bad[:, None], 0.0, g), np.where(bad[:, None, None], 0.0, Hth)
        s = theta - self.rest_angle
        H = self.k[:, None, None] * (g[:, :, None] * g[:, None, :] + s[:, None, None] * Hth)
        if self.beta > 0:
            ve = v[self.hinges].reshape(-1, 12)
            Hv = np.einsum("hkl,hl->hk", Hth, ve)
            H = H + (self.beta * self.k)[:, None, None] * (
                g[:, :, None] * Hv[:, None, :] + self._rate(g, v)[:, None, None] * Hth)
        return _blocks(-H, 4)

    def jacobian_v(self, x, v, t=0.0):
        """``df/dv`` blocks (16 h, 3, 3): ``-β k w ∇θ ∇θᵀ``."""
        if self.pattern_v is None:
            return None
        _, g = dihedral_angles(x, self.hinges, order=1)
        return _blocks(-(self.beta * self.k)[:, None, None] * (g[:, :, None] * g[:, None, :]), 4)

    def update_plasticity(self, x: np.ndarray, dt: float) -> None:
        """Let the rest angles creep toward the current ones beyond the yield (see class)."""
        if not self.plastic:
            return
        d = dihedral_angles(x, self.hinges) - self.rest_angle
        excess = np.maximum(np.abs(d) - self.yield_angle, 0.0)
        self.rest_angle += min(1.0, self.rate * dt) * np.sign(d) * excess

    def get_state(self) -> dict[str, np.ndarray]:
        """``rest_angle`` (h,) in rad where ``plastic`` (it creeps); else nothing."""
        return {"rest_angle": self.rest_angle.copy()} if self.plastic else {}

    def set_state(self, saved: Mapping[str, np.ndarray]) -> None:
        if not self.plastic:
            super().set_state(saved)
            return
        if set(saved) != {"rest_angle"}:
            raise ValueError(f"{self.name}: expected the state rest_angle, got {sorted(saved)}")
        angle = np.asarray(saved["rest_angle"], np.float64)
        if angle.shape != self.rest_angle.shape:
            raise ValueError(f"{self.name}: rest_angle of shape {angle.shape}, expected "
                             f"{self.rest_angle.shape}")
        self.rest_angle = angle.copy()


def continuum_terms(mesh: TriMesh, *, warp: float, weft: float, shear: float, bend: float,
                    poisson: float = 0.0, damping: float = 0.0,
                    yield_angle: float | None = None, plastic_rate: float = 0.0,
                    triangles: np.ndarray | None = None, offset: int = 0,
                    n_total: int | None = None, stretch_scale: np.ndarray | None = None,
                    shear_scale: np.ndarray | None = None,
                    bend_scale: np.ndarray | None = None) -> list[ForceTerm]:
    """The continuum cloth force terms of a mesh: a ``Membrane`` and a ``HingeBending``.

    Parameters
    ----------
    mesh : the rest mesh (its UVs, where present, orient the warp: per triangle corner where
        it has them, so UV seams are honoured).
    warp, weft, shear : membrane stiffness in N/m (see ``Membrane``).
    bend : bending rigidity in N·m (0 switches bending off).
    poisson : warp–weft coupling ratio in [0, 1).
    damping : stiffness-proportional damping β in s, for membrane and bending alike.
    yield_angle, plastic_rate : bending plasticity (rad, 1/s); None = elastic.
    triangles : the triangles to cover, default all of ``mesh``.
    offset : where ``mesh``'s vertices start in the full state (a garment's mesh inside a
        merged scene); the terms index vertices ``offset + i``.
    n_total : vertex count of the full state, only checked (forces take it from ``x``).
    stretch_scale, shear_scale : (m,) factors per triangle on warp and weft / on shear
        (``Membrane``), or None.
    bend_scale : (h,) factors per hinge of ``interior_hinges(triangles)``, or None.
    """
    tris = mesh.triangles if triangles is None else np.asarray(triangles, np.int64)
    if n_total is not None and offset + mesh.n_vertices > n_total:
        raise ValueError(f"garment vertices {offset}..{offset + mesh.n_vertices - 1} lie "
                         f"outside a state of {n_total} vertices")
    uvs = mesh.uvs
    if mesh.corner_uvs is not None and triangles is None:
        uvs = mesh.corner_uvs
    terms: list[ForceTerm] = [Membrane(tris, mesh.rest, warp, weft, shear, poisson, damping,
                                       uvs=uvs, offset=offset, stretch_scale=stretch_scale,
                                       shear_scale=shear_scale)]
    hinges = interior_hinges(tris)
    if bend > 0 and len(hinges):
        k = bend if bend_scale is None else bend * np.asarray(bend_scale, np.float64)
        terms.append(HingeBending(hinges, mesh.rest, k, damping, yield_angle=yield_angle,
                                  rate=plastic_rate, offset=offset))
    return terms
