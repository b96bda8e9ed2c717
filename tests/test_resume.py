"""Bakes survive interrupts: ``muslin run`` and ``muslin batch`` in real processes, stopped by
SIGTERM or SIGINT half way through a shot, exit 143 or 130 with a checkpoint and no cache
under a final name, and ``--resume`` then gives exactly the arrays (NPZ), PC2 bytes, per-frame
report data and work counters of an uninterrupted bake of the same config.

Each shot is interrupted right after its first periodic checkpoint (``--checkpoint-every
3``), so the signal lands while it is still baking and the resumed run replays frames from
more than one frame file.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from models import sheet_shot

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}

PLASTIC = """\
shot: plastic
fps: 24
frames: {start: 1, end: 90}
integrator: {name: backward_euler}
garments:
  - name: sheet
    grid: {size: [1.0, 1.0], resolution: [13, 13], origin: [0.0, 0.0, 1.0]}
    material:
      preset: wool
      model: continuum
      continuum:
        damping: 0.002
        plasticity: {yield_angle: 0.05, rate: 5.0}
    pins:
      - corner: [x_min, y_max]
      - corner: [x_max, y_max]
outputs: [npz, pc2]
"""

CONTACT = """\
shot: contact
fps: 24
frames: {start: 1, end: 60}
substeps: 2
integrator: {name: backward_euler, linear_solver: cg}
garments:
  - name: sheet
    grid: {size: [1.0, 1.0], resolution: [13, 13], origin: [-0.5, -0.5, 0.6]}
    material:
      density: 0.15
      springs:
        structural: {stiffness: 1500, damping: 0.01}
        shear:      {stiffness: 400,  damping: 0.01}
        bend:       {stiffness: 2,    damping: 0.005}
colliders:
  - {name: ball, type: sphere, center: [0, 0, 0.3], radius: 0.25, thickness: 0.008,
     friction: 0.3}
outputs: [npz, pc2]
"""


# the example character: a deforming body, attachments and self-collision
CHARACTER = (ROOT / "configs" / "character_turn.yaml").read_text().replace(
    "path: assets/", f"path: {ROOT / 'configs' / 'assets'}/").replace(
    "outputs: [npz, usd]", "outputs: [npz, pc2]")


def muslin(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *map(str, args)], cwd=ROOT,
                          env=ENV, capture_output=True, text=True, timeout=timeout)


def interrupt_after_first_checkpoint(args, shot_dirs, sig=signal.SIGTERM, also=()):
    """Start ``muslin *args``; once one of ``shot_dirs`` has a checkpoint and the files
    ``also`` exist, send ``sig``; return the exit code and stderr."""
    p = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *map(str, args)], cwd=ROOT,
                         env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and p.poll() is None and \
            not (any((d / "checkpoint" / "state.npz").exists() for d in shot_dirs)
                 and all(Path(f).exists() for f in also)):
        time.sleep(0.01)
    assert p.poll() is None, "the shot ended before the interrupt: " + p.stderr.read()
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    return p.returncode, err


def saved_state(shot_dir: Path) -> dict:
    with np.load(shot_dir / "checkpoint" / "state.npz") as z:
        return {k: z[k] for k in z.files}


def assert_same_bake(ref: Path, new: Path, shot: str):
    """NPZ arrays, PC2 bytes, per-frame report data (but the wall times) and work counters."""
    with np.load(ref / shot / f"{shot}.npz") as a, np.load(new / shot / f"{shot}.npz") as b:
        assert a.files == b.files
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert (ref / shot / f"{shot}.pc2").read_bytes() == (new / shot / f"{shot}.pc2").read_bytes()
    ra = json.loads((ref / shot / "report.json").read_text())
    rb = json.loads((new / shot / "report.json").read_text())

    def frames(r):
        return [{k: v for k, v in f.items() if k != "wall_time"} for f in r["per_frame"]]

    assert frames(ra) == frames(rb) and ra["work"] == rb["work"]
    assert rb["status"] == "ok" and rb["resumed_from"] is not None
    assert not (new / shot / "checkpoint").exists()      # a finished shot removes it


@pytest.mark.parametrize("name, text", [
    ("backward_euler", sheet_shot("sheet", 15, 120, "backward_euler", "npz, pc2")),
    ("bdf2", sheet_shot("sheet", 15, 120, "bdf2", "npz, pc2")),
    ("plastic", PLASTIC),
    # substeps: auto: the controller's next substeps, floor, rejections and warnings carry
    # over (a fresh controller took other substeps after the resume, 1.5 mm off)
    ("auto", sheet_shot("sheet", 9, 30, "backward_euler", "npz, pc2").replace(
        "integrator:", "substeps: auto\nintegrator:")),
    ("contact", CONTACT),
    ("character", CHARACTER),
])
def test_sigterm_then_resume_gives_the_uninterrupted_bake(tmp_path, name, text):
    cfg = tmp_path / f"{name}.yaml"
    cfg.write_text(text)
    shot = text.split("shot: ")[1].split("\n")[0]
    ref, out = tmp_path / "ref", tmp_path / "out"
    r = muslin("run", cfg, "--out", ref, "-q")
    assert r.returncode == 0, r.stderr

    # the contact shots are stopped once contact has begun (the character's body meets the
    # cloth after frame 12), so the counters they carry are not 0
    every = {"contact": 12, "character": 24}.get(name, 3)
    code, err = interrupt_after_first_checkpoint(
        ["run", cfg, "--out", out, "-q", "--checkpoint-every", every], [out / shot])
    assert code == 143, err
    assert sorted(f.name for f in (out / shot).iterdir()) == ["checkpoint"]
    state = saved_state(out / shot)
    end = int(text.split("end: ")[1].split("}")[0])
    assert every <= int(state["frame"]) < end
    if name == "bdf2":   # the history flag is saved (0: the runner rebuilds frame-end states)
        assert "integrator/history" in state and "integrator/prev_x" in state
    if name == "plastic":   # the creases had begun to set: rest angles moved off the flat 0
        creep = [v for k, v in state.items() if k.endswith("/rest_angle")]
        assert creep and np.abs(creep[0]).max() > 0
    if name == "contact":
        assert state["integrator/warm_start"].size > 0
    if name == "auto":
        assert int(state["controller/n"]) > 0 and "controller/warning_texts" in state
    if name in ("contact", "character"):   # the contact counters are carried too, not 0
        assert sum(int(v) for k, v in state.items() if k.endswith("/n_projected")) > 0
    if name == "character":   # (its self-contact never needs an impulse in this shot; the
        # counters' round trip is test_force_contract's)
        assert any(k.endswith("/n_impulses") for k in state)

    r = muslin("run", cfg, "--out", out, "--resume")
    assert r.returncode == 0, r.stderr
    assert f"{shot}: resuming after frame {int(state['frame'])}" in r.stderr
    assert_same_bake(ref, out, shot)
    # the summary: the frames this run simulated (those after the checkpoint), and the
    # solver steps of the whole bake (the counters came back from the checkpoint), which are
    # the uninterrupted bake's
    start = int(text.split("start: ")[1].split(",")[0])
    steps = json.loads((ref / shot / "report.json").read_text())["work"]["n_steps"]
    assert (f"{shot}: {end - start + 1} frames ({end - int(state['frame'])} simulated by this "
            f"run, resumed after frame {int(state['frame'])}; {steps:,} solver steps in the "
            f"bake) in ") in r.stdout, r.stdout
    # the report's work holds the contact counters (equal to the uninterrupted bake's above)
    work = json.loads((out / shot / "report.json").read_text())["work"]
    if name in ("contact", "character"):
        assert work["n_projected"] > 0
    if name == "character":
        assert {"n_impulses", "n_zone_rounds", "n_frozen"} <= set(work)


def test_sigint_exits_130_with_a_checkpoint(tmp_path):
    cfg = tmp_path / "sheet.yaml"
    cfg.write_text(sheet_shot("sheet", 15, 120, "backward_euler", "npz, pc2"))
    code, err = interrupt_after_first_checkpoint(
        ["run", cfg, "--out", tmp_path, "-q", "--checkpoint-every", 3], [tmp_path / "sheet"],
        signal.SIGINT)
    assert code == 130, err
    assert "SIGINT" in err and "--resume" in err
    assert sorted(f.name for f in (tmp_path / "sheet").iterdir()) == ["checkpoint"]


def test_an_interrupt_before_any_checkpoint_does_not_send_the_user_to_resume(tmp_path,
                                                                            monkeypatch):
    """Stopped while the scenes are built (before any shot's folder or checkpoint exists),
    ``muslin run`` says there is no checkpoint (it said "continue with --resume"); stopped
    once a shot has one, it points at --resume. (An interrupt inside the first frame saves
    the start frame, so a checkpoint exists from the bake's start.)"""
    from click.testing import CliRunner

    from pipeline import cli
    from pipeline.run import interrupt

    cfg = tmp_path / "sheet.yaml"
    cfg.write_text(sheet_shot("sheet", 5, 4))

    def stop(*args, folders, saved):
        if saved:
            folders.append(tmp_path / "sheet")
            (tmp_path / "sheet" / "checkpoint").mkdir(parents=True)
            (tmp_path / "sheet" / "checkpoint" / "state.npz").write_bytes(b"")
        raise interrupt.Interrupted(signal.SIGINT)

    for saved, says in [(False, "no checkpoint to resume from"),
                        (True, f"checkpoints under {tmp_path}; continue with --resume")]:
        monkeypatch.setattr(cli, "_run", lambda *a, s=saved: stop(*a[:-1], folders=a[-1],
                                                                   saved=s))
        r = CliRunner().invoke(cli.main, ["run", str(cfg), "--out", str(tmp_path)])
        assert r.exit_code == 130 and says in r.output, r.output


def test_checkpoint_of_an_edited_config_is_refused(tmp_path):
    cfg = tmp_path / "sheet.yaml"
    cfg.write_text(sheet_shot("sheet", 15, 120, "backward_euler", "npz, pc2"))
    code, _ = interrupt_after_first_checkpoint(
        ["run", cfg, "--out", tmp_path, "-q", "--checkpoint-every", 3], [tmp_path / "sheet"])
    assert code == 143
    cfg.write_text(cfg.read_text().replace("mass: 0.1", "mass: 0.2"))
    saved_hash = str(saved_state(tmp_path / "sheet")["config_hash"])
    r = muslin("run", cfg, "--out", tmp_path, "--resume")
    assert r.returncode == 2
    state = tmp_path / "sheet" / "checkpoint" / "state.npz"
    assert str(state) in r.stderr and saved_hash in r.stderr
    other = r.stderr.split("has hash ")[1][:64]
    assert len(other) == 64 and other != saved_hash
    assert state.exists() and not (tmp_path / "sheet" / "sheet.npz").exists()


def test_a_checkpoint_of_another_format_or_other_solver_parts_is_refused(tmp_path):
    """A checkpoint from before the contact counters were saved (format 1), or one whose
    saved parts are not the scene's, is exit 2 naming the file, not a traceback mid-bake;
    batch reports it as invalid."""
    from pipeline.run.batch import run_batch

    cfg = tmp_path / "sheet.yaml"
    cfg.write_text(sheet_shot("sheet", 15, 120, "backward_euler", "npz, pc2"))
    code, _ = interrupt_after_first_checkpoint(
        ["run", cfg, "--out", tmp_path, "-q", "--checkpoint-every", 3], [tmp_path / "sheet"])
    assert code == 143
    path = tmp_path / "sheet" / "checkpoint" / "state.npz"
    good = saved_state(tmp_path / "sheet")
    n = int(good["n_terms"])           # the sheet's springs and gravity: no saved keys
    for edit, says in [({"format": np.int64(1)}, "checkpoint format 1, this muslin reads"),
                       ({"n_terms": np.int64(n + 1), f"term{n}/n_projected": np.int64(4)},
                        f"{n + 1} saved solver parts, this scene has {n}"),
                       ({"term0/n_projected": np.int64(4)}, "term0: SpringSet: state keys"
                        " ['n_projected'], expected []"),
                       ({"controller/n": np.int64(40)}, "written for substeps: auto, this "
                        "shot has fixed substeps")]:
        np.savez(path, **{**good, **edit})
        r = muslin("run", cfg, "--out", tmp_path, "--resume")
        assert r.returncode == 2 and str(path) in r.stderr and says in r.stderr, r.stderr
        (res,) = run_batch([str(cfg)], tmp_path, jobs=1, resume=True)["shots"]
        assert res["status"] == "invalid" and says in res["message"], res
    # a truncated state file, or frame file, is refused the same way before any bake (they
    # were a zipfile traceback, the frame file's only once the shot had started)
    np.savez(path, **good)
    chunk = path.parent / str(good["chunks"][0])
    for damaged, says in [(path, "unreadable checkpoint (BadZipFile"),
                          (chunk, "unreadable checkpoint frame file (BadZipFile")]:
        intact = damaged.read_bytes()
        damaged.write_bytes(intact[:200])
        r = muslin("run", cfg, "--out", tmp_path, "--resume")
        assert r.returncode == 2 and f"{damaged}: {says}" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr
        damaged.write_bytes(intact)
    assert not (tmp_path / "sheet" / "sheet.npz").exists()


def test_a_substeps_auto_shot_refuses_a_checkpoint_without_its_controller(tmp_path):
    """A format-2 checkpoint (no controller state) resumes a fixed-substeps shot only."""
    from pipeline.run.checkpoint import Checkpoint, CheckpointError, check_parts
    from solvers.integrators.adaptive import SubstepController

    x = np.zeros((4, 3))
    old = Checkpoint(3, 0.125, x, x, {}, (), {}, tmp_path, "hash", ())
    check_parts(old, ())
    with pytest.raises(CheckpointError, match="no substep controller state"):
        check_parts(old, (), auto=True)
    wrong = Checkpoint(3, 0.125, x, x, {}, (), {"n": 4}, tmp_path, "hash", ())
    with pytest.raises(CheckpointError, match="controller state keys"):
        check_parts(wrong, (), auto=True)
    keys = dict.fromkeys(SubstepController.STATE_KEYS, 0)
    check_parts(Checkpoint(3, 0.125, x, x, {}, (), keys, tmp_path, "hash", ()), (), auto=True)


def test_resume_without_checkpoint_starts_from_the_first_frame(tmp_path):
    cfg = tmp_path / "sheet.yaml"
    cfg.write_text(sheet_shot("sheet", 15, 4, "backward_euler", "npz, pc2"))
    r = muslin("run", cfg, "--out", tmp_path, "--resume")
    assert r.returncode == 0, r.stderr
    assert "sheet: no checkpoint, starting from frame 1" in r.stderr
    rep = json.loads((tmp_path / "sheet" / "report.json").read_text())
    assert rep["resumed_from"] is None and len(rep["per_frame"]) == 4


def test_batch_sigterm_then_resume_skips_finished_and_resumes_partial(tmp_path):
    shots = tmp_path / "shots"
    shots.mkdir()
    (shots / "a_done.yaml").write_text(sheet_shot("done", 15, 4, "backward_euler", "npz, pc2"))
    (shots / "b_long.yaml").write_text(sheet_shot("long", 15, 150, "bdf2", "npz, pc2"))
    ref, out = tmp_path / "ref", tmp_path / "out"
    r = muslin("batch", shots, "--out", ref, "-q", "-j", 2)
    assert r.returncode == 0, r.stderr

    # the short shot finishes, the long one is interrupted
    code, err = interrupt_after_first_checkpoint(
        ["batch", shots, "--out", out, "-q", "-j", 2, "--checkpoint-every", 3], [out / "long"],
        also=[out / "done" / "report.json"])
    assert code == 143, err
    assert sorted(f.name for f in (out / "long").iterdir()) == ["checkpoint"]
    assert not (out / "batch_report.json").exists()
    done_report = out / "done" / "report.json"
    assert json.loads(done_report.read_text())["status"] == "ok"
    before = done_report.stat().st_mtime_ns

    r = muslin("batch", shots, "--out", out, "-j", 2, "--resume")
    assert r.returncode == 0, r.stderr
    report = json.loads((out / "batch_report.json").read_text())
    by_shot = {s["shot"]: s for s in report["shots"]}
    assert by_shot["done"]["status"] == "ok" and by_shot["done"]["message"] == "finished already"
    # frames as users count them, as for a shot baked by this batch (it said 3, the steps)
    assert by_shot["done"]["frames"] == 4 and by_shot["long"]["frames"] == 150
    assert done_report.stat().st_mtime_ns == before                 # not baked again
    assert by_shot["long"]["status"] == "ok"
    assert_same_bake(ref, out, "long")
