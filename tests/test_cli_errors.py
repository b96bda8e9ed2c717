"""What ``muslin run`` and ``muslin batch`` do with a folder they cannot write, two configs of
one shot, a shot that fails, caches of an earlier bake and a scheduler that is not there:
a clear error (exit 2 before anything is baked, or 1 after the other shots), never a
traceback or a cache that belongs to another bake."""

from __future__ import annotations

import json

from click.testing import CliRunner
from models import sheet_shot

from pipeline.cli import main

STIFF = ("--set", "integrator.name=symplectic_euler",
         "--set", "garments.0.material.springs.structural.stiffness=1e6")


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def shot(tmp_path, name="small", text=None, **kw):
    path = tmp_path / f"{name}.yaml"
    path.write_text(text or sheet_shot(name, 7, **kw))
    return path


def test_caches_of_an_earlier_bake_do_not_stay_beside_the_new_report(tmp_path):
    """A bake writes npz and pc2; the same shot re-baked with npz only leaves no pc2 (or its
    rest OBJ) of the first; re-baked so that it diverges, it leaves no cache at all, only
    the report saying so (a reader of small.pc2 got the first bake's)."""
    cfg, out = shot(tmp_path, outputs="npz, pc2"), tmp_path / "out"
    folder = out / "small"
    assert run("run", cfg, "--out", out, "-q").exit_code == 0
    assert {"small.npz", "small.pc2", "small_rest.obj"} <= {p.name for p in folder.iterdir()}
    r = run("run", cfg, "--out", out, "-q", "--set", "outputs=[npz]")
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in folder.iterdir()) == ["report.json", "small.npz"]
    r = run("run", cfg, "--out", out, "-q", *STIFF)
    assert r.exit_code == 1 and "diverged" in r.output
    assert sorted(p.name for p in folder.iterdir()) == ["report.json"]
    assert json.loads((folder / "report.json").read_text())["status"] == "diverged"


def test_two_configs_of_one_shot_are_refused_before_any_bake(tmp_path):
    a = shot(tmp_path, "a", sheet_shot("small", 7))
    b = shot(tmp_path, "b", sheet_shot("small", 7).replace("mass: 0.1", "mass: 0.2"))
    r = run("run", a, b, "--out", tmp_path / "out")
    assert r.exit_code == 2
    assert f"{b}: shot 'small' is also the shot of {a}" in r.output
    assert not (tmp_path / "out").exists()


def test_an_output_folder_that_cannot_be_made_is_exit_2_naming_it(tmp_path):
    cfg = shot(tmp_path)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "small").write_text("a file where the shot's folder goes")
    r = run("run", cfg, "--out", tmp_path / "out")
    assert r.exit_code == 2
    assert f"cannot create the output folder {tmp_path / 'out' / 'small'}" in r.output
    assert "Traceback" not in r.output


def test_a_shot_that_fails_is_reported_and_the_next_one_still_bakes(tmp_path):
    """Without the monitor the stiff explicit sheet runs into NaN, which the exporters
    refuse (an exception, not a divergence): that shot's error and report, then the next
    shot's bake, exit 1 (the whole command stopped with a traceback at the first)."""
    bad = shot(tmp_path, "bad", sheet_shot("bad", 7, end=30))
    good = shot(tmp_path, "good", sheet_shot("good", 7))
    out = tmp_path / "out"
    r = run("run", bad, good, "--out", out, "-q", *STIFF, "--set", "monitor=null")
    assert r.exit_code == 1, r.output
    assert "error: bad failed: ValueError:" in r.output and "non-finite" in r.output
    assert json.loads((out / "bad" / "report.json").read_text())["status"] == "failed"
    assert not (out / "bad" / "bad.npz").exists()
    assert json.loads((out / "good" / "report.json").read_text())["status"] == "ok"


def test_a_scheduler_that_is_not_there_is_exit_2(tmp_path):
    cfg = shot(tmp_path)
    r = run("batch", cfg, "--out", tmp_path / "out", "--scheduler", "not-an-address")
    assert r.exit_code == 2, r.output
    assert "cannot connect to the Dask scheduler 'not-an-address'" in r.output



def test_an_empty_output_folder_is_a_usage_error(tmp_path):
    """``--out ""`` baked into the current folder without a word."""
    for command in ("run", "batch"):
        r = run(command, shot(tmp_path), "--out", "")
        assert r.exit_code == 2 and "Invalid value for '--out': empty" in r.output, r.output


def test_a_config_named_twice_bakes_once(tmp_path):
    import os

    cfg = shot(tmp_path)
    other = os.path.relpath(cfg)            # another spelling of the same file
    assert other != str(cfg)
    r = run("run", cfg, other, "--out", tmp_path / "out")
    assert r.exit_code == 0, r.output
    assert r.output.count("small: 6 frames") == 1, r.output
