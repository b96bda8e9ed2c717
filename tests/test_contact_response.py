"""Contact's response as a studio sees it, with the closed forms it must meet: Coulomb
friction on a slope at the default single step a frame (where every landing is caught by
the continuous check, not the penalty), no bounce under explicit methods, no tunnelling from
the layer's boundary, and projective dynamics' contact at its own stiffness scale."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.api import run_shot
from solvers.colliders import Sphere
from solvers.contact import ContactProjection
from solvers.model import State

SLOPE = """\
shot: slope
fps: 24
frames: {{start: 1, end: {frames}}}
substeps: {substeps}
gravity: [0, {gy}, {gz}]
integrator: {{name: {integrator}}}
garments:
  - name: sheet
    grid: {{size: [0.5, 0.5], resolution: [11, 11], origin: [0, 0, {z0}]}}
    material:
      density: 0.2
      springs:
        structural: {{stiffness: 500, damping: 0.01}}
        shear: {{stiffness: 500, damping: 0.01}}
        bend: {{stiffness: 5, damping: 0.001}}
colliders:
  - {{name: floor, type: plane, point: [0, 0, 0], normal: [0, 0, 1], friction: {mu}}}
outputs: [npz]
"""


def bake(tmp_path: Path, name: str, *, mu=0.5, theta=20.0, substeps=1, z0=0.05, frames=72,
         integrator="backward_euler") -> np.ndarray:
    """Positions (frames + 1, n, 3) of a sheet dropped ``z0`` onto a floor that gravity
    meets at ``theta`` (the slope's downhill is -y)."""
    th = np.radians(theta)
    cfg = tmp_path / f"{name}.yaml"
    cfg.write_text(SLOPE.format(frames=frames, substeps=substeps, gy=-9.81 * np.sin(th),
                                gz=-9.81 * np.cos(th), integrator=integrator, z0=z0, mu=mu)
                   .replace("shot: slope", f"shot: {name}"))
    report = run_shot(cfg, tmp_path / "out")
    assert report["status"] == "ok"
    return np.load(tmp_path / "out" / name / f"{name}.npz")["positions"]


@pytest.mark.parametrize("mu", [0.8, 0.3])
def test_coulomb_friction_on_a_slope_at_one_step_a_frame(tmp_path, mu):
    """20° slope, dropped 5 cm, one backward-Euler step a frame (g h² = 17 mm a step, more
    than half the 5 mm layer: the continuous check catches the sheet every step). μ = 0.8 >
    tan 20° = 0.364: it stays (before: it slid 13 m in 2 s whatever μ, frictionless); μ =
    0.3: it slides at g (sin θ − μ cos θ) = 0.590 m/s², the acceleration of a quadratic fit
    to its travel from 1 s to 3 s (tolerance 5 %)."""
    y = bake(tmp_path, f"slope{int(mu * 10)}", mu=mu, frames=73)[:, :, 1].mean(axis=1)
    t = np.arange(len(y)) / 24.0
    late = t >= 1.0                          # landed and sliding (or resting) since 0.1 s
    if mu > np.tan(np.radians(20.0)):
        assert np.ptp(y[late]) < 1e-3
    else:
        a = 9.81 * (np.sin(np.radians(20.0)) - mu * np.cos(np.radians(20.0)))
        fit = np.polyfit(t[late], y[late], 2)
        assert -2.0 * fit[0] == pytest.approx(a, rel=0.05)     # downhill is -y


def test_friction_never_sends_a_sliding_sheet_back(tmp_path):
    """Dropped 5 cm onto a 20° slope it cannot slide down (μ = 0.8), at 4 substeps: it comes
    to rest; the linearized friction's step once launched it up the slope at 7.8 m/s."""
    pos = bake(tmp_path, "uphill", mu=0.8, substeps=4, frames=30)
    y = pos[:, :, 1].mean(axis=1)
    assert np.all(np.diff(y) <= 1e-4)          # never uphill (+y)
    assert np.abs(np.diff(y[-10:])).max() < 1e-4


@pytest.mark.parametrize("integrator", ["leapfrog", "projective"])
def test_explicit_contact_lands_instead_of_bouncing(tmp_path, integrator):
    """A sheet dropped 5 cm onto a flat floor at 16 substeps (slow arrivals: the penalty
    takes them): leapfrog bounced back to 5.4 cm (a lossless penalty), and projective
    dynamics with the implicit methods' contact stiffness threw the sheet to 834 m. It lands
    and stays within the 5 mm layer."""
    pos = bake(tmp_path, integrator, theta=0.0, substeps=16, frames=24,
               integrator=integrator)
    z = pos[:, :, 2].mean(axis=1)
    landed = np.argmax(z < 0.006)
    assert 0 < landed < 6                      # falls 4.5 cm in 0.096 s
    assert z[landed:].max() < 0.006 and pos[-1, :, 2].min() > 0.0


def test_a_vertex_on_the_layer_boundary_cannot_pass_through_a_ball():
    """A vertex left just below the layer's boundary (within the barrier's 1e-6 d tolerance,
    where the check itself leaves resting vertices) whose step ends below a ball: it is
    caught on top, as one just above the boundary is."""
    d = 0.005
    ball = Sphere([0, 0, 0.3], 0.25)
    for eps in (1e-12, 0.0, -1e-12, -1e-9):
        check = ContactProjection([ball], np.array([True]), thickness=d)
        old = State(np.array([[0.0, 0.0, 0.55 + d + eps]]), np.zeros((1, 3)), 0.0)
        new = State(np.array([[0.0, 0.0, -0.10]]), np.array([[0.0, 0.0, -3.9]]), 1 / 6)
        out = check.project(old, new, 1 / 6)
        assert out.x[0, 2] == pytest.approx(0.55 + d, abs=1e-6), eps
        assert out.v[0, 2] >= 0.0
