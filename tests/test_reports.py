"""report.json says what ran: the linear solver that was used (and why, where it fell back), the
thread counts, the optional libraries' versions and how the compiled kernels were obtained."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import solvers.linear as linear
from pipeline.config import load_config
from pipeline.run.runner import OPTIONAL, run_shot

ROOT = Path(__file__).resolve().parents[1]


def _report(res) -> dict:
    return json.loads(Path(res.report).read_text())


def test_report_names_the_solver_threads_versions_and_kernels(tiny_shot, tmp_path):
    res = run_shot(load_config(tiny_shot), tmp_path / "out", str(tiny_shot))
    rep = _report(res)
    assert rep["linear_solver"]["requested"] == "auto"
    assert rep["linear_solver"]["used"] == linear.resolve_linear_solver("auto")
    assert rep["linear_solver"]["used"] in ("pardiso", "direct")
    assert set(OPTIONAL) <= set(rep["versions"])
    for dist in ("numba", "pypardiso"):      # the default install has them
        assert rep["versions"][dist], dist
    # in-process the caller chose the threads (the CLI's values: test_cli_threads_reach_...)
    assert {"environment", "pools"} <= set(rep["threads"])
    assert all(isinstance(p["threads"], int) for p in rep["threads"]["pools"])
    kern = rep["kernels"]
    assert set(kern) == {"numba", "off", "loaded", "compiled"}
    if kern["off"] is None:
        # the spring kernels ran: each was either loaded from the disk cache or compiled
        assert {"spring_forces", "spring_jacobians"} <= set(kern["loaded"] + kern["compiled"])


def test_a_fallback_to_superlu_is_reported_and_warned(tiny_shot, tmp_path, monkeypatch):
    monkeypatch.setattr(linear, "pardiso_unavailable", lambda: "OSError: libmkl_rt.so missing")
    res = run_shot(load_config(tiny_shot), tmp_path / "out", str(tiny_shot))
    rep = _report(res)
    assert rep["linear_solver"] == {"requested": "auto", "used": "direct",
                                    "fallback_reason": "OSError: libmkl_rt.so missing"}
    assert any("PARDISO could not be loaded (OSError: libmkl_rt.so missing)" in w
               for w in res.warnings)
    assert rep["warnings"] == res.warnings


def test_an_explicit_solver_is_no_fallback(tiny_shot, tmp_path, monkeypatch):
    monkeypatch.setattr(linear, "pardiso_unavailable", lambda: "OSError: libmkl_rt.so missing")
    res = run_shot(load_config(tiny_shot, ["integrator.linear_solver=direct"]), tmp_path / "o",
                   str(tiny_shot))
    assert _report(res)["linear_solver"] == {"requested": "direct", "used": "direct"}
    assert not res.warnings


def test_an_explicit_integrator_without_linear_solves_reports_none(tiny_shot, tmp_path):
    res = run_shot(load_config(tiny_shot, ["integrator={name: symplectic_euler}", "substeps=200"]),
                   tmp_path / "o", str(tiny_shot))
    assert _report(res)["linear_solver"] == {"requested": None, "used": None}


@pytest.mark.parametrize("threads", [1, 2])
def test_cli_threads_reach_the_report(tiny_shot, tmp_path, threads):
    env = {k: v for k, v in os.environ.items()
           if k not in ("MKL_NUM_THREADS", "OMP_NUM_THREADS", "NUMBA_NUM_THREADS",
                        "MUSLIN_THREADS")}
    env["PYTHONPATH"] = str(ROOT)
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "--threads", str(threads), "run",
                        str(tiny_shot), "--out", str(tmp_path / "out"), "-q"], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "out" / "tiny" / "report.json").read_text())
    assert rep["threads"]["threads"] == threads and rep["threads"]["source"] == "--threads"
    assert rep["threads"]["environment"]["MKL_NUM_THREADS"] == str(threads)
    mkl = [p for p in rep["threads"]["pools"] if p["library"] == "mkl"]
    if rep["linear_solver"]["used"] == "pardiso":
        assert mkl and all(p["threads"] == threads for p in mkl), rep["threads"]["pools"]
    blas = [p for p in rep["threads"]["pools"] if p["library"] == "openblas"]
    assert all(p["threads"] == 1 for p in blas)


def test_thread_pools_are_listed_in_an_order_that_does_not_depend_on_loading():
    """report.json's ``threads.pools`` came in the order the libraries were loaded, which
    changed between identical runs (two runs of one config differed there); now sorted,
    each with its library file and version, so two OpenBLAS copies can be told apart."""
    from pipeline.run.threads import describe

    pools = describe()["pools"]
    keys = [tuple(str(p[k]) for k in ("library", "api", "file", "version")) for p in pools]
    assert keys == sorted(keys)
    assert all({"file", "version"} <= set(p) for p in pools)
