"""Muslin used as a studio installs it: a built wheel in a fresh virtual environment (not
editable, not the checkout on the path), run from the project folder.

The wheel's dependencies are not downloaded again: the new environment sees this one's
site-packages through a ``.pth`` file placed after its own, so the wheel's copy of ``pipeline``
and ``solvers`` is the one imported.
"""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(bin folder, site-packages) of a fresh venv with the project's wheel installed."""
    tmp = tmp_path_factory.mktemp("installed")
    src = tmp / "src"
    # build from a copy of the tracked sources, so the checkout gets no build/ folder
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    for f in files:
        if f.startswith(("pipeline/", "solvers/")) or f in ("pyproject.toml", "README.md"):
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, src / f)
    wheels = tmp / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                    "-q", "-w", str(wheels), str(src)], check=True, timeout=300)
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    purelib = Path(subprocess.run(
        [str(venv / "bin" / "python"), "-c",
         "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True).stdout.strip())
    here = [sysconfig.get_paths()["purelib"], *site.getsitepackages()]
    (purelib / "zz_host_dependencies.pth").write_text("\n".join(dict.fromkeys(here)) + "\n")
    wheel = next(wheels.glob("muslin-*.whl"))
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--no-compile",
                    "--target", str(purelib), str(wheel)], check=True, timeout=300)
    # console script for the venv (pip --target does not write one into bin/)
    script = venv / "bin" / "muslin"
    script.write_text(f"#!{venv / 'bin' / 'python'}\nfrom pipeline.cli import main\nmain()\n")
    script.chmod(0o755)
    return venv / "bin", purelib


def _host_mkl() -> dict:
    """pypardiso finds MKL under ``sys.prefix``, which is the new venv's: point it at the MKL
    this environment has (the one the .pth file lends), as an installed copy would find its
    own."""
    try:
        from solvers.linear import pardiso_available

        if pardiso_available():
            return {"PYPARDISO_MKL_RT": os.environ["PYPARDISO_MKL_RT"]}
    except (ImportError, KeyError):
        pass
    return {}


def _run(installed, *args, cwd=ROOT):
    bin_dir, _ = installed
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(_host_mkl())
    return subprocess.run([str(bin_dir / "muslin"), *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_installed_package_is_not_the_checkout(installed):
    bin_dir, purelib = installed
    out = subprocess.run([str(bin_dir / "python"), "-c",
                          "import pipeline, solvers; print(pipeline.__file__); "
                          "print(solvers.__file__)"], cwd="/", capture_output=True, text=True,
                         check=True).stdout.split()
    assert all(Path(p).is_relative_to(purelib) for p in out), out


@pytest.mark.slow
def test_installed_golden_check_uses_the_project_and_fails_on_a_perturbed_golden(installed,
                                                                                   tmp_path):
    r = _run(installed, "golden", "check")
    assert r.returncode == 0, r.stdout + r.stderr
    shots = sorted(p.stem for p in (ROOT / "configs").glob("*.yaml"))
    assert sorted(line.split(":")[0] for line in r.stdout.splitlines()
                  if ": ok," in line) == shots

    # one stored position moved by 1 mm: the check must fail and name the shot and frame
    import numpy as np

    from pipeline.checks import golden

    gdir = tmp_path / "golden"
    shutil.copytree(ROOT / golden.GOLDEN_SUBDIR, gdir)
    g = golden.load(gdir / "hanging_sheet.npz")
    g.positions[1, 100, 2] += 1e-3
    golden.save(g, gdir)
    assert not np.array_equal(golden.load(gdir / "hanging_sheet.npz").positions,
                              golden.load(ROOT / golden.GOLDEN_SUBDIR
                                          / "hanging_sheet.npz").positions)
    r = _run(installed, "golden", "check", "configs/hanging_sheet.yaml", "--golden-dir", gdir)
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"hanging_sheet: MISMATCH frame {g.frames[1]}: vertex 100" in r.stderr


@pytest.mark.slow
def test_installed_commands_outside_a_project_say_there_is_nothing_to_check(installed,
                                                                           tmp_path):
    for args in (("golden", "check"), ("study", "accuracy"), ("study", "stability")):
        r = _run(installed, *args, cwd=tmp_path)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert "configs" in r.stderr and "--project" in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == []   # nothing written
