"""The Python API (pipeline.api): what a studio tool calls instead of the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.api import Shot, load_shot, run_shot
from pipeline.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_run_shot_returns_the_written_report(tiny_shot, tmp_path):
    shot = load_shot(tiny_shot, ["frames.end=4"])
    assert isinstance(shot, Shot) and shot.name == "tiny" and shot.scene.model.n == 25
    report = run_shot(shot, tmp_path / "out")
    assert report == json.loads((tmp_path / "out" / "tiny" / "report.json").read_text())
    assert report["status"] == "ok" and report["frames_baked"] == 4
    with np.load(tmp_path / "out" / "tiny" / "tiny.npz") as z:
        assert z["positions"].shape == (4, 25, 3)


def test_run_shot_takes_a_path_and_overrides(tiny_shot, tmp_path):
    report = run_shot(tiny_shot, tmp_path / "out", overrides=["shot=other", "frames.end=3"])
    assert report["shot"] == "other" and report["frames_simulated"] == 2
    with pytest.raises(ValueError, match="load_shot"):
        run_shot(load_shot(tiny_shot), tmp_path / "out", overrides=["frames.end=3"])


def test_invalid_shots_raise_config_errors_before_anything_is_written(tiny_shot, tmp_path):
    with pytest.raises(ConfigError) as info:
        load_shot(tiny_shot, ["garments.0.material.springs.shear.stifness=1"])
    assert info.value.key_path == "garments.0.material.springs.shear.stifness"
    with pytest.raises(ConfigError):
        run_shot(tiny_shot, tmp_path / "out", overrides=["garments.0.pins.0.indices=[99]"])
    assert not (tmp_path / "out").exists()


def test_a_diverged_shot_is_a_report_not_an_exception(tiny_shot, tmp_path):
    report = run_shot(tiny_shot, tmp_path / "out",
                      overrides=["integrator={name: explicit_euler}"])
    assert report["status"] == "diverged"
    assert report["divergence"]["frame"] >= 2 and report["divergence"]["suggested_dt"] > 0
    assert not (tmp_path / "out" / "tiny" / "tiny.npz").exists()


def test_a_shot_baked_twice_gives_the_same_frames(tmp_path):
    # draped_fem's bending plasticity changes its scene's rest angles during a bake: the
    # second bake of the same Shot must start from a fresh scene, not the crept one
    shot = load_shot(ROOT / "configs" / "draped_fem.yaml", ["frames.end=12", "outputs=[npz]"])
    a = run_shot(shot, tmp_path / "a")
    b = run_shot(shot, tmp_path / "b")
    assert a["status"] == b["status"] == "ok"
    with np.load(tmp_path / "a" / "draped_fem" / "draped_fem.npz") as za, \
            np.load(tmp_path / "b" / "draped_fem" / "draped_fem.npz") as zb:
        assert np.array_equal(za["positions"], zb["positions"])
