"""The line ``muslin run`` prints for each shot: frames as users count them, the frames this
run simulated, and the solver's steps (substeps included)."""

from __future__ import annotations

import re

from click.testing import CliRunner
from models import sheet_shot

from pipeline.cli import main


def test_the_summary_counts_frames_and_solver_steps(tmp_path):
    shot = tmp_path / "sheet.yaml"
    shot.write_text(sheet_shot("sheet", 4, end=5, integrator="backward_euler"))
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["run", str(shot), "--set", "substeps=3", "--out", str(out)])
    assert r.exit_code == 0, r.output
    # frames 1-5: five baked, four simulated (frame 1 is the start), 4 x 3 solver steps
    assert re.search(r"^sheet: 5 frames \(4 simulated, 12 solver steps\) in ", r.output, re.M), \
        r.output
