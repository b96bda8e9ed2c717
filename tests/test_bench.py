"""``muslin bench``: rows, CSV and the reference deviation, on a tiny sheet."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from pipeline import bench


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
    assert (tmp_path / f"reference_5_6_{bench.REFERENCE_TOLERANCE:g}.npy").is_file()
    with open(tmp_path / "b.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == len(rows) and set(table[0]) == set(bench.COLUMNS)
    assert "projective" in bench.format_table(rows)


def test_reference_is_cached(tmp_path, monkeypatch):
    first = bench.reference_positions(5, 3, tmp_path)
    monkeypatch.setattr(bench, "_simulate", lambda *a: pytest.fail("recomputed"))
    np.testing.assert_array_equal(bench.reference_positions(5, 3, tmp_path), first)
