"""The YAML shot config: parsed once into frozen, typed, unit-documented objects.

``load_config`` is the only entry point the rest of the pipeline should use: it reads the YAML,
applies ``--set`` overrides, validates everything (including mesh files and pin ranges) and
returns a frozen ``ShotConfig``. Every problem becomes a ``ConfigError`` that names the file,
the line and the key path, e.g.::

    shot.yaml:14: garments.0.material.springs.bend.stiffness: Input should be greater than 0

Units are SI throughout (m, kg, s, N); each field's description states its unit and the JSON
Schema from ``config_schema()`` carries them to editors.

Grid conventions (shared with the scene builder)
------------------------------------------------
A grid garment has ``resolution = (nx, ny)`` vertices along its *first* and *second* axis:
``plane: xy`` -> (x, y), ``xz`` -> (x, z), ``yz`` -> (y, z). Pin names always say ``x`` for the
first axis and ``y`` for the second, whatever the plane. Vertex ``(i, j)`` has index
``j * nx + i`` and rest position ``origin + i * size[0] / (nx - 1) * e1 + j * size[1] / (ny - 1)
* e2``; ``GridConfig.vertex_positions()`` computes exactly this.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
import os
import re
import types
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import numpy as np
import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    GetJsonSchemaHandler,
    Strict,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import core_schema as cs

from pipeline.curves import Curve, Gusts
from pipeline.meshes import USD_SUFFIXES, MeshError, load_mesh
from pipeline.presets import PRESETS

# --------------------------------------------------------------------------- errors
KeyPath = tuple[str | int, ...]


class ConfigError(Exception):
    """An invalid shot config.

    Attributes
    ----------
    file : str
        The config file as given to ``load_config``.
    line : int or None
        1-based line in ``file``, or None when unknown or when the value came from ``--set``.
    key_path : str
        Dotted path of the offending key, e.g. ``garments.0.material.density`` (empty for
        file-level problems such as YAML syntax errors).
    message : str
        What is wrong.
    from_override : bool
        Whether the offending value came from a ``--set`` override.
    errors : list of ConfigError
        All problems found (this error first); ``[self]`` for a single one. ``str()`` shows
        each on its own line as ``<file>:<line>: <key_path>: <message>``.
    """

    def __init__(
        self,
        file: str,
        line: int | None,
        key_path: str,
        message: str,
        *,
        from_override: bool = False,
        errors: Sequence[ConfigError] | None = None,
    ) -> None:
        self.file = str(file)
        self.line = line
        self.key_path = key_path
        self.message = message
        self.from_override = from_override
        self.errors: list[ConfigError] = list(errors) if errors else [self]
        super().__init__(self.file, line, key_path, message)

    def __reduce__(self):  # picklable despite the keyword-only arguments (dask workers)
        state = {"from_override": self.from_override, "errors": self.errors}
        return (type(self), (self.file, self.line, self.key_path, self.message), state)

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)

    def one_line(self) -> str:
        """This error alone, formatted as ``<file>:<line>: <key_path>: <message>``."""
        head = self.file if self.line is None else f"{self.file}:{self.line}"
        text = f"{head}: {self.key_path}: {self.message}" if self.key_path else \
            f"{head}: {self.message}"
        return text + " (from --set)" if self.from_override else text

    def __str__(self) -> str:
        return "\n".join(e.one_line() for e in self.errors)

    @classmethod
    def collect(cls, errors: Sequence[ConfigError]) -> ConfigError:
        """One error carrying all of ``errors`` (sorted by line), headed by the first."""
        errors = sorted(errors, key=lambda e: (e.line is None, e.line or 0))
        first = errors[0]
        return cls(first.file, first.line, first.key_path, first.message,
                   from_override=first.from_override, errors=errors)


class _At(ValueError):
    """A validation failure located ``where`` below the model whose validator raised it."""

    def __init__(self, where: KeyPath, message: str) -> None:
        super().__init__(message)
        self.where = tuple(where)


def _unknown(kind: str, name: str, known: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(known), n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else f"; known: {', '.join(sorted(known))}"
    return f"unknown {kind} '{name}'{hint}"


# --------------------------------------------------------------------------- field types
Float = Annotated[float, Strict()]
Int = Annotated[int, Strict()]
PositiveFloat = Annotated[float, Strict(), Field(gt=0.0)]
NonNegativeFloat = Annotated[float, Strict(), Field(ge=0.0)]
Vec3 = tuple[Float, Float, Float]
Identifier = Annotated[str, Strict(), Field(pattern=r"^[A-Za-z0-9_.-]+$")]
OutputFormat = Literal["npz", "usd", "usda", "pc2", "rerun", "preview"]
Edge = Literal["x_min", "x_max", "y_min", "y_max"]


def _vec3_curve(c: Curve) -> Curve:
    if c.dim != 3:
        raise ValueError("expected a 3-vector or a keyframed curve of 3-vectors")
    return c


def _scalar_curve(c: Curve) -> Curve:
    if c.is_vector:
        raise ValueError("expected a number or a keyframed curve of numbers")
    return c


Vec3Curve = Annotated[Curve, AfterValidator(_vec3_curve)]
ScalarCurve = Annotated[Curve, AfterValidator(_scalar_curve)]


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


# --------------------------------------------------------------------------- shot-level
class FrameRange(_Model):
    """The shot's frame range; frame ``start`` is the rest state at ``t = 0``."""

    start: Int = Field(description="First frame number (frames).")
    end: Int = Field(description="Last frame number (frames), > start.")

    @field_validator("end")
    @classmethod
    def _after_start(cls, end: int, info: ValidationInfo) -> int:
        start = info.data.get("start")
        if start is not None and end <= start:
            raise ValueError(f"end ({end}) must be greater than start ({start}): the frame "
                             "range must hold at least two frames")
        return end

    @property
    def count(self) -> int:
        """Number of frames, ``end - start + 1``."""
        return self.end - self.start + 1


class IntegratorConfig(_Model):
    """Time integrator and linear/nonlinear solver settings."""

    name: str = Field(
        "backward_euler",
        description="Integrator name: a key of solvers.integrators.INTEGRATORS.",
    )
    linear_solver: Literal["auto", "direct", "cg", "pardiso"] = Field(
        "auto", description="Linear solver for implicit integrators (dimensionless choice)."
    )
    tolerance: PositiveFloat = Field(
        1.0e-6, description="Linear solver relative residual tolerance (dimensionless)."
    )
    max_iterations: Annotated[int, Strict(), Field(ge=1)] = Field(
        1000, description="Linear solver iteration cap (count)."
    )
    newton_tolerance: PositiveFloat = Field(
        1.0e-6, description="Relative Newton tolerance for implicit_euler_newton (dimensionless)."
    )
    max_newton_iterations: Annotated[int, Strict(), Field(ge=1)] = Field(
        50, description="Newton iteration cap (count)."
    )
    strain_limit: NonNegativeFloat = Field(
        0.1, description="Implicit integrators: after each step, project structural springs "
        "and membrane triangles (largest principal stretch) onto strain <= this "
        "(dimensionless; 0.1 = 10 % stretch, Provot 1995 / Goldenthal et al. 2007 fast "
        "projection); 0 = off."
    )
    iterations: Annotated[int, Strict(), Field(ge=1)] = Field(
        10, description="Iterations per step for iterative-in-time integrators, e.g. "
        "projective dynamics (count)."
    )

    @field_validator("name")
    @classmethod
    def _registered(cls, name: str) -> str:
        from solvers.integrators import INTEGRATORS  # lazy: solvers may be mid-rewrite

        if name not in INTEGRATORS:
            raise ValueError(_unknown("integrator", name, INTEGRATORS))
        return name


class MonitorConfig(_Model):
    """Divergence detection thresholds."""

    max_strain: PositiveFloat = Field(
        1.0, description="Structural spring strain (dimensionless, 1.0 = stretched by 100 %) "
        "beyond which the run counts as diverged."
    )
    max_speed: PositiveFloat = Field(
        100.0, description="Speed in m/s: kinetic energy above 1/2 * M_total * max_speed^2 "
        "counts as diverged."
    )


# --------------------------------------------------------------------------- geometry
class GridConfig(_Model):
    """A regular rectangular grid garment (see the module docstring for the vertex order)."""

    size: tuple[PositiveFloat, PositiveFloat] = Field(
        description="Extent along the grid's first and second axis in m."
    )
    resolution: tuple[Annotated[int, Strict(), Field(ge=2)],
                      Annotated[int, Strict(), Field(ge=2)]] = Field(
        description="Vertices per side (count) along the first and second axis, each >= 2."
    )
    origin: Vec3 = Field(
        (0.0, 0.0, 0.0), description="Position of the minimum corner (vertex 0) in m."
    )
    plane: Literal["xy", "xz", "yz"] = Field(
        "xy", description="World axes spanned by the grid: first axis, second axis."
    )

    @property
    def vertex_count(self) -> int:
        """``nx * ny``."""
        return self.resolution[0] * self.resolution[1]

    @property
    def axes(self) -> tuple[int, int]:
        """World axis indices (0 = x, 1 = y, 2 = z) of the grid's first and second axis."""
        return {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}[self.plane]

    def vertex_positions(self) -> np.ndarray:
        """Rest positions in m, shape ``(nx * ny, 3)``; vertex ``(i, j)`` at row ``j*nx + i``."""
        nx, ny = self.resolution
        a, b = self.axes
        u = np.linspace(0.0, self.size[0], nx)
        v = np.linspace(0.0, self.size[1], ny)
        x = np.tile(np.asarray(self.origin, dtype=np.float64), (nx * ny, 1))
        x[:, a] += np.tile(u, ny)
        x[:, b] += np.repeat(v, nx)
        return x

    def grid_ij(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-vertex grid coordinates ``(i, j)``, each shape ``(nx * ny,)``."""
        nx, ny = self.resolution
        k = np.arange(nx * ny)
        return k % nx, k // nx


class MeshConfig(_Model):
    """A garment whose rest shape is read from a mesh file."""

    path: Path = Field(
        description="OBJ (or other meshio format) or USD file; relative paths resolve against "
        "the config file's directory."
    )
    prim: str | None = Field(
        None, description="USD only: path of the UsdGeom.Mesh prim (default: the first mesh)."
    )
    scale: PositiveFloat = Field(
        1.0, description="Uniform scale from file units to m (dimensionless), e.g. 0.01 for cm."
    )

    @field_validator("path")
    @classmethod
    def _exists(cls, path: Path, info: ValidationInfo) -> Path:
        base = Path((info.context or {}).get("base_dir", "."))
        path = (base / path.expanduser()).resolve()
        if not path.is_file():
            raise ValueError(f"mesh file not found: {path}")
        if not os.access(path, os.R_OK):
            raise ValueError(f"mesh file is not readable: {path}")
        return path

    @model_validator(mode="after")
    def _prim_needs_usd(self) -> MeshConfig:
        if self.prim is not None and self.path.suffix.lower() not in USD_SUFFIXES:
            raise _At(("prim",), f"'prim' only applies to USD files, not {self.path.name}")
        return self


# --------------------------------------------------------------------------- pins
class Box(_Model):
    """An axis-aligned box; vertices whose rest position lies inside (inclusive) are selected."""

    min: Vec3 = Field(description="Minimum corner in m.")
    max: Vec3 = Field(description="Maximum corner in m, >= min on every axis.")

    @field_validator("max")
    @classmethod
    def _ordered(cls, hi: tuple, info: ValidationInfo) -> tuple:
        lo = info.data.get("min")
        if lo is not None and any(h < l for h, l in zip(hi, lo, strict=True)):
            raise ValueError(f"max {list(hi)} must be >= min {list(lo)} on every axis")
        return hi


class PinMotion(_Model):
    """Prescribed motion of a pin group, added to the pinned vertices' rest positions."""

    translate: Vec3Curve = Field(
        description="Offset in m: a 3-vector or {keys: [[frame, [x, y, z]], ...], "
        "interpolation}. Use pipeline.curves.make_translation to evaluate it in seconds."
    )


# Tolerance in m when testing rest positions against a pin box, so a box face lying exactly on
# a row of grid vertices selects that row despite rounding.
BOX_TOLERANCE = 1e-9


class PinConfig(_Model):
    """One group of pinned vertices: exactly one of corner, edge, indices or box.

    ``corner`` and ``edge`` are for grid garments only; their ``x``/``y`` name the grid's first
    and second axis whatever its plane (e.g. for ``plane: xz``, ``y_max`` is the top row in z).
    """

    corner: tuple[Literal["x_min", "x_max"], Literal["y_min", "y_max"]] | None = Field(
        None, description="Grid corner as [x_min|x_max, y_min|y_max] (grid axes)."
    )
    edge: Edge | None = Field(None, description="Grid edge x_min|x_max|y_min|y_max (grid axes).")
    indices: tuple[Annotated[int, Strict(), Field(ge=0)], ...] | None = Field(
        None, min_length=1, description="Vertex indices (count, >= 0, < vertex count)."
    )
    box: Box | None = Field(None, description="Vertices whose rest position is inside, in m.")
    motion: PinMotion | None = Field(None, description="Optional prescribed motion; None = fixed.")

    @model_validator(mode="after")
    def _one_selector(self) -> PinConfig:
        given = [k for k in ("corner", "edge", "indices", "box") if getattr(self, k) is not None]
        if len(given) != 1:
            got = f"got {', '.join(given)}" if given else "got none"
            raise ValueError(f"a pin needs exactly one of corner, edge, indices, box ({got})")
        return self

    @property
    def selector(self) -> str:
        """Which selector is used: ``'corner'``, ``'edge'``, ``'indices'`` or ``'box'``."""
        return next(k for k in ("corner", "edge", "indices", "box") if getattr(self, k) is not None)

    def vertex_indices(self, rest: np.ndarray, grid: GridConfig | None = None) -> np.ndarray:
        """The pinned vertex indices, sorted, int64.

        Parameters
        ----------
        rest : ndarray, shape (n, 3)
            Rest positions in m (``grid.vertex_positions()`` or the loaded mesh's vertices).
        grid : GridConfig, optional
            Required for ``corner`` and ``edge`` pins.
        """
        if self.indices is not None:
            return np.unique(np.asarray(self.indices, dtype=np.int64))
        if self.box is not None:
            lo = np.asarray(self.box.min) - BOX_TOLERANCE
            hi = np.asarray(self.box.max) + BOX_TOLERANCE
            return np.flatnonzero(np.all((rest >= lo) & (rest <= hi), axis=1)).astype(np.int64)
        if grid is None:
            raise ValueError(f"{self.selector} pins need a grid garment")
        nx, ny = grid.resolution
        i, j = grid.grid_ij()
        last = {"x": nx - 1, "y": ny - 1}
        names = self.corner if self.corner is not None else (self.edge,)
        mask = np.ones(len(i), dtype=bool)
        for name in names:
            axis, side = name.split("_")
            coord = i if axis == "x" else j
            mask &= coord == (0 if side == "min" else last[axis])
        return np.flatnonzero(mask).astype(np.int64)


def _pin_problems(
    pins: Sequence[PinConfig], rest: np.ndarray, grid: GridConfig | None
) -> list[tuple[KeyPath, str]]:
    """Pin entries that select nothing or out-of-range vertices, as (sub-path, message)."""
    n = len(rest)
    problems: list[tuple[KeyPath, str]] = []
    for k, pin in enumerate(pins):
        if pin.selector in ("corner", "edge") and grid is None:
            problems.append(((k, pin.selector),
                             f"{pin.selector} pins need a grid garment; use indices or box"))
        elif pin.indices is not None:
            for m, idx in enumerate(pin.indices):
                if idx >= n:
                    problems.append(((k, "indices", m), f"vertex index {idx} out of range: the "
                                     f"garment has {n} vertices (0..{n - 1})"))
        elif pin.box is not None and len(pin.vertex_indices(rest, grid)) == 0:
            problems.append(((k, "box"), f"box {list(pin.box.min)}..{list(pin.box.max)} m "
                             "contains no vertex of the garment"))
    return problems


# --------------------------------------------------------------------------- materials
class SpringSet(_Model):
    """Explicit constants shared by every spring of one kind."""

    stiffness: PositiveFloat = Field(description="Spring stiffness in N/m, > 0.")
    damping: NonNegativeFloat = Field(0.0, description="Spring damping in N*s/m, >= 0.")


def _or_false(schema: dict) -> None:
    """JSON Schema: a spring set may also be ``false`` (switched off)."""
    schema["anyOf"].append({"const": False})


class SpringsConfig(_Model):
    """Explicit per-spring constants; a set that is missing, ``false`` or ``null`` is off."""

    structural: SpringSet | None = Field(None, description="Springs along grid/mesh edges.",
                                         json_schema_extra=_or_false)
    shear: SpringSet | None = Field(None, description="Springs across quad diagonals.",
                                    json_schema_extra=_or_false)
    bend: SpringSet | None = Field(None, description="Springs skipping one vertex (bending).",
                                   json_schema_extra=_or_false)

    @field_validator("structural", "shear", "bend", mode="before")
    @classmethod
    def _false_is_off(cls, value: Any) -> Any:
        if value is False:
            return None
        if value is True:
            raise ValueError("use a mapping {stiffness, damping} to switch a spring set on")
        return value

    @model_validator(mode="after")
    def _any_on(self) -> SpringsConfig:
        if self.structural is None and self.shear is None and self.bend is None:
            raise ValueError("all spring sets are off: give at least one of structural, shear, "
                             "bend")
        return self


class ModuliConfig(_Model):
    """Physical moduli per unit width; the scene builder converts them to spring constants."""

    stretch: PositiveFloat = Field(description="Stretch stiffness per unit width in N/m.")
    shear: PositiveFloat = Field(description="Shear stiffness per unit width in N/m (per rad).")
    bend: PositiveFloat = Field(description="Bending rigidity in N*m (moment per width per "
                                "curvature).")
    damping: NonNegativeFloat = Field(
        0.0, description="Damping ratio (dimensionless): the fraction of critical damping "
        "2*sqrt(k*m) given to each spring built from these moduli."
    )


class PlasticityConfig(_Model):
    """Bending plasticity: rest angles creep toward the current fold beyond a yield angle."""

    yield_angle: PositiveFloat = Field(description="Fold beyond the rest angle in rad at which "
                                       "the cloth starts to crease, > 0.")
    rate: PositiveFloat = Field(description="Creep rate in 1/s: the excess fold sets in over "
                                "about 1/rate s.")


class ContinuumConfig(_Model):
    """Parameters of the continuum model (solvers.fem.continuum_terms).

    ``warp``, ``weft``, ``shear`` and ``bend`` default to the material's moduli (``stretch``,
    ``stretch``, ``shear``, ``bend``); see ``parameters``.
    """

    warp: PositiveFloat | None = Field(None, description="Stretch stiffness along the warp "
                                       "(grid first axis / texture u) in N/m; default "
                                       "moduli.stretch.")
    weft: PositiveFloat | None = Field(None, description="Stretch stiffness along the weft "
                                       "(second axis / texture v) in N/m; default "
                                       "moduli.stretch.")
    shear: PositiveFloat | None = Field(None, description="In-plane shear stiffness in N/m "
                                        "(per rad); default moduli.shear.")
    bend: PositiveFloat | None = Field(None, description="Bending rigidity in N*m; default "
                                       "moduli.bend.")
    poisson: Annotated[float, Strict(), Field(ge=0.0, lt=1.0)] = Field(
        0.0, description="Warp-weft coupling C12/sqrt(C11*C22) (dimensionless, in [0, 1)).")
    damping: NonNegativeFloat = Field(
        0.0, description="Stiffness-proportional (Rayleigh) damping time in s, >= 0: viscous "
        "stress = damping * elastic stiffness * strain rate, for stretch and bending.")
    plasticity: PlasticityConfig | None = Field(None, description="Bending plasticity; "
                                                "absent = elastic.")

    def parameters(self, moduli: ModuliConfig) -> dict[str, Any]:
        """Keyword arguments of ``solvers.fem.continuum_terms`` (besides the mesh)."""
        p = self.plasticity
        return {
            "warp": self.warp if self.warp is not None else moduli.stretch,
            "weft": self.weft if self.weft is not None else moduli.stretch,
            "shear": self.shear if self.shear is not None else moduli.shear,
            "bend": self.bend if self.bend is not None else moduli.bend,
            "poisson": self.poisson,
            "damping": self.damping,
            "yield_angle": None if p is None else p.yield_angle,
            "plastic_rate": 0.0 if p is None else p.rate,
        }


def _partial_moduli(schema: dict) -> None:
    """JSON Schema: next to a preset, ``moduli`` may give any subset of its keys."""
    partial = ModuliConfig.model_json_schema()
    partial.pop("required", None)
    partial["description"] = "With preset: any subset of the moduli, merged over the preset's."
    schema["anyOf"].append(partial)


class MaterialConfig(_Model):
    """A cloth material. In YAML either a preset name or a mapping.

    A mapping may start from ``preset: NAME``; keys given next to it replace the preset's
    (any of mass/density/vertex_mass replaces its density, ``springs`` replaces its moduli, a
    partial ``moduli`` mapping is merged into the preset's).
    """

    preset: str | None = Field(None, description="Preset the material came from (see "
                               "pipeline.presets.PRESETS), or None.")
    model: Literal["springs", "continuum"] = Field("springs", description="Cloth force model.")
    mass: PositiveFloat | None = Field(None, description="Total garment mass in kg.")
    density: PositiveFloat | None = Field(None, description="Areal density in kg/m^2.")
    vertex_mass: PositiveFloat | None = Field(None, description="Mass of every vertex in kg.")
    springs: SpringsConfig | None = Field(None, description="Explicit spring constants.")
    moduli: ModuliConfig | None = Field(None, description="Physical moduli.",
                                        json_schema_extra=_partial_moduli)
    continuum: ContinuumConfig | None = Field(None, description="Continuum-model parameters "
                                              "(model: continuum only).")

    @classmethod
    def __get_pydantic_json_schema__(
        cls, core_schema: cs.CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        return {"anyOf": [{"enum": sorted(PRESETS), "description": "A preset name."},
                          handler(core_schema)]}

    @model_validator(mode="before")
    @classmethod
    def _resolve_preset(cls, data: Any) -> Any:
        from_name = isinstance(data, str)
        if from_name:
            data = {"preset": data}
        if not isinstance(data, dict) or data.get("preset") is None:
            return data
        name = data["preset"]
        if not isinstance(name, str) or name not in PRESETS:
            message = _unknown("material preset", str(name), PRESETS)
            raise ValueError(message) if from_name else _At(("preset",), message)
        base = PRESETS[name].as_material()
        if any(k in data for k in ("mass", "density", "vertex_mass")):
            del base["density"]
        if "springs" in data:
            del base["moduli"]
        elif isinstance(data.get("moduli"), dict):
            data = {**data, "moduli": {**base["moduli"], **data["moduli"]}}
        return {**base, **data}

    @model_validator(mode="after")
    def _consistent(self) -> MaterialConfig:
        masses = [k for k in ("mass", "density", "vertex_mass") if getattr(self, k) is not None]
        if len(masses) != 1:
            got = f"got {', '.join(masses)}" if masses else "got none"
            raise ValueError(f"give exactly one of mass (kg), density (kg/m^2), vertex_mass "
                             f"(kg) ({got})")
        if self.model == "continuum":
            if self.springs is not None:
                raise _At(("springs",), "explicit springs only apply to model 'springs'; "
                          "use moduli")
            if self.moduli is None:
                raise ValueError("model 'continuum' needs moduli")
        elif (self.springs is None) == (self.moduli is None):
            got = "got both" if self.springs is not None else "got none"
            raise ValueError(f"give exactly one of springs, moduli ({got})")
        if self.continuum is not None and self.model != "continuum":
            raise _At(("continuum",), "continuum parameters need model: continuum")
        return self


# --------------------------------------------------------------------------- garments
class GarmentConfig(_Model):
    """One piece of cloth: its rest shape (grid or mesh), material and pins."""

    name: Identifier = Field(description="Unique garment name, [A-Za-z0-9_.-]+.")
    grid: GridConfig | None = Field(None, description="Generated rectangular grid.")
    mesh: MeshConfig | None = Field(None, description="Rest mesh read from a file.")
    material: MaterialConfig = Field(description="Preset name or material mapping.")
    pins: tuple[PinConfig, ...] = Field((), description="Pinned vertex groups.")

    @model_validator(mode="after")
    def _shape_and_pins(self) -> GarmentConfig:
        if (self.grid is None) == (self.mesh is None):
            got = "got both" if self.grid is not None else "got none"
            where = ("mesh",) if self.grid is not None else ()
            raise _At(where, f"give exactly one of grid, mesh ({got})")
        if self.grid is not None:
            problems = _pin_problems(self.pins, self.grid.vertex_positions(), self.grid)
            if problems:
                where, message = problems[0]
                raise _At(("pins",) + where, message)
        # Mesh pins are checked by load_config once the mesh is loaded.
        return self


# --------------------------------------------------------------------------- wind
class WindConfig(_Model):
    """Spatially uniform wind; see pipeline.curves.make_wind."""

    direction: Vec3Curve = Field(
        description="Wind direction (dimensionless, any nonzero length): a 3-vector or a "
        "keyframed curve of 3-vectors."
    )
    speed: ScalarCurve = Field(
        description="Mean wind speed in m/s, >= 0: a number or a keyframed curve by frame."
    )
    gusts: Gusts | None = Field(None, description="Seeded gusts added to the speed (m/s, s).")
    drag: PositiveFloat = Field(
        0.5, description="Wind drag coefficient c in kg/(m^2 s): force per area = c * "
        "relative normal velocity."
    )

    @field_validator("direction")
    @classmethod
    def _nonzero(cls, c: Curve) -> Curve:
        v = c.values
        if np.any(np.linalg.norm(v, axis=1) == 0.0):
            raise ValueError("wind direction must be nonzero")
        if c.interpolation != "constant" and len(v) > 1:
            # Linear and smoothstep blends are convex combinations of neighbouring keys, so they
            # pass through zero exactly when two neighbours point in opposite directions.
            a, b = v[:-1], v[1:]
            cross = np.linalg.norm(np.cross(a, b), axis=1)
            dot = np.einsum("ij,ij->i", a, b)
            bad = np.flatnonzero((cross <= 1e-12 * np.linalg.norm(a, axis=1)
                                  * np.linalg.norm(b, axis=1)) & (dot < 0))
            if len(bad):
                raise ValueError(f"wind direction keys {bad[0]} and {bad[0] + 1} are opposite: "
                                 "the interpolated direction passes through zero")
        return c

    @field_validator("speed")
    @classmethod
    def _non_negative(cls, c: Curve) -> Curve:
        if np.any(c.values < 0):
            raise ValueError("wind speed must be >= 0 m/s (reverse the direction instead)")
        return c


# --------------------------------------------------------------------------- colliders
class ColliderMotion(_Model):
    """Rigid motion of a collider: a translation and a rotation (Euler XYZ, degrees) about the
    collider's pivot (sphere/box centre, capsule midpoint, plane point, mesh bounding-box
    centre), both keyframed by frame (see pipeline.curves.Curve)."""

    translate: Vec3Curve | None = Field(None, description="Offset in m: a 3-vector or "
                                        "{keys: [[frame, [x, y, z]], ...], interpolation}.")
    rotate: Vec3Curve | None = Field(None, description="Euler angles XYZ (extrinsic) in "
                                     "degrees: a 3-vector or a keyframed curve of 3-vectors.")


class _ColliderBase(_Model):
    name: Identifier = Field(description="Collider name, [A-Za-z0-9_.-]+, unique in the shot.")
    thickness: PositiveFloat = Field(0.005, description="Contact layer in m: the cloth is "
                                     "kept this far from the surface.")
    friction: NonNegativeFloat = Field(0.3, description="Coulomb friction coefficient "
                                       "(dimensionless).")
    motion: ColliderMotion | None = Field(None, description="Optional rigid motion; None = "
                                          "static.")


class PlaneColliderConfig(_ColliderBase):
    """An infinite plane; the cloth stays on the side the normal points to."""

    type: Literal["plane"]
    point: Vec3 = Field((0.0, 0.0, 0.0), description="A point of the plane in m.")
    normal: Vec3 = Field((0.0, 0.0, 1.0), description="Outward normal (any nonzero length).")


class SphereColliderConfig(_ColliderBase):
    """A solid sphere."""

    type: Literal["sphere"]
    center: Vec3 = Field(description="Centre in m.")
    radius: PositiveFloat = Field(description="Radius in m.")


class BoxColliderConfig(_ColliderBase):
    """A solid box."""

    type: Literal["box"]
    center: Vec3 = Field(description="Centre in m.")
    size: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = Field(
        description="Full edge lengths along the box axes in m.")
    rotation_deg: Vec3 = Field((0.0, 0.0, 0.0), description="Orientation of the box axes: "
                               "Euler XYZ (extrinsic) in degrees.")


class CapsuleColliderConfig(_ColliderBase):
    """All points within ``radius`` of the segment a-b."""

    type: Literal["capsule"]
    a: Vec3 = Field(description="First end of the axis in m.")
    b: Vec3 = Field(description="Second end of the axis in m (!= a).")
    radius: PositiveFloat = Field(description="Radius in m.")


class MeshColliderConfig(_ColliderBase, MeshConfig):
    """A rigid triangle mesh read from a file (path/prim/scale as for mesh garments);
    counter-clockwise faces point out."""

    type: Literal["mesh"]


ColliderConfig = Annotated[
    Union[PlaneColliderConfig, SphereColliderConfig, BoxColliderConfig,  # noqa: UP007
          CapsuleColliderConfig, MeshColliderConfig],
    Field(discriminator="type"),
]


_COLLIDER_TYPES = {"plane": PlaneColliderConfig, "sphere": SphereColliderConfig,
                   "box": BoxColliderConfig, "capsule": CapsuleColliderConfig,
                   "mesh": MeshColliderConfig}


class SelfCollisionConfig(_Model):
    """Cloth-cloth repulsion between vertices that are not neighbours at rest."""

    thickness: PositiveFloat = Field(description="Distance in m kept between layers; should be "
                                     "at least about the edge length.")
    stiffness: PositiveFloat | None = Field(None, description="Repulsion in N/m; default "
                                            "0.5 * min vertex mass / dt^2 (explicit force).")


class ContactConfig(_Model):
    """Contact parameters shared by all colliders (see solvers.collisions)."""

    stiffness: PositiveFloat | None = Field(None, description="Penalty stiffness k_c in N/m; "
                                            "default m_i / dt^2 + 10 * (sum of spring "
                                            "stiffness at the vertex) for implicit "
                                            "integrators, 0.5 m_i / dt^2 for explicit ones.")
    friction_damping: PositiveFloat = Field(100.0, description="Static-friction damper as a "
                                            "multiple of m_i / dt (dimensionless); explicit "
                                            "integrators use at most 1.")
    self_collision: SelfCollisionConfig | None = Field(None, description="Self-contact; "
                                                       "absent = off.")


# --------------------------------------------------------------------------- the shot
class ShotConfig(_Model):
    """A whole shot: timing, global forces, solver, garments, wind and outputs."""

    shot: Identifier = Field(description="Shot name, [A-Za-z0-9_.-]+.")
    fps: PositiveFloat = Field(24.0, description="Frames per second (1/s), > 0.")
    frames: FrameRange = Field(description="Frame range (frames), end > start.")
    substeps: Annotated[int, Strict(), Field(ge=1)] = Field(
        1, description="Solver steps per frame (count); dt = 1 / (fps * substeps) s."
    )
    gravity: Vec3 = Field((0.0, 0.0, -9.81), description="Gravitational acceleration in m/s^2.")
    air_drag: NonNegativeFloat = Field(
        0.0, description="Linear air drag per unit area in kg/(m^2 s), >= 0."
    )
    integrator: IntegratorConfig = Field(
        default_factory=IntegratorConfig, description="Time integrator settings."
    )
    monitor: MonitorConfig | None = Field(
        default_factory=MonitorConfig,
        description="Divergence detection (on by default; null switches it off).",
    )
    garments: tuple[GarmentConfig, ...] = Field(min_length=1, description="The cloth pieces.")
    wind: WindConfig | None = Field(None, description="Wind; absent = no wind.")
    outputs: tuple[OutputFormat, ...] = Field(
        ("npz",), min_length=1, description="Cache formats to write, no duplicates."
    )
    colliders: tuple[ColliderConfig, ...] = Field(
        (), description="Rigid colliders (plane, sphere, box, capsule, mesh); empty = none."
    )
    contact: ContactConfig = Field(
        default_factory=ContactConfig, description="Contact stiffness, friction damping and "
        "self-collision."
    )

    @field_validator("garments")
    @classmethod
    def _unique_names(cls, garments: tuple[GarmentConfig, ...]) -> tuple[GarmentConfig, ...]:
        seen: dict[str, int] = {}
        for k, g in enumerate(garments):
            if g.name in seen:
                raise _At((k, "name"), f"duplicate garment name '{g.name}' (also garments."
                          f"{seen[g.name]})")
            seen[g.name] = k
        return garments

    @field_validator("outputs")
    @classmethod
    def _unique_outputs(cls, outputs: tuple[str, ...]) -> tuple[str, ...]:
        for k, o in enumerate(outputs):
            if o in outputs[:k]:
                raise _At((k,), f"duplicate output '{o}'")
        return outputs

    @field_validator("colliders", mode="before")
    @classmethod
    def _none_is_empty(cls, value: Any) -> Any:
        return () if value is None else value

    @field_validator("colliders")
    @classmethod
    def _unique_collider_names(cls, colliders: tuple) -> tuple:
        seen: dict[str, int] = {}
        for k, c in enumerate(colliders):
            if c.name in seen:
                raise _At((k, "name"), f"duplicate collider name '{c.name}' (also colliders."
                          f"{seen[c.name]})")
            seen[c.name] = k
        return colliders

    @property
    def dt(self) -> float:
        """Solver time step in s: ``1 / (fps * substeps)``."""
        return 1.0 / (self.fps * self.substeps)


# --------------------------------------------------------------------------- YAML + lines
class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e-6`` as a float (YAML 1.1 wants ``1.0e-6``)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


class _Source:
    """Where values came from: YAML line numbers per key path, and the ``--set`` paths."""

    def __init__(self, file: str, lines: dict[KeyPath, int]) -> None:
        self.file = file
        self.lines = lines
        self.overridden: set[KeyPath] = set()

    def is_override(self, path: KeyPath) -> bool:
        return any(path[:k] in self.overridden for k in range(len(path) + 1))

    def line(self, path: KeyPath) -> int | None:
        for k in range(len(path), 0, -1):
            if path[:k] in self.lines:
                return self.lines[path[:k]]
        return None

    def error(self, path: KeyPath, message: str) -> ConfigError:
        over = self.is_override(path)
        return ConfigError(self.file, None if over else self.line(path),
                           ".".join(str(p) for p in path), message, from_override=over)


def _index_node(node: yaml.Node, path: KeyPath, lines: dict[KeyPath, int],
                problems: list[tuple[KeyPath, int, str]]) -> None:
    """Record the line of every key path below ``node``; report duplicate mapping keys."""
    lines.setdefault(path, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        first: dict[Any, int] = {}
        for key_node, value_node in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                merged = value_node.value if isinstance(value_node, yaml.SequenceNode) \
                    else [value_node]
                for m in merged:
                    _index_node(m, path, lines, problems)
                continue
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else id(key_node)
            line = key_node.start_mark.line + 1
            if key in first:
                problems.append((path + (key,), line, f"duplicate key '{key}' (first given on "
                                 f"line {first[key]})"))
                continue
            first[key] = line
            lines[path + (key,)] = line
            _index_node(value_node, path + (key,), lines, problems)
    elif isinstance(node, yaml.SequenceNode):
        for k, item in enumerate(node.value):
            _index_node(item, path + (k,), lines, problems)


def _parse_yaml(file: str, text: str) -> tuple[Any, _Source]:
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        data = loader.construct_document(node) if node is not None else None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        detail = exc.problem or "invalid YAML"
        if exc.context:
            detail = f"{detail} ({exc.context})"
        raise ConfigError(file, mark.line + 1 if mark else None, "",
                          f"YAML syntax error: {detail}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(file, None, "", f"YAML error: {exc}") from None
    finally:
        loader.dispose()
    lines: dict[KeyPath, int] = {}
    problems: list[tuple[KeyPath, int, str]] = []
    if node is not None:
        _index_node(node, (), lines, problems)
    if problems:
        raise ConfigError.collect([
            ConfigError(file, line, ".".join(map(str, p)), msg) for p, line, msg in problems
        ])
    return data, _Source(file, lines)


# --------------------------------------------------------------------------- overrides
def _apply_override(data: dict, text: str, source: _Source) -> None:
    """Apply one ``key.path=value`` override in place (value parsed as YAML)."""

    def fail(message: str) -> ConfigError:
        return ConfigError(source.file, None, key.strip(), f"bad override '{text}': {message}",
                           from_override=True)

    key, eq, raw = text.partition("=")
    if not eq:
        raise fail("expected key.path=value")
    parts = key.strip().split(".")
    if not key.strip() or any(not p.strip() for p in parts):
        raise fail("empty key in the key path")
    try:
        value = yaml.load(raw, Loader=_Loader)
    except yaml.YAMLError as exc:
        raise fail(f"the value is not valid YAML ({getattr(exc, 'problem', exc)})") from None

    node: Any = data
    path: KeyPath = ()
    for depth, part in enumerate(p.strip() for p in parts):
        if isinstance(node, list):
            if not part.isdigit():
                raise fail(f"'{'.'.join(map(str, path))}' is a list: '{part}' is not an index")
            step: str | int = int(part)
            if step >= len(node):
                raise fail(f"index {step} out of range: "
                           f"'{'.'.join(map(str, path))}' has {len(node)} item(s)")
        elif isinstance(node, dict):
            step = part
        else:
            raise fail(f"'{'.'.join(map(str, path))}' is a {type(node).__name__}, not a "
                       "mapping or list")
        path += (step,)
        if depth == len(parts) - 1:
            node[step] = value
            source.overridden.add(path)
        else:
            if isinstance(node, dict) and node.get(step) is None:
                node[step] = {}  # creating missing mappings is allowed; validation follows
                source.overridden.add(path)
            node = node[step]


# --------------------------------------------------------------------------- error mapping
def _non_finite(data: Any, path: KeyPath = ()) -> list[tuple[KeyPath, float]]:
    if isinstance(data, float) and not math.isfinite(data):
        return [(path, data)]
    if isinstance(data, dict):
        return [hit for k, v in data.items() for hit in _non_finite(v, path + (k,))]
    if isinstance(data, list):
        return [hit for k, v in enumerate(data) for hit in _non_finite(v, path + (k,))]
    return []


def _fields_at(ann: Any, loc: KeyPath) -> list[str] | None:
    """Field names of the model reached by following ``loc`` from annotation ``ann``."""
    origin = get_origin(ann)
    if origin is Annotated:
        return _fields_at(get_args(ann)[0], loc)
    if origin in (Union, types.UnionType):
        for arg in get_args(ann):
            found = _fields_at(arg, loc)
            if found:
                return found
        return None
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        if not loc:
            return list(ann.model_fields)
        field = ann.model_fields.get(loc[0]) if isinstance(loc[0], str) else None
        return _fields_at(field.annotation, loc[1:]) if field is not None else None
    if origin is tuple and loc and isinstance(loc[0], int):
        args = get_args(ann)
        if len(args) == 2 and args[1] is Ellipsis:
            return _fields_at(args[0], loc[1:])
        return _fields_at(args[loc[0]], loc[1:]) if loc[0] < len(args) else None
    return None


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _map_errors(exc: ValidationError, source: _Source) -> list[ConfigError]:
    out: list[ConfigError] = []
    raw = exc.errors(include_url=False)
    for e in raw:
        loc: KeyPath = tuple(e["loc"])
        kind = e["type"]
        tagged = None   # a collider's discriminator tag is not a YAML key: drop it
        if len(loc) > 2 and loc[0] == "colliders" and loc[2] in _COLLIDER_TYPES:
            tagged = _COLLIDER_TYPES[loc[2]]
            loc = loc[:2] + loc[3:]
        if kind == "too_short" and any(
            len(o["loc"]) > len(loc) and tuple(o["loc"][: len(loc)]) == loc for o in raw
        ):
            continue  # pydantic re-counts a container whose items failed: noise
        cause = (e.get("ctx") or {}).get("error")
        if isinstance(cause, ValueError) and hasattr(cause, "where"):  # _At or a curve's
            loc += tuple(cause.where)
            message = str(cause)
        elif kind == "value_error" and cause is not None:
            message = str(cause)
        elif kind == "extra_forbidden":
            valid = (list(tagged.model_fields) if tagged is not None and len(loc) == 3
                     else _fields_at(ShotConfig, loc[:-1]) or [])
            name = str(loc[-1])
            close = difflib.get_close_matches(name, valid, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else \
                (f" (valid keys: {', '.join(valid)})" if valid else "")
            message = f"unknown key '{name}'{hint}"
        elif kind == "missing":
            message = f"required key '{loc[-1]}' is missing"
        else:
            message = e["msg"]
            if not isinstance(e.get("input"), dict | list):
                message += f" (got {_short(e.get('input'))})"
        out.append(source.error(loc, message))
    return out


def _check_mesh_garments(cfg: ShotConfig, source: _Source) -> list[ConfigError]:
    """Load every mesh garment once to check that it reads and that its pins fit it."""
    errors = []
    for k, g in enumerate(cfg.garments):
        if g.mesh is None:
            continue
        try:
            mesh = load_mesh(g.mesh.path, g.mesh.prim, g.mesh.scale)
        except MeshError as exc:
            errors.append(source.error(("garments", k, "mesh", "path"), str(exc)))
            continue
        for where, message in _pin_problems(g.pins, mesh.vertices, None):
            errors.append(source.error(("garments", k, "pins") + where, message))
    return errors


# --------------------------------------------------------------------------- public API
def load_config(path: str | Path, overrides: Sequence[str] = ()) -> ShotConfig:
    """Read, override and validate a shot config.

    Parameters
    ----------
    path : str or Path
        The YAML file. Relative mesh paths inside it resolve against its directory.
    overrides : sequence of str
        ``--set`` style overrides ``"key.path=value"``; the value is parsed as YAML, integer
        path parts index lists (``garments.0.grid.resolution=[65,65]``), missing mapping keys
        are created. Applied in order, before validation.

    Returns
    -------
    ShotConfig
        The frozen, validated config.

    Raises
    ------
    ConfigError
        For every problem found (``ConfigError.errors`` lists them all).
    """
    file = str(path)
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(file, None, "", "config file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(file, None, "", f"cannot read config file: {exc}") from None

    data, source = _parse_yaml(file, text)
    if data is None:
        raise ConfigError(file, None, "", "the config file is empty")
    if not isinstance(data, dict):
        raise ConfigError(file, 1, "", f"the top level must be a mapping, not a "
                          f"{type(data).__name__}")
    for text_override in overrides:
        _apply_override(data, text_override, source)

    non_finite = _non_finite(data)
    if non_finite:
        raise ConfigError.collect([
            source.error(p, f"non-finite number {v} is not allowed") for p, v in non_finite
        ])
    try:
        cfg = ShotConfig.model_validate(data, context={"base_dir": path.resolve().parent})
    except ValidationError as exc:
        raise ConfigError.collect(_map_errors(exc, source)) from None
    errors = _check_mesh_garments(cfg, source)
    if errors:
        raise ConfigError.collect(errors)
    return cfg


def config_schema() -> dict:
    """JSON Schema (draft 2020-12) of ``ShotConfig``, for editor completion and checks."""
    schema = ShotConfig.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


def dump_config(cfg: ShotConfig) -> dict:
    """The validated config as a plain JSON-able dict (paths as strings, tuples as lists)."""
    return cfg.model_dump(mode="json")


def config_hash(cfg: ShotConfig) -> str:
    """Hex sha256 of a canonical JSON dump of the validated config.

    Mesh paths are replaced by the sha256 of the mesh file's bytes, so the hash does not depend
    on where the checkout lives but does change when a mesh changes.
    """
    data = dump_config(cfg)
    for g_dump, g in zip(data["garments"], cfg.garments, strict=True):
        if g.mesh is not None:
            digest = hashlib.sha256(g.mesh.path.read_bytes()).hexdigest()
            g_dump["mesh"]["path"] = f"sha256:{digest}"
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


__all__ = [
    "Box",
    "ConfigError",
    "ContinuumConfig",
    "FrameRange",
    "GarmentConfig",
    "GridConfig",
    "IntegratorConfig",
    "MaterialConfig",
    "MeshConfig",
    "ModuliConfig",
    "MonitorConfig",
    "PinConfig",
    "PinMotion",
    "PlasticityConfig",
    "ShotConfig",
    "SpringSet",
    "SpringsConfig",
    "WindConfig",
    "config_hash",
    "config_schema",
    "dump_config",
    "load_config",
]
