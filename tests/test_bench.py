"""``muslin bench``: rows, CSV and the reference deviation, on a tiny sheet."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from pipeline.checks import bench


def test_bench_rows_csv_and_reference(tmp_path):
    rows = bench.run_bench(sizes=(5,), integrators=["implicit_euler_newton", "projective",
                                                    "explicit_euler"],
                           linear_solvers=["direct"], frames=6, out_csv=tmp_path / "b.csv",
                           cache_dir=tmp_path, projective_iterations=(1, 1000))
    by = {(r["integrator"], r["options"]): r for r in rows}
    assert set(by) == {("implicit_euler_newton", ""), ("projective", "iterations=1"),
                       ("projective", "iterations=1000"), ("explicit_euler", "")}
    # the reference is implicit_euler_newton at the reference tolerance: the bench's own
    # Newton run (default tolerance 1e-6, tighter) sits within the reference's accuracy
    assert by[("implicit_euler_newton", "")]["rms_deviation_m"] < 1e-4
    # projective converges to the same implicit Euler step as its iterations grow
    assert by[("projective", "iterations=1000")]["rms_deviation_m"] < \
        0.1 * by[("projective", "iterations=1")]["rms_deviation_m"]
    assert all(r["status"] in ("ok", "diverged") for r in rows)
    # the worst deviation over the shot bounds the last frame's, and Newton's own run stays
    # within the reference's accuracy at every frame
    for r in rows:
        if r["status"] == "ok":
            assert r["max_rms_deviation_m"] >= r["rms_deviation_m"]
            assert 0 <= r["worst_frame"] <= 6
    assert by[("implicit_euler_newton", "")]["max_rms_deviation_m"] < 1e-4
    assert (tmp_path / f"trajectory_5_6_{bench.REFERENCE_TOLERANCE:g}.npy").is_file()
    with open(tmp_path / "b.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == len(rows) and set(table[0]) == set(bench.COLUMNS)
    assert "projective" in bench.format_table(rows)
    with open(tmp_path / "b_deviation.csv") as fh:
        per_frame = list(csv.DictReader(fh))
    assert [int(r["frame"]) for r in per_frame] == list(range(7))
    label = "5 projective iterations=1"
    assert max(float(r[label]) for r in per_frame) == \
        pytest.approx(by[("projective", "iterations=1")]["max_rms_deviation_m"])
    assert float(per_frame[0][label]) == 0.0     # same initial state
    # one column per run that finished (a diverged run has no deviation to report)
    assert set(per_frame[0]) - {"frame"} == \
        {bench.run_label(r) for r in rows if r["status"] == "ok"}


def test_reference_is_cached(tmp_path, monkeypatch):
    first = bench.reference_trajectory(5, 3, tmp_path)
    assert first.shape == (4, 25, 3)
    np.testing.assert_array_equal(first[0], bench.reference_sheet(5).initial_state().x)
    monkeypatch.setattr(bench, "_simulate", lambda *a: pytest.fail("recomputed"))
    np.testing.assert_array_equal(bench.reference_positions(5, 3, tmp_path), first[-1])
    assert [p.name for p in tmp_path.iterdir()] == ["trajectory_5_3_1e-05.npy"]


def test_rms_deviations_per_frame():
    ref = np.zeros((3, 4, 3))
    moved = ref.copy()
    moved[1, :, 0] = 0.002          # every vertex 2 mm off in frame 1
    moved[2, 0] = (0.0, 0.003, 0.004)   # one vertex in four 5 mm off in frame 2
    np.testing.assert_allclose(bench.rms_deviations(moved, ref), [0.0, 0.002, 0.0025])


def test_cli_newton_iterations(tmp_path):
    """``muslin bench --newton-iterations``: one Newton run per count; more iterations a step
    track the converged reference closer (1 iteration is a linearized step)."""
    from click.testing import CliRunner

    from pipeline.cli import main

    r = CliRunner().invoke(main, ["bench", "--sizes", "5", "--frames", "6", "--integrators",
                                  "implicit_euler_newton", "--solvers", "direct", "--solver-error",
                                  "--newton-iterations", "1,30", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    with open(tmp_path / "bench.csv") as fh:
        rows = {row["options"]: row for row in csv.DictReader(fh)}
    assert set(rows) == {"max_newton_iterations=1", "max_newton_iterations=30"}
    one, many = (float(rows[f"max_newton_iterations={k}"]["max_rms_deviation_m"])
                 for k in (1, 30))
    assert many < 1e-4 < one
    assert rows["max_newton_iterations=1"]["note"] == ""      # unconverged by design
    assert "bench_deviation.csv" in r.output


@pytest.mark.parametrize("bad", ["x", "0", "3,", ""])
def test_cli_bad_counts(tmp_path, bad):
    from click.testing import CliRunner

    from pipeline.cli import main

    r = CliRunner().invoke(main, ["bench", "--newton-iterations", bad, "--out", str(tmp_path)])
    assert r.exit_code == 2
    assert "--newton-iterations" in r.output and "positive integers" in r.output


@pytest.mark.parametrize("bad", ["1", "33,1"])
def test_cli_sizes_need_a_grid(tmp_path, bad):
    """A 1-vertex grid is refused before any run (it crashed after the warm-up)."""
    from click.testing import CliRunner

    from pipeline.cli import main

    r = CliRunner().invoke(main, ["bench", "--sizes", bad, "--out", str(tmp_path)])
    assert r.exit_code == 2
    assert "--sizes" in r.output and "at least 2 vertices a side" in r.output


@pytest.mark.parametrize("option", [["--integrators", "rk4"], ["--solvers", "direct"],
                                    ["--frames", "3"], ["--no-reference"]])
def test_cli_solver_error_options_are_refused_without_it(tmp_path, option):
    """The work-precision table (the default) runs its own fixed set: ``--integrators rk4``
    there was ignored, and the whole multi-minute table ran; now a usage error, before any
    run, naming the option."""
    from click.testing import CliRunner

    from pipeline.cli import main

    r = CliRunner().invoke(main, ["bench", "--sizes", "3", "--no-blender", *option,
                                  "--out", str(tmp_path)])
    assert r.exit_code == 2 and f"{option[0]} only with --solver-error" in r.output
    assert not list(tmp_path.iterdir())
