"""Interrupts and batch edges a render farm meets: a signal whose exception something
swallowed still stops the bake, a worker whose shot was interrupted starts no other, a
signal while the caches are renamed waits until the shot is written, and batch's usage
errors (an output folder that cannot be made, unknown names) are exit 2 before anything
runs."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest
from click.testing import CliRunner
from models import sheet_shot

from pipeline.api import load_shot
from pipeline.cli import main
from pipeline.config import config_hash
from pipeline.run import interrupt
from pipeline.run.batch import _finished


@pytest.fixture
def handlers():
    saved = {s: signal.getsignal(s) for s in interrupt.SIGNALS}
    interrupt.install()
    yield
    for s, h in saved.items():
        signal.signal(s, h)


def test_a_swallowed_interrupt_is_raised_again_at_the_next_poll(handlers):
    """pxr's module loader catches and prints an exception raised while it imports (a
    signal landing in ``import pxr``): the bake went on to exit 0 with its caches."""
    try:
        os.kill(os.getpid(), signal.SIGTERM)
    except interrupt.Interrupted:
        pass                                   # swallowed, as the import machinery did
    with pytest.raises(interrupt.Interrupted) as info:
        interrupt.poll()
    assert info.value.exit_code == 143
    with pytest.raises(interrupt.Interrupted):  # and a worker's next shot does not start
        with interrupt.interruptible():
            pytest.fail("the next shot started")


def test_a_signal_while_the_caches_are_renamed_waits_for_the_report(tmp_path, handlers,
                                                                   monkeypatch):
    """SIGINT inside the PC2 exporter's close (between the caches' renames): the shot is
    written whole, new caches and new report together (before: new npz beside the last
    bake's pc2 and report), and the interrupt is raised after."""
    from pipeline.exporters.pc2 import Pc2Exporter
    from pipeline.run.runner import run_shot

    cfg_path = tmp_path / "s.yaml"
    cfg_path.write_text(sheet_shot("s", 5, end=3, outputs="npz, pc2, usda"))
    first = load_shot(str(cfg_path), ["garments.0.material.mass=0.2"]).config
    run_shot(first, tmp_path / "out")
    close = Pc2Exporter._finish

    def interrupted_close(self):
        close(self)
        os.kill(os.getpid(), signal.SIGINT)
    monkeypatch.setattr(Pc2Exporter, "_finish", interrupted_close)
    cfg = load_shot(str(cfg_path)).config
    with pytest.raises(interrupt.Interrupted):
        run_shot(cfg, tmp_path / "out")
    report = json.loads((tmp_path / "out" / "s" / "report.json").read_text())
    assert report["config_hash"] == config_hash(cfg) != config_hash(first)
    assert report["status"] == "ok" and len(report["written"]) == 4
    assert _finished(cfg, tmp_path / "out" / "s") is not None


def test_batch_resume_finds_a_finished_shot_from_another_folder(tmp_path, monkeypatch):
    """The report's ``written`` paths are relative to the first run's working folder; a
    --resume started elsewhere re-baked the finished shot."""
    cfg_path = tmp_path / "s.yaml"
    cfg_path.write_text(sheet_shot("s", 5, end=3))
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(main, ["batch", "s.yaml", "--out", "rel", "-j", "1", "--quiet"])
    assert r.exit_code == 0, r.output
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    cfg = load_shot(str(cfg_path)).config
    assert _finished(cfg, tmp_path / "rel" / "s") is not None


def test_batch_output_folder_that_cannot_be_made_is_exit_2(tmp_path):
    cfg_path = tmp_path / "s.yaml"
    cfg_path.write_text(sheet_shot("s", 5, end=3))
    (tmp_path / "afile").write_text("")
    r = CliRunner().invoke(main, ["batch", str(cfg_path), "--out", str(tmp_path / "afile" / "x")])
    assert r.exit_code == 2 and "cannot create the output folder" in r.output
    assert not (tmp_path / "afile").is_dir()


@pytest.mark.parametrize("args", [
    ["study", "accuracy", "--integrators", "nosuch"],
    ["study", "stability", "--integrators", "nosuch", "--quick"],
    ["bench", "--solver-error", "--sizes", "5", "--integrators", "nosuch"],
    ["bench", "--solver-error", "--sizes", "5", "--solvers", "nosuch"]])
def test_unknown_names_in_studies_and_bench_are_usage_errors(args):
    project = ["--project", str(Path(__file__).resolve().parents[1])] if args[0] == "study" \
        else []
    r = CliRunner().invoke(main, args + project)
    assert r.exit_code == 2 and "unknown" in r.output and "nosuch" in r.output
    assert r.exception is None or isinstance(r.exception, SystemExit)


def test_a_finished_bake_removes_a_killed_process_s_temporary_files(tmp_path):
    """A Dask worker killed by its nanny on an interrupt leaves ``.<cache>.<pid>.tmp.*``
    files that no later bake replaced: the resumed bake that finishes the shot removes them
    (a live process's are left alone)."""
    from pipeline.run.runner import run_shot

    cfg_path = tmp_path / "s.yaml"
    cfg_path.write_text(sheet_shot("s", 5, end=3, outputs="npz, pc2"))
    folder = tmp_path / "out" / "s"
    folder.mkdir(parents=True)
    dead = 2**22 + 12345                   # above Linux's default pid_max: no such process
    orphans = [folder / f".s.{dead}.tmp.npz", folder / f".s_rest.{dead}.tmp.obj"]
    live = folder / f".s.{os.getppid()}.tmp.pc2"
    for p in orphans + [live]:
        p.write_text("partial")
    run_shot(load_shot(str(cfg_path)).config, tmp_path / "out")
    assert not any(p.exists() for p in orphans) and live.exists()
