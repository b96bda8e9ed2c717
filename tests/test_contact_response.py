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


# --------------------------------------------------------------------------- deforming bodies
def _slab(shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 4 × 4 × 0.2 m box whose top face is z = 0, shifted by ``shift`` (k, 3) at each
    sample: (triangles (12, 3) facing out, points (k, 8, 3))."""
    corners = np.array([[x, y, z] for z in (-0.2, 0.0) for y in (-2.0, 2.0) for x in (-2.0, 2.0)])
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    tris = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return tris, corners[None] + np.asarray(shift, float)[:, None, :]


def bake_on_body(tmp_path: Path, name: str, *, mu: float, speed: float = 0.0, frames=73,
                 theta=20.0) -> tuple[np.ndarray, np.ndarray]:
    """As ``bake``, at one backward-Euler step a frame, with the floor a deforming mesh (a
    slab of time-sampled points, moving along +x at ``speed`` m/s): (positions, the slab's
    x shift at each frame)."""
    from pipeline.io.animation import PointSamples, write_usd_point_samples

    samples = np.arange(1.0, frames + 2.0)
    shift = np.zeros((len(samples), 3))
    shift[:, 0] = speed * (samples - 1) / 24.0
    tris, points = _slab(shift)
    write_usd_point_samples(tmp_path / f"{name}.usda", tris, PointSamples(samples, points), 24.0)
    th = np.radians(theta)
    text = SLOPE.format(frames=frames, substeps=1, gy=-9.81 * np.sin(th),
                        gz=-9.81 * np.cos(th), integrator="backward_euler", z0=0.05, mu=mu)
    text = text.replace("shot: slope", f"shot: {name}").replace(
        "{name: floor, type: plane, point: [0, 0, 0], normal: [0, 0, 1]",
        f"{{name: floor, type: mesh, path: {name}.usda")
    cfg = tmp_path / f"{name}.yaml"
    cfg.write_text(text)
    report = run_shot(cfg, tmp_path / "out")
    assert report["status"] == "ok"
    return np.load(tmp_path / "out" / name / f"{name}.npz")["positions"], shift[:, 0]


@pytest.mark.parametrize("mu", [0.8, 0.3])
def test_coulomb_friction_on_a_deforming_body(tmp_path, mu):
    """The slope of ``test_coulomb_friction_on_a_slope_at_one_step_a_frame`` with the floor a
    deforming mesh (a slab whose points are time-sampled), caught by the continuous check
    against its moving triangles as it lands: μ = 0.3 lets it slide at g (sin θ − μ cos θ) =
    0.590 m/s² (5 %); μ = 0.8 holds it. Before, a caught vertex was stuck to its triangle
    whatever μ while its velocity kept sliding, and the bake diverged at frame 48.

    Held, it rests inside the contact layer (the mesh's distance puts it a rounding error
    inside the layer's boundary, where the plane's puts it on it, so the penalty, not the
    continuous check, holds it), where static friction is the penalty's regularized one: a
    stiff damper η, which creeps at about the tangential load over η (1.4 mm/s here): at
    most 4 mm over the 2 s, against 1.2 m had it slid at μ = 0.3's rate."""
    pos, _ = bake_on_body(tmp_path, f"body{int(mu * 10)}", mu=mu)
    y = pos[:, :, 1].mean(axis=1)
    t = np.arange(len(y)) / 24.0
    late = t >= 1.0
    if mu > np.tan(np.radians(20.0)):
        assert np.ptp(y[late]) < 4e-3
    else:
        a = 9.81 * (np.sin(np.radians(20.0)) - mu * np.cos(np.radians(20.0)))
        fit = np.polyfit(t[late], y[late], 2)
        assert -2.0 * fit[0] == pytest.approx(a, rel=0.05)


def test_friction_on_a_moving_body_acts_on_the_relative_motion(tmp_path):
    """The same slab moving along +x at 0.5 m/s under the sheet (μ = 0.3): friction carries
    the sheet along x with the slab (its x travel from 1 s to 3 s within 2 cm of the slab's
    1 m) while it slides downhill at the static slab's 0.590 m/s² (5 %): Coulomb's law on
    the motion relative to the surface, the same in the slab's moving frame."""
    pos, shift = bake_on_body(tmp_path, "conveyor", mu=0.3, speed=0.5)
    t = np.arange(len(pos)) / 24.0
    late = t >= 1.0
    x = pos[:, :, 0].mean(axis=1)
    travel = x[late][-1] - x[late][0]
    assert travel == pytest.approx(shift[late.nonzero()[0][-1]] - shift[late.nonzero()[0][0]],
                                   abs=0.02)
    a = 9.81 * (np.sin(np.radians(20.0)) - 0.3 * np.cos(np.radians(20.0)))
    fit = np.polyfit(t[late], pos[:, :, 1].mean(axis=1)[late], 2)
    assert -2.0 * fit[0] == pytest.approx(a, rel=0.05)


BALL_DROP = """\
shot: ball_drop
fps: 24
frames: {start: 1, end: 36}
integrator: {name: backward_euler}
garments:
  - name: sheet
    grid: {size: [0.8, 0.8], resolution: [21, 21], origin: [-0.4, -0.4, 0.6], plane: xy}
    material: {preset: cotton}
colliders:
  - {name: ball, type: sphere, center: [0, 0, 0.3], radius: 0.2, friction: 0.3}
outputs: [npz]
"""


def test_a_sheet_caught_on_a_ball_at_one_step_a_frame_keeps_its_strain_limit(tmp_path):
    """A cotton sheet dropped on a ball at one step a frame (the default): the continuous
    check stops each vertex where its straight path meets the ball, which on the ball's
    slope puts neighbours 1 / cos of the slope apart; the strain limit ran before it, so
    the springs it stretched stayed stretched (88 % by frame 7, and the bake diverged at
    frame 8). Now the limit and the check run again on what the check moved: the structural
    springs stay within the 10 % limit (1 % over at most, the check having the last word)
    and no vertex is ever inside the ball."""
    cfg = tmp_path / "ball_drop.yaml"
    cfg.write_text(BALL_DROP)
    report = run_shot(cfg, tmp_path / "out")
    assert report["status"] == "ok"
    pos = np.load(tmp_path / "out" / "ball_drop" / "ball_drop.npz")["positions"]
    from pipeline.config import load_config
    from pipeline.scene.build import build_scene

    scene = build_scene(load_config(cfg), str(cfg))
    st = next(t for t in scene.model.terms if t.name == "structural")
    length = np.linalg.norm(pos[:, st.edges[:, 0]] - pos[:, st.edges[:, 1]], axis=2)
    assert (length / st.l0).max() <= 1.1 * 1.01
    assert np.linalg.norm(pos - [0.0, 0.0, 0.3], axis=2).min() >= 0.2 - 1e-6


AUTO_BALL = """\
shot: auto_ball
fps: 24
frames: {start: 1, end: 9}
substeps: auto
garments:
  - name: sheet
    grid: {size: [1, 1], resolution: [9, 9], origin: [-0.5, -0.5, 0.6]}
    material:
      density: 0.1
      springs: {structural: {stiffness: 1000}, shear: {stiffness: 1000}, bend: {stiffness: 100}}
colliders:
  - {name: ball, type: sphere, center: [0, 0, 0.3], radius: 0.25, thickness: 0.008}
outputs: [npz]
"""


@pytest.mark.parametrize("integrator", ["auto", "leapfrog"])
def test_substeps_auto_with_a_collider_sizes_contact_for_the_steps_it_takes(tmp_path,
                                                                          integrator):
    """``substeps: auto`` and a collider: with the default integrator ``auto`` the build
    crashed (KeyError 'auto' sizing the contact); with leapfrog the penalty was sized for a
    whole frame, 5,000x too soft for the ~80 substeps taken, and the sheet lay on the bare
    ball (0.2500 m from its centre), its 8 mm contact layer lost. Now sized for the step at
    the stability limit: the sheet rests in the layer, as at fixed substeps (0.257 m)."""
    cfg = tmp_path / "auto_ball.yaml"
    cfg.write_text(AUTO_BALL.replace("substeps: auto", f"substeps: auto\nintegrator: {{name: "
                                     f"{integrator}}}"))
    report = run_shot(cfg, tmp_path / "out")
    assert report["status"] == "ok"
    pos = np.load(tmp_path / "out" / "auto_ball" / "auto_ball.npz")["positions"]
    gap = np.linalg.norm(pos - [0.0, 0.0, 0.3], axis=2).min(axis=1) - 0.25
    assert gap[5:9].min() > 0.5 * 0.008
