"""``muslin review A B``: two bakes in one recording, read back with rerun's RrdReader."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.checks.review import SHIFT, load_bake
from pipeline.cli import main


def invoke(*args):
    return CliRunner().invoke(main, list(map(str, args)), catch_exceptions=False)


def temporal(path, entity: str, component: str) -> dict[int, np.ndarray]:
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(path).store().stream().to_chunks():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        for f, cell in zip(batch.column("frame").to_pylist(), batch.column(component)):
            if cell.is_valid:
                out[f] = np.array(cell.as_py())
    return out


@pytest.fixture(scope="module")
def bakes(tmp_path_factory):
    """Two bakes of the 5 x 5 tiny sheet, the second 20 % heavier: (out folder, A's npz
    arrays, B's npz arrays)."""
    from models import sheet_shot

    from pipeline.api import run_shot

    root = tmp_path_factory.mktemp("bakes")
    cfg = root / "tiny.yaml"
    cfg.write_text(sheet_shot("tiny", 5, end=8, outputs="npz, rerun"))
    for name, mass in (("a", 0.1), ("b", 0.12)):
        rep = run_shot(cfg, root / name, overrides=[f"garments.0.material.mass={mass}"])
        assert rep["status"] == "ok"
    z = [dict(np.load(root / n / "tiny" / "tiny.npz")) for n in "ab"]
    return root, z[0], z[1]


def test_review_of_two_bakes_holds_both_and_their_difference(bakes, tmp_path):
    root, za, zb = bakes
    out = tmp_path / "review.rrd"
    # A as a shot folder (NPZ + report), B as its recording: both kinds of input
    r = invoke("review", root / "a" / "tiny", root / "b" / "tiny" / "tiny.rrd", "--out", out)
    assert r.exit_code == 0, r.output
    assert "largest difference" in r.output and out.is_file()
    from rerun.chunk import RrdReader

    (entry,) = RrdReader(out).recordings()
    entities = {c.entity_path for c in RrdReader(out).store().stream().to_chunks()}
    assert {"/world/a/sheet", "/world/b/sheet", "/world/difference/sheet",
            "/world/difference/worst", "/stats/difference/max",
            "/stats/kinetic_energy/a", "/stats/kinetic_energy/b"} <= entities

    frames = list(za["frames"])
    pa = temporal(out, "/world/a/sheet", "Mesh3D:vertex_positions")
    pb = temporal(out, "/world/b/sheet", "Mesh3D:vertex_positions")
    pd = temporal(out, "/world/difference/sheet", "Mesh3D:vertex_positions")
    assert sorted(pa) == sorted(pb) == sorted(pd) == frames
    width = np.ptp(za["positions"][..., 0])
    shift = np.array([SHIFT * width, 0.0, 0.0])
    for k, f in enumerate(frames):
        np.testing.assert_allclose(pa[f], za["positions"][k], atol=1e-6)
        np.testing.assert_allclose(pb[f], zb["positions"][k] + shift, atol=1e-6)
        np.testing.assert_allclose(pd[f], zb["positions"][k] + 2 * shift, atol=1e-6)
    # the plotted difference is the largest vertex distance between the two caches
    # (B went through the recording's float32)
    dmax = temporal(out, "/stats/difference/max", "Scalars:scalars")
    expected = np.linalg.norm(zb["positions"] - za["positions"], axis=2).max(axis=1)
    np.testing.assert_allclose([float(dmax[f][0]) for f in frames], expected, atol=1e-6)
    assert expected[0] == 0 and expected[-1] > 1e-3   # same start, then the heavier sags more
    # each bake's own series, side by side
    ka = temporal(out, "/stats/kinetic_energy/a", "Scalars:scalars")
    assert float(ka[frames[-1]][0]) == pytest.approx(
        load_bake(root / "a" / "tiny").series["kinetic_energy"][frames[-1]])


def test_review_of_a_bake_with_itself_is_zero(bakes, tmp_path):
    root, _, _ = bakes
    rrd = root / "a" / "tiny" / "tiny.rrd"
    out = tmp_path / "same.rrd"
    assert invoke("review", rrd, rrd, "--out", out).exit_code == 0
    dmax = temporal(out, "/stats/difference/max", "Scalars:scalars")
    assert dmax and all(float(v[0]) == 0.0 for v in dmax.values())


def test_review_of_different_garments_is_side_by_side_only(bakes, tmp_path):
    from models import sheet_shot

    from pipeline.api import run_shot

    root, _, _ = bakes
    cfg = tmp_path / "other.yaml"
    cfg.write_text(sheet_shot("other", 4, end=8))
    run_shot(cfg, tmp_path)
    out = tmp_path / "mixed.rrd"
    r = invoke("review", root / "a" / "tiny", tmp_path / "other", "--out", out)
    assert r.exit_code == 0 and "side by side only (a garment's mesh differs)" in r.output
    from rerun.chunk import RrdReader

    entities = {c.entity_path for c in RrdReader(out).store().stream().to_chunks()}
    assert {"/world/a/sheet", "/world/b/sheet"} <= entities
    assert not any(e.startswith("/world/difference") for e in entities)


def test_review_refuses_what_it_cannot_read(tmp_path):
    (tmp_path / "empty").mkdir()
    r = CliRunner().invoke(main, ["review", str(tmp_path / "empty"), str(tmp_path / "empty")])
    assert r.exit_code == 2 and "no <shot>.npz or <shot>.rrd" in r.output
    assert not list(tmp_path.glob("*.rrd"))
