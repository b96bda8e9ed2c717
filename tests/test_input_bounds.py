"""Input a render farm takes from many artists: bounded work to read a config, and names that
cannot place files outside the output folder."""

from __future__ import annotations

import time

import pytest

from pipeline.config import ConfigError, load_config
from pipeline.config.loader import MAX_VALUES
from pipeline.io.atomic import inside

SHOT = """\
shot: {shot}
frames: {{start: 1, end: 2}}
garments:
  - name: {garment}
    grid: {{size: [1, 1], resolution: [3, 3]}}
    material: {{preset: cotton}}
"""


def _bomb(levels: int) -> str:
    """``levels`` levels of ten aliases each: 10**levels leaves in a few hundred bytes."""
    lines = ["junk:", '  l0: &l0 ["x", "x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    for k in range(1, levels):
        lines.append(f"  l{k}: &l{k} [" + ", ".join([f"*l{k - 1}"] * 10) + "]")
    return "\n".join(lines) + "\n"


def test_alias_bomb_is_refused_at_once(tmp_path):
    path = tmp_path / "bomb.yaml"
    path.write_text(SHOT.format(shot="bomb", garment="g") + _bomb(9))
    t0 = time.perf_counter()
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert time.perf_counter() - t0 < 5.0   # a bound, not a benchmark: unbounded takes minutes
    err = info.value
    assert err.file == str(path)
    assert "aliases" in err.message
    # the last level alone has 10**9 leaves
    assert int(err.message.split("expands to ")[1].split()[0]) > 10**9


def test_modest_anchor_reuse_is_accepted(tmp_path):
    # one material anchored and used by three garments: a normal use of aliases
    text = """\
shot: anchors
frames: {start: 1, end: 2}
garments:
  - {name: a, grid: {size: [1, 1], resolution: [3, 3]}, material: &m {preset: cotton, mass: 0.1}}
  - {name: b, grid: {size: [1, 1], resolution: [3, 3], origin: [2, 0, 0]}, material: *m}
  - {name: c, grid: {size: [1, 1], resolution: [3, 3], origin: [4, 0, 0]}, material: *m}
"""
    path = tmp_path / "anchors.yaml"
    path.write_text(text)
    cfg = load_config(path)
    assert [g.material.mass for g in cfg.garments] == [0.1, 0.1, 0.1]


def test_expansion_limit_scales_with_the_document(tmp_path):
    # three levels of ten (1,110 leaves) stay under the floor and reach the validator, which
    # refuses the unknown key; four levels (11,110 leaves) exceed MAX_VALUES for a document
    # of a few dozen nodes (ALIAS_EXPANSION times its nodes is far less)
    assert 1_110 < MAX_VALUES < 11_110
    small = tmp_path / "small.yaml"
    small.write_text(SHOT.format(shot="small", garment="g") + _bomb(3))
    with pytest.raises(ConfigError, match="unknown key 'junk'"):
        load_config(small)
    big = tmp_path / "big.yaml"
    big.write_text(SHOT.format(shot="big", garment="g") + _bomb(4))
    with pytest.raises(ConfigError, match="expands to"):
        load_config(big)


@pytest.mark.parametrize("name", ["..", ".", ".hidden", "..."])
@pytest.mark.parametrize("key", ["shot", "garment"])
def test_names_that_leave_the_output_folder_are_config_errors(tmp_path, name, key):
    path = tmp_path / "s.yaml"
    names = {"shot": "s", "garment": "g"} | {key: f'"{name}"'}
    path.write_text(SHOT.format(**names))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    expected = "shot" if key == "shot" else "garments.0.name"
    assert info.value.key_path == expected
    assert "not starting with a dot" in info.value.message
    assert info.value.line == (1 if key == "shot" else 4)


def test_dotted_names_inside_are_fine(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text(SHOT.format(shot="shot_010.v2", garment="cape-left.1"))
    cfg = load_config(path)
    assert cfg.shot == "shot_010.v2"


def test_inside_refuses_paths_that_resolve_elsewhere(tmp_path):
    root = tmp_path / "out"
    root.mkdir()
    assert inside(root, root / "shot" / "a.npz") == root / "shot" / "a.npz"
    for bad in (root / ".." / "x.npz", root, tmp_path / "elsewhere" / "a.npz"):
        with pytest.raises(ValueError, match="not inside the output folder"):
            inside(root, bad)
    # a link inside the folder that points out of it is followed
    (tmp_path / "target").mkdir()
    (root / "link").symlink_to(tmp_path / "target")
    with pytest.raises(ValueError):
        inside(root, root / "link" / "a.npz")


def test_runner_refuses_an_output_folder_outside_out(tmp_path):
    # a config cannot name such a shot; a ShotConfig built in code without validation can
    from pipeline.run.runner import run_shot

    path = tmp_path / "s.yaml"
    path.write_text(SHOT.format(shot="s", garment="g"))
    cfg = load_config(path).model_copy(update={"shot": ".."})
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="not inside the output folder"):
        run_shot(cfg, out, str(path))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.yaml"]
