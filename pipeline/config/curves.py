"""Time signals for shot configs: keyframed curves, seeded gusts, the wind field, pin motion.

Frames and seconds
------------------
Keyframes are given in *frames* (the shot's frame numbers, e.g. ``1 .. 120``); the simulator
works in *seconds* since the start of the shot. The conversion used throughout is::

    frame = frame_start + t * fps

so ``t = 0`` is the first frame of the shot.

Interpolation
-------------
``constant``
    Step function: holds the value of the last key at or before ``frame``.
``linear``
    Piecewise linear between keys.
``smooth``
    C1 piecewise cubic Hermite with a *zero tangent at every key*, i.e. a smoothstep
    ``s(u) = 3u^2 - 2u^3`` between consecutive keys. It was chosen over Catmull-Rom because it
    never overshoots: every value lies between the two neighbouring keys, so a non-negative
    speed curve stays non-negative and a curve never leaves the range of its keys. The price
    is that motion eases in and out at every key.

All three clamp outside the key range (the first key's value before it, the last key's value
after it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    GetJsonSchemaHandler,
    PlainValidator,
    PrivateAttr,
    Strict,
    WithJsonSchema,
    model_validator,
)
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import core_schema as cs

Interpolation = Literal["constant", "linear", "smooth"]
_Float = Annotated[float, Strict()]


def _key_value(value: Any) -> float | tuple[float, ...]:
    """A key value: a finite number or a non-empty list of finite numbers."""
    def number(x: Any) -> float:
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise ValueError(f"a key value must be a finite number or a list of finite numbers "
                             f"(got {x!r})")
        return float(x)

    if isinstance(value, list | tuple):
        if not value:
            raise ValueError("a key value must not be an empty list")
        return tuple(number(x) for x in value)
    return number(value)


# Typed ``Any`` for pydantic (the validator does the work): a ``float | tuple`` union would make
# the serializer second-guess the already-validated values.
_Value = Annotated[
    Any,
    PlainValidator(_key_value),
    WithJsonSchema({"anyOf": [{"type": "number"},
                              {"type": "array", "items": {"type": "number"}, "minItems": 1}]}),
]

# Number of sinusoids summed by ``Gusts``: enough to look irregular, few enough to stay cheap.
_N_GUST_MODES = 4


class _KeyError(ValueError):
    """A curve validation failure at a sub-path ``where`` of the curve (kept by the config's
    error reporting, which looks for a ``where`` attribute)."""

    def __init__(self, where: tuple[str | int, ...], message: str) -> None:
        super().__init__(message)
        self.where = where


class _Signal(BaseModel):
    """Frozen model with derived numpy arrays in private attributes.

    Equality and hashing look at the fields only: the private arrays are derived from them,
    and pydantic's default ``__eq__`` would compare the arrays (ambiguous truth value).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(getattr(self, f) == getattr(other, f) for f in type(self).model_fields)

    def __hash__(self) -> int:
        return hash((type(self),) + tuple(getattr(self, f) for f in type(self).model_fields))


class Curve(_Signal):
    """A keyframed scalar or vector value, evaluated at (fractional) frame numbers.

    Built from a plain number (a constant scalar), a list of numbers (a constant vector) or a
    mapping ``{keys: [[frame, value], ...], interpolation: constant|linear|smooth}``. Key frames
    must increase strictly; all values must be scalars, or all vectors of one length. The unit
    of the values is the unit of the config field that holds the curve.

    Examples
    --------
    >>> c = Curve.model_validate({"keys": [[1, 0.0], [11, 10.0]], "interpolation": "linear"})
    >>> float(c(6))
    5.0
    """

    keys: tuple[tuple[_Float, _Value], ...] = Field(
        min_length=1,
        description="Keyframes as [frame, value] pairs; frames in shot frames, strictly "
        "increasing; value in the unit of the field holding the curve (scalar or vector).",
    )
    interpolation: Interpolation = Field(
        "linear",
        description="constant (step, holds the previous key), linear, or smooth (C1 "
        "smoothstep between keys, zero tangent at every key, no overshoot).",
    )

    _frames: np.ndarray = PrivateAttr()
    _values: np.ndarray = PrivateAttr()

    @model_validator(mode="before")
    @classmethod
    def _from_shorthand(cls, data: Any) -> Any:
        # A number or a list of numbers is a constant curve with a single key.
        if isinstance(data, int | float) and not isinstance(data, bool):
            return {"keys": [[0.0, data]], "interpolation": "constant"}
        if isinstance(data, list | tuple) and all(
            isinstance(x, int | float) and not isinstance(x, bool) for x in data
        ):
            return {"keys": [[0.0, list(data)]], "interpolation": "constant"}
        if not isinstance(data, dict | Curve):
            raise ValueError("expected a number, a list of numbers or {keys: [[frame, value], "
                             f"...], interpolation: constant|linear|smooth}} (got {data!r})")
        return data

    @model_validator(mode="after")
    def _check_keys(self) -> Curve:
        frames = np.array([k[0] for k in self.keys], dtype=np.float64)
        for k in np.flatnonzero(np.diff(frames) <= 0):
            raise _KeyError(("keys", int(k) + 1, 0), f"key frames must be strictly increasing "
                            f"(frame {frames[k + 1]:g} follows {frames[k]:g})")
        shape = np.shape(self.keys[0][1])
        for k, key in enumerate(self.keys):
            if np.shape(key[1]) != shape:
                raise _KeyError(("keys", k, 1), "key values must be all scalars or all vectors "
                                "of the same length as the first")
        self._frames = frames
        self._values = np.array([k[1] for k in self.keys], dtype=np.float64)
        self._frames.flags.writeable = False
        self._values.flags.writeable = False
        return self

    @classmethod
    def __get_pydantic_json_schema__(
        cls, core_schema: cs.CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        keyed = handler(core_schema)
        return {
            "anyOf": [
                {"type": "number", "description": "A constant value."},
                {"type": "array", "items": {"type": "number"}, "description": "A constant vector."},
                keyed,
            ]
        }

    # ------------------------------------------------------------------ evaluation
    @property
    def is_vector(self) -> bool:
        """Whether the values are vectors (``dim`` components) rather than scalars."""
        return self._values.ndim == 2

    @property
    def dim(self) -> int:
        """Number of components of a value (0 for a scalar curve)."""
        return self._values.shape[1] if self.is_vector else 0

    @property
    def values(self) -> np.ndarray:
        """Key values, ``(k,)`` or ``(k, dim)``, read-only."""
        return self._values

    @property
    def frames(self) -> np.ndarray:
        """Key frames, ``(k,)``, read-only."""
        return self._frames

    def _segment(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segment index ``i`` (keys ``i, i+1``) and local parameter ``u`` in [0, 1]."""
        f = self._frames
        if len(f) == 1:
            return np.zeros(frame.shape, dtype=np.intp), np.zeros(frame.shape)
        i = np.clip(np.searchsorted(f, frame, side="right") - 1, 0, len(f) - 2)
        u = np.clip((frame - f[i]) / (f[i + 1] - f[i]), 0.0, 1.0)
        return i, u

    def __call__(self, frame: float | np.ndarray) -> float | np.ndarray:
        """Evaluate the curve.

        Parameters
        ----------
        frame : float or ndarray, shape (n,)
            Frame number(s), fractional allowed.

        Returns
        -------
        float or ndarray
            A float for a scalar curve at a scalar frame; shape ``(dim,)`` for a vector curve at
            a scalar frame; ``(n,)`` or ``(n, dim)`` for an array of frames.
        """
        fr = np.asarray(frame, dtype=np.float64)
        i, u = self._segment(fr)
        v = self._values
        if len(v) == 1:
            out = np.broadcast_to(v[0], fr.shape + v.shape[1:]).copy()
        elif self.interpolation == "constant":
            # u == 1 only when clamped past the last key: then hold the last key.
            out = np.where(_expand(u >= 1.0, v), v[i + 1], v[i])
        else:
            w = u if self.interpolation == "linear" else u * u * (3.0 - 2.0 * u)
            out = v[i] + _expand(w, v) * (v[i + 1] - v[i])
        if out.ndim == 0:
            return float(out)
        return out

    def derivative(self, frame: float | np.ndarray) -> float | np.ndarray:
        """Analytic derivative with respect to the frame number (value unit per frame).

        Zero outside the key range and for ``constant`` curves (the steps are not
        differentiable; their impulses are ignored). For ``linear`` curves the derivative is
        discontinuous at interior keys; there it is the slope of the *following* segment.
        """
        fr = np.asarray(frame, dtype=np.float64)
        v = self._values
        shape = fr.shape + v.shape[1:]
        if len(v) == 1 or self.interpolation == "constant":
            out = np.zeros(shape)
        else:
            i, u = self._segment(fr)
            f = self._frames
            inside = (fr >= f[0]) & (fr < f[-1])
            if self.interpolation == "linear":
                dw = inside.astype(np.float64)
            else:
                dw = np.where(inside, 6.0 * u * (1.0 - u), 0.0)
            out = _expand(dw / (f[i + 1] - f[i]), v) * (v[i + 1] - v[i])
        if out.ndim == 0:
            return float(out)
        return out


def _expand(w: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Append an axis to the per-frame array ``w`` when ``values`` are vectors."""
    return w[..., None] if values.ndim == 2 else w


class Gusts(_Signal):
    """A deterministic, seeded, smooth random gust signal added to the wind speed.

    ``g(t) = amplitude * sum_k w_k sin(2 pi f_k t + phi_k)`` with ``_N_GUST_MODES`` modes whose
    frequencies ``f_k`` are drawn uniformly in ``[0.5, 1.5] / period``, phases ``phi_k``
    uniformly in ``[0, 2 pi)`` and positive weights ``w_k`` summing to one, all from
    ``numpy.random.default_rng(seed)``. Hence ``|g(t)| <= amplitude`` for every ``t``, the
    signal has zero mean, is infinitely smooth, and the same seed always gives the same signal.
    """

    amplitude: Annotated[float, Strict(), Field(ge=0.0)] = Field(
        description="Peak gust speed in m/s: |g(t)| never exceeds it."
    )
    period: Annotated[float, Strict(), Field(gt=0.0)] = Field(
        description="Typical gust period in s; mode frequencies lie in [0.5, 1.5] / period."
    )
    seed: Annotated[int, Strict(), Field(ge=0)] = Field(
        0, description="Random seed (dimensionless); same seed, same gusts."
    )

    _freq: np.ndarray = PrivateAttr()
    _phase: np.ndarray = PrivateAttr()
    _weight: np.ndarray = PrivateAttr()

    def model_post_init(self, context: Any) -> None:
        rng = np.random.default_rng(self.seed)
        self._freq = rng.uniform(0.5, 1.5, _N_GUST_MODES) / self.period
        self._phase = rng.uniform(0.0, 2.0 * math.pi, _N_GUST_MODES)
        w = rng.uniform(0.5, 1.0, _N_GUST_MODES)
        self._weight = w / w.sum()

    def __call__(self, t: float | np.ndarray) -> float | np.ndarray:
        """Gust speed in m/s at time(s) ``t`` in s (scalar in, float out; array in, array out)."""
        tt = np.asarray(t, dtype=np.float64)
        arg = 2.0 * math.pi * tt[..., None] * self._freq + self._phase
        g = self.amplitude * (np.sin(arg) @ self._weight)
        return float(g) if g.ndim == 0 else g


@dataclass(frozen=True)
class WindField:
    """Spatially uniform wind velocity as a function of time.

    ``velocity(t) = unit(direction(frame)) * (speed(frame) + gusts(t))`` with
    ``frame = frame_start + t * fps``. The sum ``speed + gust`` is not clamped: a gust larger
    than the mean speed briefly reverses the wind, as real turbulence does.

    Attributes
    ----------
    direction : Curve
        Wind direction (any nonzero length; normalised on evaluation), 3-vectors.
    speed : Curve
        Mean wind speed in m/s, scalar.
    gusts : Gusts or None
        Gust speed added to ``speed`` in m/s, or None for steady wind.
    fps : float
        Frames per second of the shot.
    frame_start : float
        Shot frame at ``t = 0``.
    """

    direction: Curve
    speed: Curve
    gusts: Gusts | None
    fps: float
    frame_start: float = 0.0

    def velocity(self, t: float) -> np.ndarray:
        """Wind velocity in m/s, shape (3,), at time ``t`` in s since the shot start."""
        frame = self.frame_start + t * self.fps
        d = np.asarray(self.direction(frame), dtype=np.float64)
        s = float(self.speed(frame))
        if self.gusts is not None:
            s += float(self.gusts(t))
        return d * (s / np.linalg.norm(d))

    __call__ = velocity

    def velocities(self, t: np.ndarray) -> np.ndarray:
        """``velocity`` at each of the times ``t`` (k,) in s, vectorized: (k, 3) m/s."""
        tt = np.asarray(t, dtype=np.float64).reshape(-1)
        frame = self.frame_start + tt * self.fps
        d = np.broadcast_to(np.asarray(self.direction(frame), np.float64), (len(tt), 3))
        s = np.broadcast_to(np.asarray(self.speed(frame), np.float64), (len(tt),))
        if self.gusts is not None:
            s = s + self.gusts(tt)
        return d * (s / np.linalg.norm(d, axis=1))[:, None]


@dataclass(frozen=True)
class Translation:
    """A keyframed pin offset as a function of time.

    ``offset(t) = translate(frame_start + t * fps)`` in m; its time derivative is analytic:
    ``velocity(t) = fps * translate'(frame)`` in m/s (see ``Curve.derivative``: zero for
    ``constant`` curves and outside the key range).
    """

    translate: Curve
    frame_start: float
    fps: float

    def __call__(self, t: float) -> np.ndarray:
        """Offset from the rest position in m, shape (3,), at time ``t`` in s."""
        return np.asarray(self.translate(self.frame_start + t * self.fps), dtype=np.float64)

    offset = __call__

    def velocity(self, t: float) -> np.ndarray:
        """Time derivative of the offset in m/s, shape (3,), at time ``t`` in s."""
        d = self.translate.derivative(self.frame_start + t * self.fps)
        return self.fps * np.asarray(d, dtype=np.float64)


def make_translation(motion: Any, frame_start: float, fps: float) -> Translation:
    """Build the time function of a pin's motion.

    Parameters
    ----------
    motion : PinMotion or Curve
        A pin's ``motion`` config (its ``translate`` curve is used) or the curve itself;
        3-vector offsets in m keyed by frame.
    frame_start : float
        Shot frame at ``t = 0`` (``cfg.frames.start``).
    fps : float
        Frames per second (``cfg.fps``).

    Returns
    -------
    Translation
        Callable ``t [s] -> (3,) offset [m]`` with a ``velocity(t) -> (3,) [m/s]`` method.
    """
    curve = motion if isinstance(motion, Curve) else motion.translate
    if curve.dim != 3:
        raise ValueError("a pin translation needs 3-vector values")
    return Translation(translate=curve, frame_start=float(frame_start), fps=float(fps))


def make_wind(cfg: Any) -> WindField | None:
    """The wind field of a shot, or None when the shot has no wind.

    Parameters
    ----------
    cfg : ShotConfig
        A validated shot config; reads ``cfg.wind``, ``cfg.fps`` and ``cfg.frames.start``.
        The drag coefficient stays in ``cfg.wind.drag`` (kg/(m^2 s)).
    """
    wind = cfg.wind
    if wind is None:
        return None
    return WindField(
        direction=wind.direction,
        speed=wind.speed,
        gusts=wind.gusts,
        fps=float(cfg.fps),
        frame_start=float(cfg.frames.start),
    )


__all__ = [
    "Curve",
    "Gusts",
    "Interpolation",
    "Translation",
    "WindField",
    "make_translation",
    "make_wind",
]
