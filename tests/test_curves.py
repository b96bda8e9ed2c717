"""Keyframed curves, gusts, the wind field and pin motion against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from pipeline.config.curves import Curve, Gusts, WindField, make_translation


def curve(keys, interpolation="linear") -> Curve:
    return Curve.model_validate({"keys": keys, "interpolation": interpolation})


KEYS = [[1, 0.0], [11, 10.0], [21, 4.0]]


def test_linear_at_and_between_keys():
    c = curve(KEYS)
    assert [c(f) for f in (1, 11, 21)] == [0.0, 10.0, 4.0]
    assert c(6) == pytest.approx(5.0)  # halfway 0 -> 10
    assert c(13.5) == pytest.approx(10.0 - 0.25 * 6.0)  # quarter of the way 10 -> 4


def test_constant_holds_previous_key():
    c = curve(KEYS, "constant")
    assert [c(f) for f in (1, 5, 10.999, 11, 20.9, 21)] == [0.0, 0.0, 0.0, 10.0, 10.0, 4.0]


def test_smooth_is_smoothstep_between_keys():
    c = curve(KEYS, "smooth")
    assert [c(f) for f in (1, 11, 21)] == [0.0, 10.0, 4.0]
    # u = 0.25: s = 3u^2 - 2u^3 = 0.15625, so 0 + 0.15625 * 10.
    assert c(3.5) == pytest.approx(1.5625)
    assert c(6) == pytest.approx(5.0)  # s(1/2) = 1/2
    # Zero tangent at every key (C1, no overshoot): central difference ~ 0 at the middle key.
    h = 1e-4
    assert (c(11 + h) - c(11 - h)) / (2 * h) == pytest.approx(0.0, abs=1e-2)
    values = c(np.linspace(1, 21, 401))
    assert values.min() >= 0.0 and values.max() <= 10.0


def test_clamps_outside_key_range():
    for kind in ("constant", "linear", "smooth"):
        c = curve(KEYS, kind)
        assert c(-100) == 0.0 and c(0.5) == 0.0
        assert c(21.5) == 4.0 and c(1e6) == 4.0


def test_vectorized_scalar_and_vector_curves():
    c = curve(KEYS)
    frames = np.array([0.0, 1.0, 6.0, 11.0, 16.0, 30.0])
    np.testing.assert_allclose(c(frames), [0.0, 0.0, 5.0, 10.0, 7.0, 4.0])
    v = curve([[0, [0.0, 0.0, 0.0]], [10, [1.0, -2.0, 4.0]]])
    out = v(np.array([0.0, 5.0, 20.0]))
    assert out.shape == (3, 3)
    np.testing.assert_allclose(out, [[0, 0, 0], [0.5, -1.0, 2.0], [1.0, -2.0, 4.0]])
    assert v(5.0).shape == (3,) and v.dim == 3 and c.dim == 0


def test_shorthands_are_constant():
    assert Curve.model_validate(3.5)(100) == 3.5
    np.testing.assert_array_equal(Curve.model_validate([0, 1, 0])(np.arange(2)), [[0, 1, 0]] * 2)


def test_single_key_is_constant_everywhere():
    c = curve([[5, 2.0]], "smooth")
    np.testing.assert_array_equal(c(np.array([0.0, 5.0, 9.0])), [2.0, 2.0, 2.0])


def test_derivative_is_analytic():
    lin = curve(KEYS)
    assert lin.derivative(6) == pytest.approx(1.0)  # 10 / 10 frames
    assert lin.derivative(15) == pytest.approx(-0.6)
    assert lin.derivative(0) == 0.0 and lin.derivative(30) == 0.0
    smooth = curve(KEYS, "smooth")
    # d/df [10 s((f-1)/10)] = 10 * 6u(1-u) / 10; at u = 1/2 that is 1.5 per frame.
    assert smooth.derivative(6) == pytest.approx(1.5)
    h = 1e-5
    for f in (3.3, 8.0, 14.2, 19.9):
        fd = (smooth(f + h) - smooth(f - h)) / (2 * h)
        assert smooth.derivative(f) == pytest.approx(fd, rel=1e-6)
    assert curve(KEYS, "constant").derivative(6) == 0.0


@pytest.mark.parametrize("bad", [
    {"keys": []},
    {"keys": [[2, 1.0], [1, 2.0]]},
    {"keys": [[1, 1.0], [1, 2.0]]},
    {"keys": [[1, 1.0], [2, [1.0, 2.0]]]},
    {"keys": [[1, float("nan")]]},
    {"keys": [[1, 1.0]], "interpolation": "cubic"},
    {"keys": [[1, 1.0]], "extra": 1},
    "fast",
    True,
])
def test_invalid_curves_rejected(bad):
    with pytest.raises(ValidationError):
        Curve.model_validate(bad)


def test_gusts_deterministic_by_seed_and_bounded():
    t = np.linspace(0.0, 30.0, 3001)
    a = Gusts(amplitude=2.0, period=1.5, seed=7)
    b = Gusts(amplitude=2.0, period=1.5, seed=7)
    c = Gusts(amplitude=2.0, period=1.5, seed=8)
    np.testing.assert_array_equal(a(t), b(t))
    assert not np.allclose(a(t), c(t))
    assert np.abs(a(t)).max() <= 2.0
    assert np.abs(a(t)).max() > 1.0  # the bound is not trivially met by a tiny signal
    assert a(0.25) == pytest.approx(float(a(np.array([0.25]))[0]))
    assert Gusts(amplitude=0.0, period=1.0, seed=1)(3.0) == 0.0


def test_gusts_vary_on_the_period_scale():
    g = Gusts(amplitude=1.0, period=2.0, seed=3)
    t = np.linspace(0.0, 200.0, 20001)
    x = g(t)
    # Mode frequencies lie in [0.5, 1.5] / period: mean zero-crossing rate 2 f in [0.5, 1.5]/s.
    crossings = np.count_nonzero(np.diff(np.sign(x)) != 0) / 200.0
    assert 0.4 <= crossings <= 1.6
    assert abs(x.mean()) < 0.1


def test_wind_field_velocity():
    direction = Curve.model_validate([0.0, 3.0, 4.0])  # normalised to (0, 0.6, 0.8)
    speed = curve([[1, 0.0], [25, 12.0]])
    w = WindField(direction=direction, speed=speed, gusts=None, fps=24.0, frame_start=1.0)
    # t = 0.5 s -> frame 13, halfway: 6 m/s.
    np.testing.assert_allclose(w.velocity(0.5), [0.0, 3.6, 4.8])
    np.testing.assert_allclose(w(10.0), [0.0, 7.2, 9.6])  # clamped at 12 m/s
    gusts = Gusts(amplitude=1.0, period=1.0, seed=0)
    wg = WindField(direction=direction, speed=speed, gusts=gusts, fps=24.0, frame_start=1.0)
    np.testing.assert_allclose(wg.velocity(0.5), np.array([0.0, 0.6, 0.8]) * (6.0 + gusts(0.5)))


def test_wind_field_velocities_are_its_velocity_at_each_time():
    """The vectorized ``velocities`` (the compiled leapfrog takes a frame's steps at once)
    equals ``velocity`` time by time: keyed direction and speed, gusts, before, inside and
    after the keys."""
    direction = curve([[1, [1.0, 0.0, 0.0]], [13, [0.0, 1.0, 1.0]], [25, [0.0, 0.0, 2.0]]])
    speed = curve([[1, 0.0], [25, 12.0]], interpolation="smooth")
    gusts = Gusts(amplitude=1.5, period=0.7, seed=4)
    for g in (None, gusts):
        w = WindField(direction=direction, speed=speed, gusts=g, fps=24.0, frame_start=1.0)
        times = np.linspace(-0.2, 1.5, 37)
        np.testing.assert_allclose(w.velocities(times), [w.velocity(t) for t in times],
                                   rtol=1e-14, atol=1e-14)


def test_translation_and_its_velocity():
    keys = [[1, [0.0, 0.0, 0.0]], [25, [0.0, 0.0, 1.2]]]
    lin = make_translation(curve(keys), frame_start=1, fps=24.0)
    np.testing.assert_allclose(lin(0.5), [0.0, 0.0, 0.6])
    np.testing.assert_allclose(lin.velocity(0.5), [0.0, 0.0, 1.2])  # 1.2 m over 1 s
    np.testing.assert_allclose(lin.velocity(2.0), [0.0, 0.0, 0.0])  # after the last key
    smooth = make_translation(curve(keys, "smooth"), frame_start=1, fps=24.0)
    h = 1e-6
    for t in (0.1, 0.5, 0.77):
        fd = (smooth(t + h) - smooth(t - h)) / (2 * h)
        np.testing.assert_allclose(smooth.velocity(t), fd, rtol=1e-5, atol=1e-9)
    with pytest.raises(ValueError, match="3-vector"):
        make_translation(curve([[1, 0.0]]), frame_start=1, fps=24.0)
