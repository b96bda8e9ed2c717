"""Exporter round trips against the NPZ of the same synthetic shot, determinism and atomicity.

The shot: a 5x4 grid garment with UVs and two pins, plus a 4-vertex garment without UVs and
with one pin, moving analytically over 6 frames starting at frame 10 (a non-zero start catches
frame/index mix-ups). Each backend is read back with its own format's reader (pxr, raw numpy
for PC2, rerun's RrdReader) and compared with the NPZ, which is itself compared with the inputs.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from pipeline.exporters import (
    EXPORTERS,
    KINDS,
    Exporter,
    FrameData,
    GarmentTopology,
    ShotInfo,
    make_exporter,
)
from pipeline.exporters.base import NullExporter, vertex_normals

FRAME_START, N_FRAMES, FPS = 10, 6, 30.0
FILE_KINDS = ["npz", "usd", "usda", "pc2", "rerun", "preview"]


def grid_garment(name: str, nx: int, ny: int) -> GarmentTopology:
    """A flat nx-by-ny vertex grid in the z=1 plane, 0.1 m spacing, two triangles per cell."""
    x, y = np.meshgrid(np.arange(nx) * 0.1, np.arange(ny) * 0.1, indexing="xy")
    rest = np.stack([x.ravel(), y.ravel(), np.ones(x.size)], axis=1)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int32)
    uvs = np.stack([x.ravel() / x.max(), y.ravel() / y.max()], axis=1)
    return GarmentTopology(name, faces, rest, uvs, np.array([nx * (ny - 1), nx * ny - 1]))


@pytest.fixture(scope="module")
def shot() -> tuple[ShotInfo, list[FrameData]]:
    big = grid_garment("shirt front", 5, 4)  # a space: must be sanitized for USD and Rerun
    tag = GarmentTopology(
        "tag-1",
        np.array([[0, 1, 2], [0, 2, 3]], np.int32),
        np.array([[0.0, 0.0, 0.5], [0.05, 0.0, 0.5], [0.05, 0.05, 0.55], [0.0, 0.05, 0.55]]),
        None,
        np.array([1]),
    )
    info = ShotInfo("test_shot", FPS, FRAME_START, FRAME_START + N_FRAMES - 1, (big, tag))
    frames = []
    for k in range(N_FRAMES):
        f = FRAME_START + k
        t = k / FPS
        pos = []
        for g in info.garments:
            r = g.rest_positions
            # Every vertex moves differently (x-dependent sag, drift in x): a wrong vertex order
            # or frame offset changes the values.
            p = r + np.stack(
                [np.full(len(r), 0.01 * k), 0.02 * np.sin(t) * r[:, 0], -0.5 * t**2 * r[:, 0] ** 2],
                axis=1,
            )
            pos.append(p)
        frames.append(
            FrameData(
                frame=f,
                positions=tuple(pos),
                kinetic_energy=0.5 * k,
                potential_energy=-1.0 * k,
                max_strain=0.001 * k**2,
                solver_iterations=10 + k,
                wind=None if k == 2 else np.array([1.0, 0.5 * k, 0.0]),
            )
        )
    return info, frames


def export(kind: str, out_dir: Path, info: ShotInfo, frames: list[FrameData], **kw) -> list[Path]:
    ex = make_exporter(kind, out_dir, **kw)
    ex.begin(info)
    for fd in frames:
        ex.write_frame(fd)
    return ex.close()


@pytest.fixture(scope="module")
def npz(shot, tmp_path_factory) -> dict[str, np.ndarray]:
    info, frames = shot
    (path,) = export("npz", tmp_path_factory.mktemp("npz"), info, frames)
    with np.load(path, allow_pickle=False) as z:
        return dict(z)


def garment_slices(npz) -> list[slice]:
    o = npz["garment_offsets"]
    return [slice(int(a), int(b)) for a, b in zip(o[:-1], o[1:])]


# ---- registry ----------------------------------------------------------------------------


def test_registry_covers_every_kind():
    assert set(KINDS) == {"npz", "usd", "usda", "pc2", "rerun", "preview", "null"}
    assert set(EXPORTERS) == set(KINDS)
    for kind in KINDS:
        assert isinstance(make_exporter(kind, Path("unused")), Exporter), kind
    with pytest.raises(KeyError, match="unknown exporter"):
        make_exporter("abc", Path("unused"))


def test_every_file_an_exporter_writes_is_one_a_new_bake_replaces(shot, monkeypatch):
    """``cache_names`` lists what a bake of the shot removes when it does not write it again
    (the runner's stale caches): every backend's final names, the USD of either kind and the
    preview's movie with and without ffmpeg, must be in it."""
    from pipeline.exporters import cache_names
    from pipeline.exporters import preview as pv

    info = shot[0]
    names = set()
    for ffmpeg in (True, False):
        monkeypatch.setattr(pv, "ffmpeg_available", lambda f=ffmpeg: f)
        for kind in FILE_KINDS:
            names |= {p.name for p in make_exporter(kind, Path("unused"))._outputs(info)}
    assert {"test_shot_preview.mp4", "test_shot_preview.gif", "test_shot.usda",
            "test_shot.usdc"} <= names
    assert names <= set(cache_names(info.shot)), names - set(cache_names(info.shot))


def test_null_exporter_writes_nothing(shot, tmp_path):
    info, frames = shot
    ex = make_exporter("null", tmp_path / "out")
    assert isinstance(ex, NullExporter)
    assert export("null", tmp_path / "out", info, frames) == []
    assert not (tmp_path / "out").exists()


# ---- geometry helper -----------------------------------------------------------------------


def test_vertex_normals_area_weighted():
    # A "roof": a triangle in z=0 (normal +z, legs 2 and 2: area 2) and one in x=0 (normal +x,
    # legs 2 and 1: area 1) sharing the edge (0,0,0)-(0,2,0). The shared vertices get
    # (1*x + 2*z)/sqrt(5) (an unweighted average would give (x + z)/sqrt(2)), the other
    # vertices their own triangle's normal.
    p = np.array([[0, 0, 0], [0, 2, 0], [2, 0, 0], [0, 0, 1.0]])
    faces = np.array([[0, 2, 1], [0, 1, 3]])
    n = vertex_normals(p, faces)
    shared = np.array([1.0, 0, 2]) / np.sqrt(5)
    np.testing.assert_allclose(n, [shared, shared, [0, 0, 1], [1, 0, 0]], atol=1e-12)


# ---- NPZ -----------------------------------------------------------------------------------


def test_npz_matches_inputs(shot, npz):
    info, frames = shot
    expected = np.stack([np.concatenate(fd.positions) for fd in frames])
    np.testing.assert_array_equal(npz["positions"], expected)
    assert npz["positions"].dtype == np.float64
    np.testing.assert_array_equal(npz["frames"], np.arange(FRAME_START, FRAME_START + N_FRAMES))
    assert float(npz["fps"]) == FPS
    assert list(npz["garment_names"]) == ["shirt front", "tag-1"]
    np.testing.assert_array_equal(npz["garment_offsets"], [0, 20, 24])
    np.testing.assert_array_equal(npz["faces"][:24], info.garments[0].faces)
    np.testing.assert_array_equal(npz["faces"][24:], info.garments[1].faces + 20)
    np.testing.assert_array_equal(
        npz["rest_positions"], np.concatenate([g.rest_positions for g in info.garments])
    )
    np.testing.assert_array_equal(npz["pinned"], [15, 19, 21])
    np.testing.assert_array_equal(npz["solver_iterations"], [10 + k for k in range(N_FRAMES)])
    np.testing.assert_array_equal(npz["kinetic_energy"], [fd.kinetic_energy for fd in frames])
    assert np.isnan(npz["wind"][2]).all()
    np.testing.assert_array_equal(npz["wind"][3], frames[3].wind)


def test_npz_is_byte_deterministic(shot, tmp_path, monkeypatch):
    info, frames = shot
    (a,) = export("npz", tmp_path / "a", info, frames)
    # np.savez stamps zip members with the wall clock (2 s resolution): move the clock a day
    # ahead so a clock-dependent writer cannot pass by luck.
    real_time = time.time
    monkeypatch.setattr(time, "time", lambda: real_time() + 86400.0)
    (b,) = export("npz", tmp_path / "b", info, frames)
    assert a.read_bytes() == b.read_bytes()
    with zipfile.ZipFile(a) as zf:
        assert {zi.date_time for zi in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}


# ---- USD -----------------------------------------------------------------------------------


@pytest.mark.parametrize("kind, ext", [("usd", ".usdc"), ("usda", ".usda")])
def test_usd_round_trip(shot, npz, tmp_path, kind, ext):
    from pxr import Sdf, Usd, UsdGeom

    info, frames = shot
    (path,) = export(kind, tmp_path, info, frames)
    assert path.name == f"test_shot{ext}"
    stage = Usd.Stage.Open(str(path))
    assert stage.GetStartTimeCode() == FRAME_START
    assert stage.GetEndTimeCode() == FRAME_START + N_FRAMES - 1
    assert stage.GetTimeCodesPerSecond() == FPS and stage.GetFramesPerSecond() == FPS
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    root = stage.GetDefaultPrim()
    assert root.GetPath() == Sdf.Path("/test_shot") and root.IsA(UsdGeom.Xform)

    meshes = [UsdGeom.Mesh(p) for p in root.GetChildren()]
    assert [m.GetPrim().GetName() for m in meshes] == ["shirt_front", "tag_1"]
    for g, mesh, sl in zip(info.garments, meshes, garment_slices(npz)):
        assert mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
        assert set(np.asarray(mesh.GetFaceVertexCountsAttr().Get())) == {3}
        np.testing.assert_array_equal(
            np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), g.faces
        )
        assert mesh.GetPointsAttr().GetNumTimeSamples() == N_FRAMES
        for k in (0, 3, N_FRAMES - 1):
            t = FRAME_START + k
            pts = np.asarray(mesh.GetPointsAttr().Get(t))
            np.testing.assert_array_equal(pts, npz["positions"][k, sl].astype(np.float32))
            ext_ = np.asarray(mesh.GetExtentAttr().Get(t))
            np.testing.assert_array_equal(ext_, [pts.min(0), pts.max(0)])
            nrm = np.asarray(mesh.GetNormalsAttr().Get(t))
            np.testing.assert_allclose(nrm, vertex_normals(pts, g.faces), atol=1e-6)
        assert mesh.GetNormalsInterpolation() == UsdGeom.Tokens.vertex

        (subset,) = UsdGeom.Subset.GetAllGeomSubsets(mesh)
        assert subset.GetPrim().GetName() == "pinned"
        assert subset.GetElementTypeAttr().Get() == UsdGeom.Tokens.point
        np.testing.assert_array_equal(np.asarray(subset.GetIndicesAttr().Get()), g.pinned)
        flags = np.asarray(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("pinned").Get())
        np.testing.assert_array_equal(np.flatnonzero(flags), g.pinned)

        st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
        if g.uvs is None:
            assert not st.IsDefined()
        else:
            assert st.GetTypeName() == Sdf.ValueTypeNames.TexCoord2fArray
            assert st.GetInterpolation() == UsdGeom.Tokens.vertex
            np.testing.assert_allclose(np.asarray(st.Get()), g.uvs, atol=1e-7)


# ---- PC2 -----------------------------------------------------------------------------------


def test_pc2_round_trip(shot, npz, tmp_path):
    info, frames = shot
    pc2, obj = export("pc2", tmp_path, info, frames)
    assert (pc2.name, obj.name) == ("test_shot.pc2", "test_shot_rest.obj")
    raw = pc2.read_bytes()
    # Parsed here by hand, independently of the exporter's own layout constant.
    assert raw[:12] == b"POINTCACHE2\0"
    version, num_points = np.frombuffer(raw, "<i4", count=2, offset=12)
    start_frame, sample_rate = np.frombuffer(raw, "<f4", count=2, offset=20)
    (num_samples,) = np.frombuffer(raw, "<i4", count=1, offset=28)
    assert (version, num_points, num_samples) == (1, 24, N_FRAMES)
    assert (start_frame, sample_rate) == (FRAME_START, 1.0)
    assert len(raw) == 32 + N_FRAMES * 24 * 3 * 4
    data = np.frombuffer(raw, "<f4", offset=32).reshape(N_FRAMES, 24, 3)
    np.testing.assert_array_equal(data, npz["positions"].astype(np.float32))

    lines = obj.read_text().splitlines()
    v = np.array([[float(s) for s in ln.split()[1:]] for ln in lines if ln.startswith("v ")])
    np.testing.assert_allclose(v, npz["rest_positions"], rtol=1e-8, atol=1e-12)
    assert sum(ln.startswith("vt ") for ln in lines) == 20  # only the garment with UVs
    assert sum(ln.startswith("o ") for ln in lines) == 1  # one mesh, as Mesh Cache needs
    f = np.array(
        [[int(c.split("/")[0]) for c in ln.split()[1:]] for ln in lines if ln.startswith("f ")]
    )
    np.testing.assert_array_equal(f - 1, npz["faces"])


# ---- Rerun ---------------------------------------------------------------------------------


def rrd_temporal(path: Path, entity: str, component: str) -> dict[int, np.ndarray]:
    """frame -> value of one component, from every temporal chunk of one entity."""
    from rerun.chunk import RrdReader

    out: dict[int, np.ndarray] = {}
    for chunk in RrdReader(path).store().stream().to_chunks():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        for f, cell in zip(batch.column("frame").to_pylist(), batch.column(component)):
            out[f] = np.array(cell.as_py())
    return out


def test_rerun_round_trip(shot, npz, tmp_path):
    from rerun.chunk import RrdReader

    from pipeline.exporters.rrd import recording_id

    info, frames = shot
    (path,) = export("rerun", tmp_path, info, frames)
    assert path.name == "test_shot.rrd"
    reader = RrdReader(path)
    (entry,) = reader.recordings()
    assert entry.recording_id == recording_id("test_shot") == recording_id("test_shot")
    assert len(reader.blueprints()) == 1
    # The viewer's own loader must accept the file too (catches a truncated or footer-less file).
    verify = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert verify.returncode == 0, verify.stderr

    wanted = list(range(FRAME_START, FRAME_START + N_FRAMES))
    for g, entity, sl in zip(
        info.garments, ["/world/shirt_front", "/world/tag-1"], garment_slices(npz)
    ):
        pos = rrd_temporal(path, entity, "Mesh3D:vertex_positions")
        assert sorted(pos) == wanted
        for k, f in enumerate(wanted):
            np.testing.assert_array_equal(pos[f], npz["positions"][k, sl].astype(np.float32))
        pins = rrd_temporal(path, entity + "/pins", "Points3D:positions")
        np.testing.assert_allclose(pins[wanted[-1]], npz["positions"][-1, sl][g.pinned], rtol=1e-6)
        static = [
            c
            for c in RrdReader(path).store().stream().to_chunks()
            if c.entity_path == entity and c.is_static
        ]
        (tri,) = [
            np.array(c.to_record_batch().column("Mesh3D:triangle_indices")[0].as_py())
            for c in static
        ]
        np.testing.assert_array_equal(tri, g.faces)

    iters = rrd_temporal(path, "/stats/solver_iterations", "Scalars:scalars")
    assert [float(iters[f][0]) for f in wanted] == list(npz["solver_iterations"].astype(float))
    wind = rrd_temporal(path, "/world/wind", "Arrows3D:vectors")
    assert sorted(wind) == [f for k, f in enumerate(wanted) if k != 2]  # frame without wind
    np.testing.assert_allclose(wind[wanted[3]][0], npz["wind"][3])


# ---- preview -------------------------------------------------------------------------------


def test_preview_is_a_real_image(shot, tmp_path):
    import imageio.v3 as iio

    info, frames = shot
    from pipeline.config.schema import PreviewConfig

    ex = make_exporter("preview", tmp_path,
                       settings=PreviewConfig(resolution=(200, 200), frames=6, columns=3,
                                              video_fps=None))
    ex.begin(info)
    for fd in frames:
        ex.write_frame(fd)
    png, video = ex.close()
    assert png.name == "test_shot_preview.png"
    img = iio.imread(png)
    assert img.shape[:2] == (400, 600) == ex.sheet_size[::-1]
    rgb = img[..., :3].astype(float)
    assert rgb.var() > 0
    # Cloth is drawn (shaded, not white) and pins are red dots.
    assert (rgb.sum(axis=2) < 600).mean() > 0.01
    red = (rgb[..., 0] > 200) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60)
    assert red.sum() > 10
    assert video.suffix in (".mp4", ".gif") and video.stat().st_size > 0
    n_video_frames = sum(1 for _ in iio.imiter(video))
    assert n_video_frames == N_FRAMES
    # at 15 frames a second the movie of a 30 fps shot shows every other frame
    (_, half_rate) = export("preview", tmp_path / "15", info, frames,
                            settings=PreviewConfig(resolution=(200, 200), video_fps=15.0))
    assert sum(1 for _ in iio.imiter(half_rate)) == N_FRAMES // 2


# ---- atomicity -----------------------------------------------------------------------------


def names(d: Path) -> list[str]:
    return sorted(os.listdir(d)) if d.exists() else []


@pytest.mark.parametrize("kind", FILE_KINDS)
def test_abort_leaves_nothing(shot, tmp_path, kind):
    info, frames = shot
    ex = make_exporter(kind, tmp_path)
    ex.begin(info)
    for fd in frames[:3]:
        ex.write_frame(fd)
    # Mid-shot nothing carries a final name yet (temporaries are dot-files).
    assert all(n.startswith(".") for n in names(tmp_path)), names(tmp_path)
    ex.abort()
    assert names(tmp_path) == []
    ex.abort()  # idempotent
    with pytest.raises(RuntimeError):
        ex.write_frame(frames[3])


@pytest.mark.parametrize("kind", FILE_KINDS)
def test_abort_before_begin_and_after_close(shot, tmp_path, kind):
    info, frames = shot
    make_exporter(kind, tmp_path).abort()
    assert names(tmp_path) == []
    ex = make_exporter(kind, tmp_path)
    ex.begin(info)
    for fd in frames:
        ex.write_frame(fd)
    paths = ex.close()
    ex.abort()  # after a successful close it must not delete the results
    assert names(tmp_path) == sorted(p.name for p in paths)


@pytest.mark.parametrize("kind", FILE_KINDS)
def test_error_in_backend_leaves_nothing(shot, tmp_path, kind, monkeypatch):
    info, frames = shot
    ex = make_exporter(kind, tmp_path)
    calls = 0
    real_write = ex._write

    def failing_write(data):
        nonlocal calls
        calls += 1
        if calls == 3:
            raise OSError("disk full (simulated)")
        real_write(data)

    monkeypatch.setattr(ex, "_write", failing_write)
    ex.begin(info)
    with pytest.raises(OSError, match="simulated"):
        for fd in frames:
            ex.write_frame(fd)
    assert names(tmp_path) == []


@pytest.mark.parametrize("kind", ["npz", "pc2", "rerun"])
def test_bad_frames_are_refused_and_leave_nothing(shot, tmp_path, kind):
    info, frames = shot
    big, tag = frames[1].positions
    bad_shape = dataclasses.replace(frames[1], positions=(big[:-1], tag))
    nan = big.copy()
    nan[0, 0] = np.nan
    bad_value = dataclasses.replace(frames[1], positions=(nan, tag))
    cases = [(frames[2], "expected frame"), (bad_shape, "positions"), (bad_value, "non-finite")]
    for bad, message in cases:
        ex = make_exporter(kind, tmp_path)
        ex.begin(info)
        ex.write_frame(frames[0])
        with pytest.raises(ValueError, match=message):
            ex.write_frame(bad)
        assert names(tmp_path) == []


@pytest.mark.parametrize("kind", ["npz", "usd", "pc2"])
def test_incomplete_shot_is_not_finalized(shot, tmp_path, kind):
    info, frames = shot
    ex = make_exporter(kind, tmp_path)
    ex.begin(info)
    for fd in frames[:-1]:
        ex.write_frame(fd)
    with pytest.raises(ValueError, match="5 of 6 frames"):
        ex.close()
    assert names(tmp_path) == []


def test_preview_falls_back_to_gif_without_ffmpeg(shot, tmp_path, monkeypatch):
    import imageio.v3 as iio

    from pipeline.exporters import preview

    info, frames = shot
    monkeypatch.setattr(preview, "ffmpeg_available", lambda: False)
    from pipeline.config.schema import PreviewConfig

    png, video = export("preview", tmp_path, info, frames,
                        settings=PreviewConfig(resolution=(160, 160), video_fps=None))
    assert video.name == "test_shot_preview.gif"
    gif = iio.imread(video, index=None)
    assert gif.shape[:3] == (N_FRAMES, 160, 160)
    assert gif[0].astype(float).var() > 0


def test_usd_writes_stage_units_and_up_axis(shot, npz, tmp_path):
    from pxr import Usd, UsdGeom

    info, frames = shot
    cm = dataclasses.replace(info, meters_per_unit=0.01, up_axis="Y")
    (path,) = export("usd", tmp_path, cm, frames)
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/test_shot/shirt_front"))
    pts = np.asarray(mesh.GetPointsAttr().Get(FRAME_START + 4))
    # Positions arrive in metres; a centimetre stage stores 100x the values.
    np.testing.assert_allclose(pts, 100.0 * npz["positions"][4, :20], rtol=1e-6)


# ---- Rerun: series, strain, contact, colliders ----------------------------------------------


def test_rerun_plots_every_series_it_is_handed(shot, tmp_path):
    """A per-frame scalar the runner adds (here an error estimate) becomes a plot with no
    exporter code: its values read back frame by frame."""
    info, frames = shot
    extra = [dataclasses.replace(fd, scalars={"error_estimate": 1e-4 * (k + 1),
                                              "solver_residual": 0.5 ** k})
             for k, fd in enumerate(frames)]
    (path,) = export("rerun", tmp_path, info, extra)
    est = rrd_temporal(path, "/stats/error_estimate", "Scalars:scalars")
    assert sorted(est) == [fd.frame for fd in frames]
    assert [float(est[fd.frame][0]) for fd in frames] == [1e-4 * (k + 1)
                                                          for k in range(len(frames))]
    res = rrd_temporal(path, "/stats/solver_residual", "Scalars:scalars")
    assert float(res[frames[3].frame][0]) == 0.5 ** 3


def test_runner_hands_every_numeric_statistic_but_wall_time():
    from pipeline.run.runner import series

    stats = {"frame": 3, "kinetic_energy": 1.5, "solver_iterations": np.int64(7),
             "error_estimate": np.float64(2e-4), "wall_time": 0.01, "converged": True,
             "note": "x"}
    assert series(stats) == {"kinetic_energy": 1.5, "solver_iterations": 7.0,
                             "error_estimate": 2e-4}


def test_vertex_strain_and_its_colours():
    from pipeline.exporters.rrd import (
        STRAIN_SCALE,
        strain_colors,
        unique_edges,
        vertex_strain,
    )

    g = grid_garment("g", 3, 3)
    edges = unique_edges(g.faces)
    assert len(edges) == 16   # 12 grid edges and 4 diagonals
    rest = np.linalg.norm(g.rest_positions[edges[:, 1]] - g.rest_positions[edges[:, 0]], axis=1)
    p = g.rest_positions * [1.05, 1.0, 1.0]   # stretched 5 % along x
    s = vertex_strain(p, edges, rest)
    # every vertex has an x edge (strain 0.05); a diagonal stretches by sqrt(1.05^2+1)/sqrt 2 - 1
    np.testing.assert_allclose(s, 0.05, rtol=1e-12)
    squeezed = vertex_strain(g.rest_positions * [0.9, 1.0, 1.0], edges, rest)
    np.testing.assert_allclose(squeezed, -0.1, rtol=1e-12)
    rgb = strain_colors(np.array([0.0, STRAIN_SCALE, 2 * STRAIN_SCALE, -STRAIN_SCALE]))
    assert rgb.tolist() == [[235, 235, 235], [215, 40, 30], [215, 40, 30], [40, 90, 215]]


def test_rerun_colliders_move_deform_and_colour_the_contact(shot, tmp_path):
    from pipeline.exporters import ColliderInfo
    from pipeline.exporters.rrd import contact_colors

    info, frames = shot
    box_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    tri = np.array([[0, 1, 2]], np.int32)

    def slide(t):   # a rigid motion: turn about z and rise
        c, s = np.cos(t), np.sin(t)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.array([0, 0, 0.1 * t])

    def breathe(t):   # a deforming collider's points
        return box_v * (1 + t)

    def floor_distance(x, t):   # the plane z = 0.99, just under the big garment (z <= 1)
        return x[:, 2] - 0.99

    moving = ColliderInfo("mover", "mesh", box_v, tri, {}, slide)
    deforming = ColliderInfo("lung", "mesh", box_v, tri, {}, None, points=breathe)
    floor = ColliderInfo("floor", "plane", box_v, tri, {}, None, thickness=0.005,
                         distance=floor_distance)
    info = dataclasses.replace(info, colliders=(moving, deforming, floor))
    (path,) = export("rerun", tmp_path, info, frames)
    wanted = [fd.frame for fd in frames]
    mats = rrd_temporal(path, "/world/colliders/mover", "Transform3D:mat3x3")
    shifts = rrd_temporal(path, "/world/colliders/mover", "Transform3D:translation")
    assert sorted(mats) == wanted
    for f in wanted:
        R, p = slide(info.time_of(f))
        # rerun stores 3x3 matrices column-major
        np.testing.assert_allclose(np.ravel(mats[f]).reshape(3, 3).T, R, atol=1e-7)
        np.testing.assert_allclose(np.ravel(shifts[f]), p, atol=1e-7)
    pts = rrd_temporal(path, "/world/colliders/lung", "Mesh3D:vertex_positions")
    assert sorted(pts) == wanted
    for f in wanted:
        np.testing.assert_allclose(pts[f], breathe(info.time_of(f)), rtol=1e-6)
    colors = rrd_temporal(path, "/world/shirt_front/contact", "Mesh3D:vertex_colors")
    fd = frames[-1]
    gap = fd.positions[0][:, 2] - 0.99
    expected = contact_colors(gap, np.full(len(gap), 0.005))
    # rerun packs RGBA into one uint32, 0xRRGGBBAA
    got = np.array(colors[fd.frame], np.uint32)
    rgb = np.stack([(got >> 24) & 255, (got >> 16) & 255, (got >> 8) & 255], axis=1)
    assert np.array_equal(rgb, expected)
    assert len(np.unique(rgb, axis=0)) > 3    # the sagging middle is nearer than the ends
    strain = rrd_temporal(path, "/world/shirt_front/strain", "Mesh3D:vertex_positions")
    np.testing.assert_allclose(strain[fd.frame], fd.positions[0], rtol=1e-6)


def test_usd_keeps_every_group_and_map_under_its_own_name(shot, tmp_path):
    """Two groups whose names sanitize alike both come back, a map named like the
    exporter's own primvars (pinned, st, normals) does not clash with them, and every name
    the artist gave is kept in customData and read back by the loader."""
    from pxr import Usd, UsdGeom

    from pipeline.io.meshes import load_mesh

    info, frames = shot
    g = info.garments[0]
    n = len(g.rest_positions)
    groups = {"front-left": np.array([0, 1]), "front_left": np.array([2, 3]),
              "left_btorso.0": np.array([4]), "pinned": np.array([5, 6])}
    maps = {"pinned": np.linspace(0, 1, n), "st": np.full(n, 0.5), "normals": np.ones(n)}
    g2 = dataclasses.replace(g, groups=groups, maps=maps)
    info2 = dataclasses.replace(info, garments=(g2,))
    frames2 = [dataclasses.replace(f, positions=f.positions[:1]) for f in frames]
    (path,) = export("usda", tmp_path, info2, frames2)
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(next(p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)))
    subsets = {s.GetPrim().GetCustomDataByKey("muslin:group"): list(s.GetIndicesAttr().Get())
               for s in UsdGeom.Subset.GetAllGeomSubsets(mesh) if s.GetFamilyNameAttr().Get()
               == "muslin:group"}
    assert subsets == {k: v.tolist() for k, v in groups.items()}
    api = UsdGeom.PrimvarsAPI(mesh)
    assert str(api.GetPrimvar("pinned").GetTypeName()) == "int[]"     # the pin flags
    assert not api.GetPrimvar("normals")                 # would replace the mesh's normals
    loaded = load_mesh(path)
    assert {k: v.tolist() for k, v in loaded.groups.items() if k in groups} == \
        {k: v.tolist() for k, v in groups.items()}
    assert set(loaded.maps) == set(maps)
    for k, v in maps.items():
        np.testing.assert_allclose(loaded.maps[k], v, atol=1e-7)


TWO_NAMES = """shot: names
fps: 24
frames: {start: 1, end: 4}
garments:
  - name: b_sheet
    grid: {size: [0.4, 0.4], resolution: [5, 5], origin: [0, 0, 1]}
    material: {preset: cotton}
    pins: [{indices: [0]}]
  - name: b.sheet
    grid: {size: [0.3, 0.3], resolution: [4, 4], origin: [1, 0, 1]}
    material: {preset: cotton}
    pins: [{indices: [0]}]
outputs: [npz, rerun]
"""


def test_rerun_garments_whose_names_sanitize_alike_keep_their_own_entities(tmp_path):
    """``b_sheet`` and ``b.sheet`` are two garments: each has its own entity (the second
    ``b_sheet_1``) with its own vertex count, and reviewing the recording against the bake's
    NPZ compares them garment by garment (before, both wrote /world/b_sheet, one's triangles
    replacing the other's, and review said the garments differ)."""
    from click.testing import CliRunner

    from pipeline.api import run_shot
    from pipeline.cli import main

    (tmp_path / "names.yaml").write_text(TWO_NAMES)
    assert run_shot(tmp_path / "names.yaml", tmp_path / "out")["status"] == "ok"
    rrd = tmp_path / "out" / "names" / "names.rrd"
    for entity, n in (("/world/b_sheet", 25), ("/world/b_sheet_1", 16)):
        pos = rrd_temporal(rrd, entity, "Mesh3D:vertex_positions")
        assert sorted(pos) == [1, 2, 3, 4] and all(len(p) == n for p in pos.values())
    r = CliRunner().invoke(main, ["review", str(rrd), str(rrd.with_suffix(".npz")),
                                  "--out", str(tmp_path / "rev.rrd")])
    assert r.exit_code == 0 and "side by side only" not in r.output, r.output


def test_rerun_wind_arrow_is_in_the_cache_axes(tmp_path):
    """A Y-up garment file makes a Y-up recording: the wind, blowing along the simulation's
    z (up), is logged along y like the positions (it stayed along z, sideways in the view)."""
    from pipeline.api import run_shot

    (tmp_path / "m.obj").write_text("v 0 1 0\nv 1 1 0\nv 1 1 -1\nv 0 1 -1\nf 1 2 3 4\n")
    (tmp_path / "w.yaml").write_text(
        "shot: w\nfps: 24\nframes: {start: 1, end: 3}\n"
        "garments:\n  - name: sheet\n    mesh: {path: m.obj, up_axis: Y}\n"
        "    material: {preset: cotton}\n    pins: [{indices: [0, 1]}]\n"
        "wind: {direction: [0, 0, 1], speed: 5.0}\noutputs: [rerun]\n")
    assert run_shot(tmp_path / "w.yaml", tmp_path / "out")["status"] == "ok"
    arrows = rrd_temporal(tmp_path / "out" / "w" / "w.rrd", "/world/wind", "Arrows3D:vectors")
    assert arrows
    for v in arrows.values():
        np.testing.assert_allclose(np.ravel(v), [0.0, 5.0, 0.0], atol=1e-6)
