"""Pin entries of one garment that overlap: the same motion is fine, different motions are a
config error (a vertex follows one pin)."""

from __future__ import annotations

import pytest
from click.testing import CliRunner
from models import sheet_shot

from pipeline.cli import main

MOVE = "motion: {translate: {keys: [[1, [0, 0, 0]], [6, [0, 0, 1]]]}}"


def test_two_pin_entries_that_move_one_vertex_differently_are_a_config_error(tmp_path):
    """Pins 0 (fixed) and 1 (moving) both pin vertex 0 exactly: a vertex follows one pin, so
    one motion was dropped without a word (which one depended on the order). Now it is a
    config error naming the later entry and the earlier; the same motion twice, or a
    moving entry over other vertices, is fine."""
    from pipeline.config import ConfigError, load_config
    from pipeline.scene.build import build_scene

    cfg = tmp_path / "small.yaml"
    cfg.write_text(sheet_shot("small", 7))
    for extra, error in [(f"{{indices: [0], {MOVE}}}", "pinned by pins.0 too, and it moves "
                          "and pins.0 does not"),
                         ("{indices: [0, 1]}", None),
                         (f"{{indices: [3], {MOVE}}}", None),
                         # moving alike, as written or in effect
                         ("{indices: [0], motion: {translate: [0, 0, 0]}}", None),
                         ("{indices: [0], motion: {translate: {keys: [[1, [0, 0, 0]]]}}}",
                          None)]:
        c = load_config(cfg, [f"garments.0.pins.1={extra}"])
        if error is None:
            build_scene(c, str(cfg))
            continue
        try:
            build_scene(c, str(cfg))
        except ConfigError as exc:
            text = str(exc)
        else:
            raise AssertionError("no error")
        assert "garments.0.pins.1" in text and "1 of its vertices (vertex 0 first)" in text
        assert error in text, text
    # the same keys, linear against smooth: equal at the keys and half-way between, apart
    # everywhere else (z 0.2 against 0.104 at frame 2)
    keys = "{keys: [[1, [0, 0, 0]], [6, [0, 0, 1]]], interpolation: %s}"
    c = load_config(cfg, ["garments.0.pins.0={indices: [0], motion: {translate: %s}}"
                          % (keys % "linear"),
                          "garments.0.pins.1={indices: [0], motion: {translate: %s}}"
                          % (keys % "smooth")])
    with pytest.raises(ConfigError, match="pins.0 moves otherwise"):
        build_scene(c, str(cfg))
    # two entries with the same keyframes, or a constant offset written two ways, over one
    # vertex: alike
    two = cfg.read_text().replace("      - corner: [x_max, y_min]\n",
                                  f"      - {{corner: [x_max, y_min], {MOVE}}}\n"
                                  f"      - {{indices: [6], {MOVE}}}\n"
                                  "      - {corner: [x_min, y_min], motion: {translate: "
                                  "{keys: [[3, [0, 0, 0]], [5, [0, 0, 0]]]}}}\n")
    assert two != cfg.read_text()
    alike = tmp_path / "alike.yaml"
    alike.write_text(two)
    build_scene(load_config(alike), str(alike))
    r = CliRunner().invoke(main, ["run", str(cfg), "--out", str(tmp_path / "out"), "--set",
                                  f"garments.0.pins.1={{indices: [0], {MOVE}}}"])
    assert r.exit_code == 2 and "garments.0.pins.1" in r.output
