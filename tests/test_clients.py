"""Real clients open the caches: Blender's USD importer and its Mesh Cache modifier play the
animation frame by frame, matching the NPZ cache. Needs a Python with `bpy` (Blender as a
module, which pins its own numpy), named by MUSLIN_BLENDER_PYTHON; skipped otherwise."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from pipeline.config import load_config
from pipeline.run.runner import run_shot

ROOT = Path(__file__).resolve().parents[1]
BLENDER_PYTHON = os.environ.get("MUSLIN_BLENDER_PYTHON")


@pytest.mark.skipif(not BLENDER_PYTHON, reason="set MUSLIN_BLENDER_PYTHON to a Python with bpy")
def test_blender_plays_usd_and_pc2(tmp_path):
    cfg = load_config(ROOT / "configs" / "hanging_sheet.yaml", ["outputs=[npz, usd, pc2]"])
    assert run_shot(cfg, tmp_path).status == "ok"
    r = subprocess.run([BLENDER_PYTHON, str(ROOT / "tests" / "clients" / "blender_check.py"),
                        str(tmp_path), cfg.shot], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Mesh Sequence Cache" in r.stdout.replace("MESH_SEQUENCE_CACHE", "Mesh Sequence Cache")
