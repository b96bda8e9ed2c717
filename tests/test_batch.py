"""``muslin batch``: failures stay isolated, the report says why, and a Dask cluster gives the
same arrays as the local process pool."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.run.batch import collect_configs, run_batch
from pipeline.run.threads import THREAD_ENV

SHOT = """\
shot: {shot}
fps: 24
frames: {{start: 1, end: 4}}
substeps: 1
integrator: {{name: {integrator}}}
garments:
  - name: sheet
    grid: {{size: [{size}, {size}], resolution: [6, 6], origin: [0, 0, 1]}}
    material:
      mass: {mass}
      springs:
        structural: {{stiffness: {stiffness}, damping: 0.001}}
        shear:      {{stiffness: {stiffness}, damping: 0.001}}
        bend:       {{stiffness: 100,  damping: 0.001}}
    pins:
      - corner: [x_min, y_min]
      - corner: [x_max, y_min]
outputs: [npz]
"""


def write_shot(folder: Path, shot: str, integrator="backward_euler", mass=0.1,
               stiffness=1000.0, size=1.0) -> Path:
    path = folder / f"{shot}.yaml"
    path.write_text(SHOT.format(shot=shot, integrator=integrator, mass=mass,
                                stiffness=stiffness, size=size))
    return path


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> Path:
    """good (tiny, implicit), broken (negative mass), diverging (explicit Euler with 1e6 N/m
    springs at 1/24 s)."""
    folder = tmp_path_factory.mktemp("shots")
    write_shot(folder, "good")
    write_shot(folder, "broken", mass=-0.1)
    write_shot(folder, "diverging", integrator="explicit_euler", stiffness=1.0e6)
    return folder


def positions(out: Path, shot: str) -> np.ndarray:
    with np.load(out / shot / f"{shot}.npz") as z:
        return z["positions"]


def test_collect_configs_sorts_folders_and_keeps_files(shots):
    good = str(shots / "good.yaml")
    assert [Path(c).name for c in collect_configs([shots])] == \
        ["broken.yaml", "diverging.yaml", "good.yaml"]
    assert collect_configs([good, shots]).count(good) == 1


def test_batch_isolates_failures_and_reports_why(shots, tmp_path):
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["batch", str(shots), "--jobs", "2", "--out", str(out)])
    assert r.exit_code == 1, r.output
    report = json.loads((out / "batch_report.json").read_text())
    by = {s["shot"]: s for s in report["shots"]}
    assert [s["shot"] for s in report["shots"]] == ["broken", "diverging", "good"]
    assert report["counts"] == {"ok": 1, "diverged": 1, "failed": 0, "invalid": 1}
    assert not report["ok"]

    assert by["good"]["status"] == "ok" and by["good"]["frames"] == 4 \
        and by["good"]["steps"] == 3   # frames 1-4: four frames, three steps
    assert positions(out, "good").shape == (4, 36, 3)

    assert by["broken"]["status"] == "invalid"
    assert "garments.0.material.mass" in by["broken"]["message"]
    assert "greater than 0" in by["broken"]["message"]

    assert by["diverging"]["status"] == "diverged"
    assert "diverged" in by["diverging"]["message"]
    assert not (out / "diverging" / "diverging.npz").exists()   # no partial cache
    assert json.loads(Path(by["diverging"]["report"]).read_text())["status"] == "diverged"

    # the workers ran with one BLAS/OpenMP thread, set before numpy was loaded
    for name in ("good", "diverging"):
        env = by[name]["thread_env"]
        assert env["effective"] and not env["numpy_preloaded"], env
    assert report["threads_pinned"]
    # the summary table names every shot and its status
    for shot, status in (("broken", "invalid"), ("diverging", "diverged"), ("good", "ok")):
        assert any(ln.split()[:2] == [shot, status] for ln in r.output.splitlines()), r.output


def test_all_ok_exits_zero(shots, tmp_path):
    r = CliRunner().invoke(main, ["batch", str(shots / "good.yaml"), "--jobs", "1", "--quiet",
                                  "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "batch_report.json").read_text())["ok"]


def test_batch_prints_each_shots_warnings(tmp_path):
    """A scene's warnings (here a 20 m sheet: a unit mistake?) reach the shell as the shot
    ends, and the batch report, not only the shot's own report.json."""
    write_shot(tmp_path, "huge", size=20.0)
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["batch", str(tmp_path / "huge.yaml"), "--jobs", "1",
                                  "--quiet", "--out", str(out)])
    assert r.exit_code == 0, r.output
    [shot] = json.loads((out / "batch_report.json").read_text())["shots"]
    own = json.loads((out / "huge" / "report.json").read_text())["warnings"]
    assert shot["warnings"] == own and any("20 m across" in w for w in own), own
    assert f"warning: huge: {own[0]}" in r.output


def test_dask_cluster_matches_local_pool(shots, tmp_path):
    distributed = pytest.importorskip("distributed")
    good = str(shots / "good.yaml")
    run_batch([good], tmp_path / "pool", jobs=1)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        r = CliRunner().invoke(main, ["batch", good, str(shots / "broken.yaml"), "--scheduler",
                                      cluster.scheduler_address, "--out",
                                      str(tmp_path / "dask")])
    assert r.exit_code == 1, r.output          # broken.yaml is still reported
    report = json.loads((tmp_path / "dask" / "batch_report.json").read_text())
    assert report["scheduler"].startswith("tcp://127.0.0.1:")
    good_res = next(s for s in report["shots"] if s["shot"] == "good")
    assert good_res["status"] == "ok"
    assert good_res["thread_env"]["effective"], good_res["thread_env"]
    np.testing.assert_array_equal(positions(tmp_path / "dask", "good"),
                                  positions(tmp_path / "pool", "good"))
    assert (tmp_path / "dask/good/good.npz").read_bytes() == \
        (tmp_path / "pool/good/good.npz").read_bytes()


def test_an_unreachable_dask_scheduler_is_an_error_before_any_shot(shots, tmp_path,
                                                                  monkeypatch):
    """Nothing listens at the address: the batch stops before baking with a message naming
    the address and what to give instead, and writes no report or shot folder."""
    pytest.importorskip("distributed")
    from pipeline.run import batch

    monkeypatch.setattr(batch, "SCHEDULER_TIMEOUT", 1)
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["batch", str(shots / "good.yaml"), "--scheduler",
                                  "tcp://127.0.0.1:1", "--out", str(out)])
    assert r.exit_code not in (0, 1), r.output
    assert "cannot connect to the Dask scheduler 'tcp://127.0.0.1:1'" in r.output
    assert "or 'local'" in r.output
    assert not (out / "batch_report.json").exists() and not (out / "good").exists()


def test_dask_local_cluster_sets_thread_env(shots, tmp_path):
    pytest.importorskip("distributed")
    report = run_batch([str(shots / "good.yaml")], tmp_path, jobs=1, scheduler="local")
    (res,) = report["results"]
    assert res.status == "ok"
    # the nanny set the variables before the worker process started (so before numpy loaded)
    assert res.thread_env["before"] == THREAD_ENV
    assert res.thread_env["effective"]


def test_batch_module_imports_neither_numpy_nor_dask():
    """Spawned pool workers import pipeline.run.batch before the initializer pins the threads, so
    it must not load numpy (whose BLAS reads the thread variables once, on load)."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    code = ("import sys; sys.path.insert(0, %r); import pipeline.run.batch, pipeline.cli; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & "
            "{'numpy', 'dask', 'distributed', 'scipy'}))" % str(root))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120).stdout
    assert out.strip() == "[]"
