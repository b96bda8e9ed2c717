"""The line ``muslin run`` prints for each shot: frames as users count them, the frames this
run simulated, and the solver's steps (substeps included)."""

from __future__ import annotations

import re

from click.testing import CliRunner
from models import sheet_shot

from pipeline.cli import _summary, main


def test_the_summary_counts_frames_and_solver_steps(tmp_path):
    shot = tmp_path / "sheet.yaml"
    shot.write_text(sheet_shot("sheet", 4, end=5, integrator="backward_euler"))
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["run", str(shot), "--set", "substeps=3", "--out", str(out)])
    assert r.exit_code == 0, r.output
    # frames 1-5: five baked, four simulated (frame 1 is the start), 4 x 3 solver steps
    assert re.search(r"^sheet: 5 frames \(4 simulated, 12 solver steps\) in ", r.output, re.M), \
        r.output


def test_after_a_resume_the_summary_says_which_counts_are_this_runs():
    """A resumed run simulated only the frames after its checkpoint; the solver's counters
    were restored from it and cover the whole bake: the line tells them apart."""
    class Shot:
        name = "sheet"

    rep = {"frames_baked": 7, "frames_stepped": 3, "resumed_from": 4,
           "work": {"n_steps": 18}, "timings": {"total": 1.0}, "frames_per_second": 3.0,
           "max_strain": 0.1}
    line = _summary(Shot(), rep, "out/sheet")
    assert line.startswith("sheet: 7 frames (3 simulated by this run, resumed after frame 4; "
                           "18 solver steps in the bake) in 1.00 s"), line
