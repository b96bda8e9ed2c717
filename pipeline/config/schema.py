"""The typed models of a shot config: frozen, unit-documented pydantic models.

``pipeline.config.load_config`` is the only entry point the rest of the pipeline should use:
it reads the YAML, applies ``--set`` overrides, validates against these models and returns a
frozen ``ShotConfig``. Every problem becomes a ``ConfigError`` that names the file, the line
and the key path, e.g.::

    shot.yaml:14: garments.0.material.springs.bend.stiffness: Input should be greater than 0

Units are SI throughout (m, kg, s, N); each field's description states its unit and the JSON
Schema from ``config_schema()`` carries them to editors.

The config is validated from its own values only: mesh files are checked to exist and be
readable, but they are read by the scene builder, which also checks that mesh pins fit the
loaded vertices (``pin_problems``) and reports that at the line through ``ShotConfig.error``.

Grid conventions (shared with the scene builder)
------------------------------------------------
A grid garment has ``resolution = (nx, ny)`` vertices along its *first* and *second* axis:
``plane: xy`` -> (x, y), ``xz`` -> (x, z), ``yz`` -> (y, z). Pin names always say ``x`` for the
first axis and ``y`` for the second, whatever the plane. Vertex ``(i, j)`` has index
``j * nx + i``; the layout (indices and rest positions) is ``solvers.mesh.grid``'s, which
``GridConfig.rest_mesh()`` calls, so grid pins are validated and selected on the simulation's
own vertices.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    GetJsonSchemaHandler,
    PrivateAttr,
    Strict,
    ValidationInfo,
    create_model,
    field_validator,
    model_validator,
)
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import core_schema as cs

from pipeline.config.curves import Curve, Gusts
from pipeline.config.errors import ConfigError, ConfigSource, KeyPath, _At, _unknown
from pipeline.config.presets import PRESETS
from pipeline.io.formats import USD_SUFFIXES
from solvers.integrators import AUTO, INTEGRATORS, Option
from solvers.integrators.adaptive import DEFAULT_TOLERANCE
from solvers.mesh import TriMesh, grid, grid_coordinates

# --------------------------------------------------------------------------- field types
Float = Annotated[float, Strict()]
Int = Annotated[int, Strict()]
PositiveFloat = Annotated[float, Strict(), Field(gt=0.0)]
NonNegativeFloat = Annotated[float, Strict(), Field(ge=0.0)]
Vec3 = tuple[Float, Float, Float]
NAME_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$"


def _name(value: str) -> str:
    # names become file and folder names: a leading dot (".", "..", hidden files) is refused
    if not re.fullmatch(NAME_PATTERN, value):
        raise ValueError("a name is letters, digits, '_', '.' and '-', not starting with a "
                         "dot (it names files and folders)")
    return value


Identifier = Annotated[str, Strict(), AfterValidator(_name),
                       Field(json_schema_extra={"pattern": NAME_PATTERN})]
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
    """Base of the ``integrator`` section's models: one per registered integrator
    (``INTEGRATOR_MODELS``), made from the options its class declares
    (``solvers.integrators.options.Option``), keyed on ``name``."""

    name: str = Field(description="Integrator name: a key of solvers.integrators.INTEGRATORS.")

    def options(self) -> dict[str, Any]:
        """Every option of the method (given or default), for ``make_integrator``."""
        return self.model_dump(exclude={"name", "error_tolerance"})

    def given_options(self) -> dict[str, Any]:
        """The options the config sets (in the file or by ``--set``), without defaults."""
        return {k: getattr(self, k) for k in self.model_fields_set
                if k not in ("name", "error_tolerance")}

    @property
    def tolerance_or_default(self) -> float:
        """``error_tolerance`` (methods with error control), or its default (m)."""
        given = getattr(self, "error_tolerance", None)
        return DEFAULT_TOLERANCE if given is None else given


# the ``error_tolerance`` of the methods ``substeps: auto`` can control, and of ``auto``
_ERROR_TOLERANCE = (
    Optional[Annotated[float, Strict(), Field(gt=0)]],  # noqa: UP007
    Field(None, description="With substeps: auto, the error the steps may make, in m (RMS "
          "over the vertices; local error budgeted per unit of simulated time, see README "
          f"Accuracy); default {DEFAULT_TOLERANCE} m. Only with substeps: auto.",
          json_schema_extra={"unit": "m"}))


DEFAULT_INTEGRATOR = "backward_euler"
_OPTION_TYPES = {float: Float, int: Int, str: Annotated[str, Strict()],
                 bool: Annotated[bool, Strict()]}


def _option_field(option: Option) -> tuple[Any, Any]:
    """The pydantic (annotation, field) of a declared integrator option."""
    if option.choices is not None:
        ann: Any = Literal[option.choices]
    else:
        ann = _OPTION_TYPES[option.type]
        if option.minimum is not None:
            bound = {"gt" if option.exclusive else "ge": option.minimum}
            ann = Annotated[ann, Field(**bound)]
    if option.nullable:
        ann = Optional[ann]  # noqa: UP007
    return ann, Field(option.default, description=f"{option.description} [{option.unit}]",
                      json_schema_extra={"unit": option.unit})


def _integrator_model(name: str, cls: type) -> type[IntegratorConfig]:
    """The config model of integrator ``cls``: ``name`` plus its declared options."""
    title = "".join(part.capitalize() for part in name.split("_")) + "Options"
    summary = (cls.__doc__ or name).strip().split("\n\n")[0]
    tag = Literal[name]
    name_field = (tag, Field(name, description="Integrator name.")) \
        if name == DEFAULT_INTEGRATOR else (tag, Field(description="Integrator name."))
    extra = {"error_tolerance": _ERROR_TOLERANCE} if cls.error_control is not None else {}
    return create_model(title, __base__=IntegratorConfig, __doc__=" ".join(summary.split()),
                        name=name_field, **extra,
                        **{o.name: _option_field(o) for o in cls.options.values()})


INTEGRATOR_MODELS: dict[str, type[IntegratorConfig]] = {
    name: _integrator_model(name, cls) for name, cls in INTEGRATORS.items()}


class AutoOptions(IntegratorConfig):
    """The integrator that meets ``error_tolerance`` at the least cost on this shot, chosen
    when the scene is built (``solvers.integrators.choose_integrator``); with substeps: auto
    only, and its default there."""

    name: Literal[AUTO]
    error_tolerance: _ERROR_TOLERANCE[0] = _ERROR_TOLERANCE[1]


# the section's models: every registered method, and ``auto``
SECTION_MODELS: dict[str, type[IntegratorConfig]] = {**INTEGRATOR_MODELS, AUTO: AutoOptions}


def _default_integrator(data: Any) -> Any:
    """An ``integrator`` mapping without ``name`` is the default method's; an unknown name is
    reported with the nearest registered one."""
    if not isinstance(data, dict):
        return data
    name = data.get("name", DEFAULT_INTEGRATOR)
    if not isinstance(name, str) or name not in SECTION_MODELS:
        raise _At(("name",), _unknown("integrator", str(name), SECTION_MODELS))
    return {**data, "name": name}


IntegratorSection = Annotated[
    Annotated[Union[tuple(SECTION_MODELS.values())],  # noqa: UP007
              Field(discriminator="name")],
    BeforeValidator(_default_integrator),
]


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

    def rest_mesh(self) -> TriMesh:
        """The garment's rest mesh, laid out by ``solvers.mesh.grid``: ``nx * ny`` vertices
        (rest positions in m, vertex ``(i, j)`` at row ``j * nx + i``), its cells as quads."""
        return grid(self.size, self.resolution, self.origin, self.plane)


def _existing_file(path: Path, info: ValidationInfo, what: str) -> Path:
    """``path`` resolved against the config's folder; it must be a readable file."""
    base = Path((info.context or {}).get("base_dir", "."))
    path = (base / path.expanduser()).resolve()
    if not path.is_file():
        raise ValueError(f"{what} file not found: {path}")
    if not os.access(path, os.R_OK):
        raise ValueError(f"{what} file is not readable: {path}")
    return path


class MeshConfig(_Model):
    """A garment whose rest shape is read from a mesh file."""

    path: Path = Field(
        description="OBJ (or other meshio format) or USD file; relative paths resolve against "
        "the config file's directory."
    )
    prim: str | None = Field(
        None, description="USD only: path of the UsdGeom.Mesh prim (default: the stage's only "
        "mesh; a stage with several needs it)."
    )
    scale: PositiveFloat | None = Field(
        None, description="Size of the file unit in m, e.g. 0.01 for a file in cm; default the "
        "USD stage's metersPerUnit, 1 for other files. Caches are written in these units."
    )
    up_axis: Literal["Y", "Z"] | None = Field(
        None, description="The file's up axis; default the USD stage's upAxis, Z for other "
        "files. A Y-up file is simulated rotated to Z up and its caches written Y up."
    )

    @field_validator("path")
    @classmethod
    def _exists(cls, path: Path, info: ValidationInfo) -> Path:
        return _existing_file(path, info, "mesh")

    @field_validator("up_axis", mode="before")
    @classmethod
    def _axis_any_case(cls, value):
        # 'y' as Blender's and Maya's menus write it is the same axis
        return value.upper() if isinstance(value, str) else value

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
        "interpolation}. Use pipeline.config.curves.make_translation to evaluate it in seconds."
    )


# Tolerance in m when testing rest positions against a pin box, so a box face lying exactly on
# a row of grid vertices selects that row despite rounding.
BOX_TOLERANCE = 1e-9


SELECTORS = ("corner", "edge", "indices", "box", "group")


class VertexSelector(_Model):
    """Vertices of a garment named by exactly one of corner, edge, indices, box or group.

    ``corner`` and ``edge`` are for grid garments only; their ``x``/``y`` name the grid's first
    and second axis whatever its plane (e.g. for ``plane: xz``, ``y_max`` is the top row in z).
    ``group`` names a vertex group of the garment's mesh (USD GeomSubset, OBJ group, pattern
    panel); it is resolved by the scene builder (``pipeline.scene.selectors``), which alone
    knows the mesh's groups.
    """

    corner: tuple[Literal["x_min", "x_max"], Literal["y_min", "y_max"]] | None = Field(
        None, description="Grid corner as [x_min|x_max, y_min|y_max] (grid axes)."
    )
    edge: Edge | None = Field(None, description="Grid edge x_min|x_max|y_min|y_max (grid axes).")
    indices: tuple[Annotated[int, Strict(), Field(ge=0)], ...] | None = Field(
        None, min_length=1, description="Vertex indices (count, >= 0, < vertex count)."
    )
    box: Box | None = Field(None, description="Vertices whose rest position is inside, in m.")
    group: str | None = Field(None, description="A vertex group of the garment's mesh.")

    @model_validator(mode="after")
    def _one_selector(self) -> VertexSelector:
        given = [k for k in SELECTORS if getattr(self, k) is not None]
        if len(given) != 1:
            got = f"got {', '.join(given)}" if given else "got none"
            raise ValueError(f"a selection needs exactly one of {', '.join(SELECTORS)} ({got})")
        return self

    @property
    def selector(self) -> str:
        """Which selector is used: ``'corner'``, ``'edge'``, ``'indices'``, ``'box'`` or
        ``'group'``."""
        return next(k for k in SELECTORS if getattr(self, k) is not None)

    def vertex_indices(self, mesh: TriMesh) -> np.ndarray:
        """The pinned vertex indices, sorted, int64, shape ``(k,)``.

        Parameters
        ----------
        mesh : TriMesh
            The garment's rest mesh (``GridConfig.rest_mesh()`` or the loaded mesh file);
            boxes test its rest positions (m), ``corner`` and ``edge`` need a grid (its
            ``grid_shape``). ``indices`` are returned as given, even out of range (see
            ``pin_problems``).
        """
        if self.group is not None:
            raise ValueError("group selections are resolved by pipeline.scene.selectors")
        if self.indices is not None:
            return np.unique(np.asarray(self.indices, dtype=np.int64))
        if self.box is not None:
            lo = np.asarray(self.box.min) - BOX_TOLERANCE
            hi = np.asarray(self.box.max) + BOX_TOLERANCE
            rest = mesh.rest
            return np.flatnonzero(np.all((rest >= lo) & (rest <= hi), axis=1)).astype(np.int64)
        if mesh.grid_shape is None:
            raise ValueError(f"{self.selector} pins need a grid garment")
        nx, ny = mesh.grid_shape
        i, j = grid_coordinates(nx, ny)
        last = {"x": nx - 1, "y": ny - 1}
        names = self.corner if self.corner is not None else (self.edge,)
        mask = np.ones(len(i), dtype=bool)
        for name in names:
            axis, side = name.split("_")
            coord = i if axis == "x" else j
            mask &= coord == (0 if side == "min" else last[axis])
        return np.flatnonzero(mask).astype(np.int64)


class PinConfig(VertexSelector):
    """One group of pinned vertices: a selection (``VertexSelector``), optionally weighted.

    Without ``weights`` every selected vertex is pinned exactly (removed from the solve).
    With a weight map, as Blender's pin group: weight 1 pins exactly, weight 0 leaves the vertex
    free, a weight w in between holds it softly to its target by a zero-length spring of
    stiffness ``w * stiffness``.
    """

    motion: PinMotion | None = Field(None, description="Optional prescribed motion; None = fixed.")
    weights: str | None = Field(None, description="Name of a weight map of the mesh: the pin "
                                "weight per vertex (1 exact, 0 free, between: soft).")
    stiffness: PositiveFloat | None = Field(None, description="Soft-pin stiffness in N/m at "
                                            "weight 1 (a vertex of weight w gets w times it); "
                                            "needed with weights.")
    damping: NonNegativeFloat = Field(0.0, description="Soft-pin damping in N*s/m at weight 1, "
                                      "relative to the target's velocity.")

    @model_validator(mode="after")
    def _weights_need_stiffness(self) -> PinConfig:
        if self.weights is not None and self.stiffness is None:
            raise _At(("stiffness",), "a weighted pin needs stiffness (N/m of a weight-1 soft "
                      "pin)")
        if self.weights is None and self.stiffness is not None:
            raise _At(("stiffness",), "stiffness applies to weighted pins only (give weights: "
                      "a weight map)")
        return self


class AttachmentConfig(VertexSelector):
    """Garment vertices attached to a collider's surface: the vertices a selector picks
    (exactly one of corner, edge, indices, box, group, with the pins' meaning), each bound at
    the first frame to its nearest point of the collider (on a mesh: triangle, barycentric
    coordinates and an offset in the triangle's frame; on a rigid shape: its local frame) and
    carried by the collider's motion or animation."""

    collider: Identifier = Field(description="Name of the collider to attach to.")
    stiffness: PositiveFloat | None = Field(None, description="None: hard (the vertices follow "
                                            "the surface exactly, eliminated like pins); else "
                                            "a zero-length spring to the bound point, N/m per "
                                            "vertex.")


def pin_problems(pins: Sequence[VertexSelector], mesh: TriMesh) -> list[tuple[KeyPath, str]]:
    """The pin entries that do not fit ``mesh`` (the garment's rest mesh), as (key path below
    the garment's ``pins``, message): corner or edge pins on a mesh that is not a grid, vertex
    indices out of range, boxes that contain no vertex. Empty when every pin selects at least
    one existing vertex. ``group`` selections are checked by the scene builder
    (``pipeline.scene.selectors``)."""
    n = mesh.n_vertices
    problems: list[tuple[KeyPath, str]] = []
    for k, pin in enumerate(pins):
        if pin.selector in ("corner", "edge") and mesh.grid_shape is None:
            problems.append(((k, pin.selector),
                             f"{pin.selector} pins need a grid garment; use indices or box"))
        elif pin.indices is not None:
            for m, idx in enumerate(pin.indices):
                if idx >= n:
                    problems.append(((k, "indices", m), f"vertex index {idx} out of range: the "
                                     f"garment has {n} vertices (0..{n - 1})"))
        elif pin.box is not None and len(pin.vertex_indices(mesh)) == 0:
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


class MaterialMaps(_Model):
    """Per-vertex factors from the mesh's weight maps (dimensionless): each names a map whose
    value at a vertex multiplies that property there. A spring or hinge takes the mean over
    its vertices, a membrane triangle the mean over its corners; ``mass`` scales the area
    density (a total ``mass`` is kept: the density is renormalized)."""

    stretch: str | None = Field(None, description="Map scaling stretch stiffness (structural "
                                "springs; membrane warp and weft).")
    shear: str | None = Field(None, description="Map scaling shear stiffness.")
    bend: str | None = Field(None, description="Map scaling bending stiffness.")
    mass: str | None = Field(None, description="Map scaling the area density.")

    def named(self) -> dict[str, str]:
        """The maps given, by property."""
        return {k: v for k, v in self.model_dump().items() if v is not None}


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
                               "pipeline.config.presets.PRESETS), or None.")
    model: Literal["springs", "continuum"] = Field("springs", description="Cloth force model.")
    mass: PositiveFloat | None = Field(None, description="Total garment mass in kg.")
    density: PositiveFloat | None = Field(None, description="Areal density in kg/m^2.")
    vertex_mass: PositiveFloat | None = Field(None, description="Mass of every vertex in kg.")
    springs: SpringsConfig | None = Field(None, description="Explicit spring constants.")
    moduli: ModuliConfig | None = Field(None, description="Physical moduli.",
                                        json_schema_extra=_partial_moduli)
    continuum: ContinuumConfig | None = Field(None, description="Continuum-model parameters "
                                              "(model: continuum only).")
    maps: MaterialMaps | None = Field(None, description="Weight maps of the mesh scaling the "
                                      "stiffness and mass per vertex.")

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


# --------------------------------------------------------------------------- sewing
class SeamConfig(_Model):
    """One seam: two vertex groups of the mesh sewn vertex to vertex (each group ordered along
    its boundary, paired in the direction that brings them closest at rest), or every loose
    edge of the mesh (an edge in no face, as Blender's sewing springs)."""

    groups: tuple[str, str] | None = Field(None, description="Two vertex groups of equal "
                                           "size to sew together.")
    loose_edges: Annotated[bool, Strict()] = Field(False, description="Sew the mesh's loose "
                                                   "edges (OBJ l lines).")

    @model_validator(mode="after")
    def _one_kind(self) -> SeamConfig:
        if (self.groups is None) == (not self.loose_edges):
            raise ValueError("a seam needs exactly one of groups: [a, b], loose_edges: true")
        return self


class SewingConfig(_Model):
    """Seams that pull panel edges together: zero-length springs between stitched vertices,
    their force capped at ``max_force``, with cloth bending across the seam (its rest angle
    flat) so that a closed seam behaves as the cloth around it."""

    stiffness: PositiveFloat = Field(1000.0, description="Stiffness of each stitch in N/m.")
    max_force: PositiveFloat | None = Field(None, description="Largest pull of one stitch in "
                                            "N (beyond stiffness * gap it stays constant); "
                                            "None = no limit.")
    damping: NonNegativeFloat = Field(0.0, description="Damper on each stitch's relative "
                                      "velocity in N*s/m: an open seam closes at about "
                                      "max_force / damping m/s.")
    seams: tuple[SeamConfig, ...] = Field((), description="The seams; a pattern's stitches "
                                          "are added to them.")


class PatternConfig(_Model):
    """A garment given as a GarmentCode sewing pattern (JSON): each panel triangulated at
    ``edge_length``, placed by its translation and rotation, its stitches sewn."""

    path: Path = Field(description="GarmentCode specification JSON; relative paths resolve "
                       "against the config file's directory.")
    edge_length: PositiveFloat = Field(description="Target triangle edge length in m.")

    @field_validator("path")
    @classmethod
    def _exists(cls, path: Path, info: ValidationInfo) -> Path:
        return _existing_file(path, info, "pattern")


# --------------------------------------------------------------------------- garments
class GarmentConfig(_Model):
    """One piece of cloth: its rest shape (grid, mesh or pattern), material, pins and
    sewing."""

    name: Identifier = Field(description="Unique garment name: letters, digits, _ . -, not "
                             "starting with a dot.")
    grid: GridConfig | None = Field(None, description="Generated rectangular grid.")
    mesh: MeshConfig | None = Field(None, description="Rest mesh read from a file.")
    pattern: PatternConfig | None = Field(None, description="Sewing pattern read from a "
                                          "GarmentCode JSON file.")
    material: MaterialConfig = Field(description="Preset name or material mapping.")
    pins: tuple[PinConfig, ...] = Field((), description="Pinned vertex groups.")
    sewing: SewingConfig | None = Field(None, description="Seams and stitch parameters "
                                        "(a pattern is sewn with the defaults without it).")
    attachments: tuple[AttachmentConfig, ...] = Field(
        (), description="Vertex groups attached to a collider's surface (see AttachmentConfig).")

    @model_validator(mode="after")
    def _shape_and_pins(self) -> GarmentConfig:
        shapes = [k for k in ("grid", "mesh", "pattern") if getattr(self, k) is not None]
        if len(shapes) != 1:
            got = f"got {', '.join(shapes)}" if shapes else "got none"
            where = (shapes[-1],) if len(shapes) > 1 else ()
            raise _At(where, f"give exactly one of grid, mesh, pattern ({got})")
        if self.grid is not None:
            for key, groups in (("pins", self.pins), ("attachments", self.attachments)):
                problems = pin_problems(groups, self.grid.rest_mesh())
                if problems:
                    where, message = problems[0]
                    raise _At((key,) + where, message)
        # Mesh pins are checked by the scene builder, against the mesh it reads.
        return self


# --------------------------------------------------------------------------- wind
class WindConfig(_Model):
    """Spatially uniform wind; see pipeline.config.curves.make_wind."""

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
    centre), both keyframed by frame (see pipeline.config.curves.Curve)."""

    translate: Vec3Curve | None = Field(None, description="Offset in m: a 3-vector or "
                                        "{keys: [[frame, [x, y, z]], ...], interpolation}.")
    rotate: Vec3Curve | None = Field(None, description="Euler angles XYZ (extrinsic) in "
                                     "degrees: a 3-vector or a keyframed curve of 3-vectors.")


class _ColliderBase(_Model):
    name: Identifier = Field(description="Collider name, unique in the shot: letters, digits, "
                             "_ . -, not starting with a dot.")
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
    """A triangle mesh read from a file (path/prim/scale as for mesh garments);
    counter-clockwise faces point out. A USD mesh whose points are time-sampled, or a mesh
    with a PC2 ``cache``, deforms with its animation (time code = frame)."""

    type: Literal["mesh"]
    cache: Path | None = Field(None, description="PC2 point cache animating the mesh's "
                               "vertices (same vertex order; frame = the cache's start frame "
                               "plus its sample rate per sample); relative paths resolve "
                               "against the config file's directory.")

    @field_validator("cache")
    @classmethod
    def _cache_exists(cls, path: Path | None, info: ValidationInfo) -> Path | None:
        if path is None:
            return None
        base = Path((info.context or {}).get("base_dir", "."))
        path = (base / path.expanduser()).resolve()
        if not path.is_file():
            raise ValueError(f"point cache not found: {path}")
        return path


ColliderConfig = Annotated[
    Union[PlaneColliderConfig, SphereColliderConfig, BoxColliderConfig,  # noqa: UP007
          CapsuleColliderConfig, MeshColliderConfig],
    Field(discriminator="type"),
]


_COLLIDER_TYPES = {"plane": PlaneColliderConfig, "sphere": SphereColliderConfig,
                   "box": BoxColliderConfig, "capsule": CapsuleColliderConfig,
                   "mesh": MeshColliderConfig}


class SelfCollisionConfig(_Model):
    """Cloth-cloth contact: point-triangle and edge-edge, with continuous checks (see
    solvers.contact.SelfContact)."""

    thickness: PositiveFloat = Field(description="Distance in m kept between layers of cloth "
                                     "(about the cloth's thickness; smaller than its edges).")
    stiffness: PositiveFloat | None = Field(None, description="Repulsion in N/m inside the "
                                            "thickness; default 0.5 * min vertex mass / dt^2 "
                                            "(explicit force).")
    friction: NonNegativeFloat = Field(0.3, description="Coulomb friction between layers "
                                       "(dimensionless).")
    rings: int = Field(2, ge=1, le=6, description="Rest-mesh neighbours within this many "
                       "edges do not repel each other (continuous checks still keep them from "
                       "passing through).")


class ContactConfig(_Model):
    """Contact parameters shared by all colliders (see solvers.contact)."""

    stiffness: PositiveFloat | None = Field(None, description="Penalty stiffness k_c in N/m; "
                                            "default m_i / dt^2 + 10 * (sum of spring "
                                            "stiffness at the vertex) for implicit "
                                            "integrators, 0.5 m_i / dt^2 for explicit ones.")
    friction_damping: PositiveFloat = Field(100.0, description="Static-friction damper as a "
                                            "multiple of m_i / dt (dimensionless); explicit "
                                            "integrators use at most 1.")
    self_collision: SelfCollisionConfig | None = Field(None, description="Self-contact; "
                                                       "absent = off.")


# --------------------------------------------------------------------------- preview
UnitFloat = Annotated[float, Strict(), Field(ge=0.0, le=1.0)]
Pixels = Annotated[int, Strict(), Field(ge=64, le=4096)]


class PreviewCameraConfig(_Model):
    """The preview camera. By default it looks from ``azimuth``/``elevation`` and stands just
    far enough away to hold the cloth and the drawn colliders over the whole shot."""

    position: Vec3 | None = Field(None, description="Eye position in m; default: framed "
                                  "on the shot along azimuth/elevation.")
    target: Vec3 | None = Field(None, description="Point looked at in m; default: the centre "
                                "of the framed cloth and colliders.")
    azimuth: Float = Field(-75.0, description="View direction about the up axis in degrees, "
                           "from +x towards +y (Z up) or -z (Y up): where the eye stands.")
    elevation: Annotated[float, Strict(), Field(ge=-89.0, le=89.0)] = Field(
        30.0, description="Eye height above the horizon in degrees, -89..89.")
    fov: Annotated[float, Strict(), Field(gt=1.0, lt=150.0)] = Field(
        30.0, description="Vertical field of view in degrees.")
    follow: Literal["auto"] | bool = Field(
        "auto", description="Move the camera with the cloth (same direction and distance, "
        "looking at the cloth's centre smoothed over half a second): true, false, or auto = "
        "when that centre travels farther than half the cloth's size over the shot.")

    @model_validator(mode="after")
    def _eye_not_on_target(self) -> PreviewCameraConfig:
        if self.position is not None and self.target is not None \
                and np.allclose(self.position, self.target):
            raise _At(("position",), "camera position and target must differ")
        return self


class PreviewConfig(_Model):
    """What ``outputs: [preview]`` draws: a contact sheet of panels and a movie."""

    camera: PreviewCameraConfig = Field(default_factory=PreviewCameraConfig,
                                        description="Camera (default: framed on the shot).")
    resolution: tuple[Pixels, Pixels] | None = Field(
        None, description="Width and height of one panel and of the movie in px, 64..4096; "
        "default 480 wide and as high as the framed scene's shape asks (3:4 to 16:9).")
    frames: Annotated[int, Strict(), Field(ge=1, le=100)] | tuple[Int, ...] = Field(
        9, description="Contact-sheet panels: a count of evenly spaced frames (first and "
        "last included), or a list of frame numbers in the shot's range.")
    columns: Annotated[int, Strict(), Field(ge=1)] | None = Field(
        None, description="Contact-sheet columns; default ceil(sqrt(panels)).")
    colliders: Literal["all", "none"] | tuple[Identifier, ...] = Field(
        "all", description="Colliders to draw: all, none, or a list of names.")
    background: tuple[UnitFloat, UnitFloat, UnitFloat] = Field(
        (1.0, 1.0, 1.0), description="Background colour, RGB in 0..1.")
    grid: bool = Field(True, description="Draw a ground grid under the scene (on a "
                       "horizontal plane collider where there is one).")
    labels: bool = Field(True, description="Write the shot name and frame number on each "
                         "panel and movie frame.")
    video: bool = Field(True, description="Also write the movie (<shot>_preview.mp4).")
    video_fps: PositiveFloat | None = Field(
        12.0, description="Movie frame rate in 1/s: every round(fps / video_fps)-th frame of "
        "the shot, played in real time; null: every frame.")


# --------------------------------------------------------------------------- the shot
class ShotConfig(_Model):
    """A whole shot: timing, global forces, solver, garments, wind and outputs.

    One loaded by ``load_config`` also keeps where its values came from (a ``ConfigSource``:
    file, YAML lines, ``--set`` paths) for ``error``. That is not one of its fields: it is not
    dumped or hashed, and two configs with equal fields are equal wherever they came from.
    """

    _source: ConfigSource | None = PrivateAttr(None)

    shot: Identifier = Field(description="Shot name, the output folder's and files' name: "
                             "letters, digits, _ . -, not starting with a dot.")
    fps: PositiveFloat = Field(24.0, description="Frames per second (1/s), > 0.")
    frames: FrameRange = Field(description="Frame range (frames), end > start.")
    substeps: Union[Annotated[int, Strict(), Field(ge=1)], Literal["auto"]] = Field(  # noqa: UP007
        1, description="Solver steps per frame (count); dt = 1 / (fps * substeps) s. auto: "
        "chosen frame by frame to keep integrator.error_tolerance (the integrator defaults "
        "to auto, the method that meets it at the least cost)."
    )
    gravity: Vec3 = Field((0.0, 0.0, -9.81), description="Gravitational acceleration in m/s^2.")
    air_drag: NonNegativeFloat = Field(
        0.0, description="Linear air drag per unit area in kg/(m^2 s), >= 0."
    )
    integrator: IntegratorSection = Field(
        default_factory=lambda: INTEGRATOR_MODELS[DEFAULT_INTEGRATOR](),
        description="Time integrator and its options (each method takes its own; without "
        f"name: {DEFAULT_INTEGRATOR}).",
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
    preview: PreviewConfig = Field(
        default_factory=PreviewConfig, description="Camera, panels and look of the preview "
        "output.")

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

    @model_validator(mode="before")
    @classmethod
    def _auto_integrator(cls, data: Any) -> Any:
        """With ``substeps: auto`` an integrator section without a name (or no section) is
        ``auto``."""
        if isinstance(data, dict) and data.get("substeps") == "auto":
            section = data.get("integrator")
            if section is None:
                return {**data, "integrator": {"name": AUTO}}
            if isinstance(section, dict) and "name" not in section:
                return {**data, "integrator": {**section, "name": AUTO}}
        return data

    @model_validator(mode="after")
    def _error_control(self) -> ShotConfig:
        integ = self.integrator
        if self.substeps != "auto":
            if getattr(integ, "error_tolerance", None) is not None:
                raise _At(("integrator", "error_tolerance"), "error_tolerance applies with "
                          "substeps: auto only (the substeps are fixed here)")
            if integ.name == AUTO:
                raise _At(("integrator", "name"), "integrator auto chooses the method for "
                          "substeps: auto; with fixed substeps name one of "
                          f"{', '.join(sorted(INTEGRATORS))}")
        elif integ.name != AUTO and INTEGRATORS[integ.name].error_control is None:
            able = sorted(n for n, c in INTEGRATORS.items() if c.error_control is not None)
            raise _At(("substeps",), f"substeps: auto needs an integrator with an error "
                      f"estimate; {integ.name} has none (use auto or one of "
                      f"{', '.join(able)})")
        return self

    @model_validator(mode="after")
    def _attached_to_colliders(self) -> ShotConfig:
        names = {c.name: c for c in self.colliders}
        for gi, g in enumerate(self.garments):
            for k, a in enumerate(g.attachments):
                if a.collider not in names:
                    raise _At(("garments", gi, "attachments", k, "collider"),
                              _unknown("collider", a.collider, names))
        return self

    @model_validator(mode="after")
    def _preview_refs(self) -> ShotConfig:
        pv = self.preview
        if not isinstance(pv.frames, int):
            for k, f in enumerate(pv.frames):
                if not self.frames.start <= f <= self.frames.end:
                    raise _At(("preview", "frames", k), f"frame {f} is outside the shot's "
                              f"range {self.frames.start}..{self.frames.end}")
        if not isinstance(pv.colliders, str):
            names = [c.name for c in self.colliders]
            for k, name in enumerate(pv.colliders):
                if name not in names:
                    raise _At(("preview", "colliders", k), f"no collider named '{name}' "
                              f"(colliders: {', '.join(names) or 'none'})")
        return self

    @model_validator(mode="after")
    def _remember_source(self, info: ValidationInfo) -> ShotConfig:
        self._source = (info.context or {}).get("source")
        return self

    def __eq__(self, other: object) -> bool:
        # the fields only: pydantic's own __eq__ would also compare the private _source
        if not isinstance(other, ShotConfig):
            return NotImplemented
        return type(self) is type(other) and self.__dict__ == other.__dict__

    def error(self, path: KeyPath, message: str, file: str = "<config>") -> ConfigError:
        """A ``ConfigError`` about the value at key ``path``, e.g. ``("garments", 0, "pins",
        1, "box")``: at its file and line if this config came from ``load_config`` (no line,
        marked ``from --set``, if an override gave the value), else in ``file``, line
        unknown."""
        if self._source is not None:
            return self._source.error(path, message)
        return ConfigError(file, None, ".".join(str(p) for p in path), message)

    @property
    def dt(self) -> float:
        """Solver time step in s: ``1 / (fps * substeps)``; with ``substeps: auto`` the frame,
        ``1 / fps`` (the controller divides it)."""
        return 1.0 / (self.fps * self.fixed_substeps)

    @property
    def fixed_substeps(self) -> int:
        """``substeps``, or 1 with ``substeps: auto`` (a frame is one controlled interval)."""
        return 1 if self.substeps == "auto" else int(self.substeps)
