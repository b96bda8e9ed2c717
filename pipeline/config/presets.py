"""Material presets in SI units.

Each preset gives an areal density and membrane/bending moduli per unit width, i.e. what the
config's ``moduli`` material form holds; the scene builder converts moduli to spring constants.

Sources and honesty
-------------------
*Woven fabrics* (silk, cotton, wool, polyester, denim): bending and shear values are taken from
the ranges of Kawabata Evaluation System (KES-F) measurements reported in the cloth-simulation
literature (Breen, House & Wozny 1994, "Predicting the drape of woven cloth using interacting
particles"; Volino & Magnenat-Thalmann, "Virtual Clothing", 2000; Wang, O'Brien & Ramamoorthi
2011, "Data-driven elastic models for cloth: modeling and measurement") and converted with

* bending rigidity B: 1 gf cm^2/cm = 9.807e-5 N m (typical KES B: 0.01-0.05 for silk,
  0.05-0.2 for shirting cotton, 0.5-2 for denim);
* shear rigidity G: 1 gf/(cm deg) = 56.2 N/m per radian (typical KES G: 0.2-0.5 for silk,
  0.5-1.5 for cotton, 2-5 for denim).

The *stretch* values are order-of-magnitude estimates of the initial (low-strain) tensile
stiffness per unit width; woven fabrics are strongly nonlinear in tension and a single linear
number is only a simulation proxy (Wang et al. 2011 fit piecewise-linear curves instead).

*Leather* and *rubber* are treated as isotropic thin plates of Young's modulus E, Poisson ratio
nu and thickness h: stretch = E h, shear = E h / (2 (1 + nu)), bend = E h^3 / (12 (1 - nu^2)).
Leather: E ~ 20 MPa, nu ~ 0.4, h ~ 1.2 mm (order of magnitude; leathers vary by 10x).
Natural rubber sheet: E ~ 1.5 MPa, nu ~ 0.5, h ~ 0.9 mm.

*Areal densities* are typical fabric weights: silk ~0.05-0.08, cotton ~0.15-0.25, wool
~0.2-0.4, denim ~0.3-0.45, leather ~0.6-1.2 (thickness x ~850 kg/m^3), rubber ~1.0 kg/m^2
(0.9 mm x ~1100 kg/m^3).

*Damping* is a dimensionless ratio of critical damping per spring. It is a numerical tuning
choice (0.01-0.05 looks like cloth), not a measured material property.

Continuum model (``model: continuum``)
--------------------------------------
The same moduli drive ``solvers.fem``: ``warp = weft = stretch``, ``shear = shear``,
``bend = bend`` and ``poisson = 0`` unless the material's ``continuum`` block says otherwise
(``ContinuumConfig.parameters``). The spring damping ratio has no continuum meaning and is not
used; the continuum damping is a time in s (``continuum.damping``). ``as_continuum`` gives the
full plane-stress values instead: for the isotropic plates ``warp = weft = E h / (1 - nu^2)``
and ``poisson = nu``; the woven fabrics stay at ``warp = weft = stretch``, ``poisson = 0``
(their warp/weft difference is not in the sources above).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MaterialPreset:
    """A named cloth material in SI units.

    Attributes
    ----------
    name : str
        Preset name as written in shot configs.
    density : float
        Areal density in kg/m^2.
    stretch : float
        In-plane stretch stiffness per unit width in N/m.
    shear : float
        In-plane shear stiffness per unit width in N/m (per radian of shear angle).
    bend : float
        Bending rigidity in N m (bending moment per unit width per unit curvature).
    damping : float
        Damping ratio (dimensionless): the fraction of critical damping of each spring.
    note : str
        Where the numbers come from and how trustworthy they are.
    poisson : float
        Poisson ratio (dimensionless) of the isotropic plates; 0 for the woven fabrics.
    """

    name: str
    density: float
    stretch: float
    shear: float
    bend: float
    damping: float
    note: str
    poisson: float = 0.0

    def as_material(self) -> dict:
        """The preset as a ``moduli``-style material mapping (config form, SI units)."""
        return {
            "preset": self.name,
            "model": "springs",
            "density": self.density,
            "moduli": {
                "stretch": self.stretch,
                "shear": self.shear,
                "bend": self.bend,
                "damping": self.damping,
            },
        }


    def as_continuum(self) -> dict:
        """The preset's ``continuum`` block (N/m, N m): plane-stress stiffness C11, C22 and the
        coupling ratio C12 / sqrt(C11 C22) (see the module docstring)."""
        c11 = self.stretch / (1.0 - self.poisson**2)
        return {"warp": c11, "weft": c11, "shear": self.shear, "bend": self.bend,
                "poisson": self.poisson}


def _plate(name: str, density: float, e: float, nu: float, h: float, damping: float,
           note: str) -> MaterialPreset:
    """Moduli of an isotropic thin plate of Young's modulus ``e`` [Pa], thickness ``h`` [m]."""
    return MaterialPreset(
        name=name,
        density=density,
        stretch=e * h,
        shear=e * h / (2.0 * (1.0 + nu)),
        bend=e * h**3 / (12.0 * (1.0 - nu**2)),
        damping=damping,
        note=note,
        poisson=nu,
    )


PRESETS: dict[str, MaterialPreset] = {
    p.name: p
    for p in (
        MaterialPreset(
            "silk", density=0.07, stretch=500.0, shear=15.0, bend=2.5e-6, damping=0.02,
            note="KES B ~0.025 gf cm^2/cm, G ~0.3 gf/(cm deg); stretch order of magnitude",
        ),
        MaterialPreset(
            "polyester", density=0.12, stretch=2000.0, shear=25.0, bend=6e-6, damping=0.02,
            note="light woven polyester; KES-range B and G; stretch order of magnitude",
        ),
        MaterialPreset(
            "cotton", density=0.2, stretch=1500.0, shear=40.0, bend=1e-5, damping=0.02,
            note="shirting cotton, KES B ~0.1 gf cm^2/cm, G ~0.7 gf/(cm deg); "
            "stretch order of magnitude",
        ),
        MaterialPreset(
            "wool", density=0.3, stretch=800.0, shear=30.0, bend=3e-5, damping=0.03,
            note="woven wool suiting, KES B ~0.3 gf cm^2/cm; stretch order of magnitude",
        ),
        MaterialPreset(
            "denim", density=0.4, stretch=8000.0, shear=180.0, bend=1e-4, damping=0.03,
            note="KES B ~1 gf cm^2/cm, G ~3 gf/(cm deg); stretch order of magnitude",
        ),
        _plate(
            "leather", density=1.0, e=20e6, nu=0.4, h=1.2e-3, damping=0.05,
            note="isotropic plate, E ~20 MPa, h ~1.2 mm: order-of-magnitude estimate",
        ),
        _plate(
            "rubber", density=1.0, e=1.5e6, nu=0.5, h=0.9e-3, damping=0.05,
            note="natural rubber sheet, E ~1.5 MPa, h ~0.9 mm",
        ),
    )
}

__all__ = ["PRESETS", "MaterialPreset"]
