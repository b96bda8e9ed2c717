"""Importing and using light exporters must not import pxr, rerun, matplotlib or imageio.

Each check runs in a fresh interpreter: in the test process those modules are very likely
imported already by other tests, which would make an in-process check meaningless.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("pxr", "rerun", "matplotlib", "imageio")

_SETUP = """
import json, sys
from pathlib import Path
import numpy as np
sys.path.insert(0, {repo!r})
from pipeline.exporters import FrameData, GarmentTopology, ShotInfo, make_exporter

g = GarmentTopology("g", np.array([[0, 1, 2]], np.int32), np.eye(3), None, np.array([0]))
info = ShotInfo("tiny", 24.0, 1, 2, (g,))

def run(kind):
    ex = make_exporter(kind, Path({out!r}) / kind)
    ex.begin(info)
    for f in (1, 2):
        ex.write_frame(FrameData(f, (np.eye(3) * f,), 0.0, 0.0, 0.0, 1, None))
    return [str(p) for p in ex.close()]

def loaded():
    heavy = {heavy!r}
    return sorted({{m.split(".")[0] for m in sys.modules}} & set(heavy))
"""


def run_snippet(body: str, tmp_path: Path) -> dict:
    code = _SETUP.format(repo=str(REPO), out=str(tmp_path), heavy=HEAVY) + textwrap.dedent(body)
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_light_exporters_import_no_heavy_library(tmp_path):
    out = run_snippet(
        """
        after_import = loaded()
        paths = run("npz") + run("pc2") + run("null")
        import pipeline.exporters as ex
        registry = sorted(ex.EXPORTERS)  # builds the kind -> class dict
        print(json.dumps({"after_import": after_import, "after_use": loaded(),
                          "paths": paths, "registry": registry}))
        """,
        tmp_path,
    )
    assert out["after_import"] == []
    assert out["after_use"] == []
    assert [Path(p).name for p in out["paths"]] == ["tiny.npz", "tiny.pc2", "tiny_rest.obj"]
    assert all(Path(p).is_file() for p in out["paths"])
    assert out["registry"] == sorted(["npz", "usd", "usda", "pc2", "rerun", "preview", "null"])


def test_usd_exporter_does_import_pxr(tmp_path):
    # The sanity half: the check above would pass trivially if ``loaded()`` were broken.
    out = run_snippet(
        """
        before = loaded()
        paths = run("usd")
        print(json.dumps({"before": before, "after": loaded(), "paths": paths}))
        """,
        tmp_path,
    )
    assert out["before"] == []
    assert out["after"] == ["pxr"]
    assert Path(out["paths"][0]).name == "tiny.usdc"
