"""Goldens (``tests/golden/*.npz``, regenerated only by ``muslin golden record``) and, separately,
determinism: the same config gives identical arrays in one process and across processes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from models import sheet_shot

from pipeline.checks import golden
from pipeline.cli import main
from pipeline.config import load_config
from pipeline.run.threads import THREAD_ENV
from pipeline.scene.build import build_scene

ROOT = Path(__file__).resolve().parents[1]
SMALL = str(ROOT / "configs" / "hanging_sheet.yaml")
GOLDEN_DIR = ROOT / golden.GOLDEN_SUBDIR
TINY = sheet_shot("tiny", 5)


@pytest.fixture
def tiny(tmp_path) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    return path


def invoke(*args):
    return CliRunner().invoke(main, list(map(str, args)))


# --------------------------------------------------------------------------- goldens
def test_committed_golden_is_compact_and_complete():
    g = golden.load(golden.golden_path("hanging_sheet", GOLDEN_DIR))
    assert g.shot == "hanging_sheet" and g.frames == (1, 60, 120)
    assert g.positions.dtype == np.float64 and g.positions.shape == (3, 33 * 33, 3)
    # (not compared with the current hash: any new config field with a default changes it)
    assert len(g.config_hash) == 64 and int(g.config_hash, 16) >= 0
    assert {"muslin", "numpy", "scipy"} <= set(g.versions)
    assert g.tolerance == golden.DEFAULT_TOLERANCE
    assert golden.golden_path("hanging_sheet", GOLDEN_DIR).stat().st_size < 200_000


def test_golden_check_passes_on_a_small_config():
    r = invoke("golden", "check", SMALL, "--project", ROOT)
    assert r.exit_code == 0, r.output
    assert "hanging_sheet: ok" in r.output


@pytest.mark.slow
def test_golden_check_all_configs():
    """The CI-wide check: every configs/*.yaml against its committed golden (about 35 s of CPU
    for the eight configs present when this was written)."""
    r = invoke("golden", "check", "--project", ROOT)
    assert r.exit_code == 0, r.output
    assert r.output.count(": ok,") == len(list((ROOT / "configs").glob("*.yaml")))


def test_golden_check_fails_when_a_material_value_changes():
    r = invoke("golden", "check", SMALL, "--project", ROOT, "--set",
               "garments.0.material.springs.structural.stiffness=1100")
    assert r.exit_code == 1, r.output
    lines = [ln for ln in r.output.splitlines() if "MISMATCH" in ln]
    assert lines, r.output
    # shot, frame, worst vertex and its deviation in m
    assert lines[0].startswith("hanging_sheet: MISMATCH frame 60: vertex ")
    assert " m (tolerance 1e-06 m)" in lines[0]
    assert "config hash differs" in r.output


def test_record_then_check_round_trip_with_review(tiny, tmp_path):
    gdir = tmp_path / "golden"
    r = invoke("golden", "check", tiny, "--golden-dir", gdir)
    assert r.exit_code == 1 and "missing golden" in r.output

    r = invoke("golden", "record", tiny, "--frames", "1,3,6", "--golden-dir", gdir)
    assert r.exit_code == 0, r.output
    assert golden.load(gdir / "tiny.npz").frames == (1, 3, 6)

    r = invoke("golden", "check", tiny, "--golden-dir", gdir, "--review", "--out", tmp_path)
    assert r.exit_code == 0, r.output
    rrd = tmp_path / "tiny_golden_review.rrd"
    from rerun.chunk import RrdReader

    entities = {c.entity_path for c in RrdReader(rrd).store().stream().to_chunks()}
    assert {"/world/golden", "/world/new"} <= entities

    r = invoke("golden", "record", tiny, "--frames", "1,99", "--golden-dir", gdir)
    # bad usage, found before any bake: exit 2 as for every invalid input (it was 1)
    assert r.exit_code == 2 and "frames [99] are outside" in r.output and "1..6" in r.output


def test_compare_names_the_worst_vertex():
    pos = np.zeros((2, 4, 3))
    g = golden.Golden("s", (1, 5), pos, "h", {}, tolerance=1e-6)
    new = pos.copy()
    new[1, 2] = [3e-6, 4e-6, 0.0]
    new[1, 3] = [1e-7, 0.0, 0.0]
    mismatches, worst = golden.compare(g, new)
    assert mismatches == [golden.FrameMismatch(5, 2, pytest.approx(5e-6))]
    new[0, 0, 0] = np.nan
    assert golden.compare(g, new)[0][0].frame == 1


# --------------------------------------------------------------------------- determinism
def test_same_shot_twice_in_process_is_identical():
    # stiff springs through PARDISO: the path that is not reproducible with several MKL threads
    cfg = load_config(ROOT / "configs" / "stiff_sheet.yaml", ["frames.end=30"])
    a = golden.capture(build_scene(cfg, "stiff"), [10, 30])
    b = golden.capture(build_scene(cfg, "stiff"), [10, 30])
    assert np.array_equal(a, b)


def test_same_shot_in_two_processes_gives_identical_npz_bytes(tmp_path):
    env = {**os.environ, **THREAD_ENV,
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    outs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        subprocess.run([sys.executable, "-m", "pipeline.cli", "run", SMALL, "--quiet",
                        "--out", str(out), "--set", "frames.end=30", "--set", "outputs=[npz]"],
                       cwd=ROOT, env=env, check=True, timeout=300)
        outs.append((out / "hanging_sheet" / "hanging_sheet.npz").read_bytes())
    assert outs[0] == outs[1]


def test_a_larger_tolerance_needs_a_reason_that_every_check_prints(tiny, tmp_path):
    gdir = tmp_path / "golden"
    r = invoke("golden", "record", tiny, "--tolerance", "0.01", "--golden-dir", gdir)
    assert r.exit_code == 2 and "say why with --reason" in r.output
    assert not (gdir / "tiny.npz").exists()
    reason = "it buckles either way"
    r = invoke("golden", "record", tiny, "--tolerance", "0.01", "--reason", reason,
               "--golden-dir", gdir)
    assert r.exit_code == 0, r.output
    g = golden.load(gdir / "tiny.npz")
    assert (g.tolerance, g.tolerance_reason) == (0.01, reason)
    r = invoke("golden", "check", tiny, "--golden-dir", gdir)
    assert r.exit_code == 0 and f"(tolerance: {reason})" in r.output
    # a 2 cm move is beyond even the larger tolerance, and the reason is printed with it
    g.positions[-1, 0, 2] += 0.02
    golden.save(g, gdir)
    r = invoke("golden", "check", tiny, "--golden-dir", gdir)
    assert r.exit_code == 1 and "MISMATCH" in r.output and f"because {reason}" in r.output


def test_only_goldens_that_need_it_have_a_larger_tolerance():
    for path in sorted(GOLDEN_DIR.glob("*.npz")):
        g = golden.load(path)
        assert (g.tolerance > golden.DEFAULT_TOLERANCE) == bool(g.tolerance_reason), path.name
        assert g.tolerance <= 0.01, path.name   # a centimetre at most, and only with a reason


@pytest.mark.parametrize("value", ["inf", "nan"])
def test_a_tolerance_that_is_not_a_finite_length_is_refused(tiny, tmp_path, value):
    """``--tolerance inf`` would pass every check (a 0.23 m change read "ok"), ``nan`` fail
    every one: both are usage errors, and a stored one is refused when it is read."""
    gdir = tmp_path / "golden"
    r = invoke("golden", "record", tiny, "--tolerance", value, "--reason", "x",
               "--golden-dir", gdir)
    assert r.exit_code == 2 and "positive finite length" in r.output
    assert not (gdir / "tiny.npz").exists()
    assert invoke("golden", "record", tiny, "--golden-dir", gdir).exit_code == 0
    g = golden.load(gdir / "tiny.npz")
    golden.save(golden.Golden(g.shot, g.frames, g.positions, g.config_hash, g.versions,
                              float(value), "x"), gdir)
    r = invoke("golden", "check", tiny, "--golden-dir", gdir)
    assert r.exit_code == 1 and "not a positive finite length" in r.output


def test_golden_inputs_that_are_not_goldens_say_so(tiny, tmp_path):
    """A damaged golden names its file and what it is not (numpy's message spoke of
    unsafe pickles); an empty ``--frames`` is an error, not the default frames; two configs
    of one shot name would overwrite one golden: refused before recording."""
    gdir = tmp_path / "golden"
    gdir.mkdir()
    (gdir / "tiny.npz").write_text("garbage\n")
    r = invoke("golden", "check", tiny, "--golden-dir", gdir)
    assert r.exit_code == 1
    assert f"{gdir / 'tiny.npz'} is not a Muslin golden (not a numpy .npz archive)" in r.output
    r = invoke("golden", "record", tiny, "--frames", ",", "--golden-dir", gdir)
    assert r.exit_code == 2 and "no frame in" in r.output
    other = tmp_path / "other.yaml"
    other.write_text(sheet_shot("tiny", 6))
    r = invoke("golden", "record", tiny, other, "--golden-dir", tmp_path / "g2")
    assert r.exit_code == 2 and "is also the shot of" in r.output
    assert not (tmp_path / "g2").exists()
