"""Accuracy against the true motion: the truth's convergence and window, the substep
controller keeping its tolerance, the integrator ``auto`` picks, orders where the definite
Jacobian is not the true one, and the compiled Verlet and leapfrog paths."""

from __future__ import annotations

import math

import numpy as np
import pytest
from models import G, sheet

from pipeline.checks.truth import CONVERGED, WINDOW_DRIFT, rms, stability_substeps, true_motion
from pipeline.run.stepping import step_frames
from solvers.forces import SpringSet
from solvers.integrators import choose_integrator, make_integrator
from solvers.integrators.adaptive import SAFETY, SubstepController
from solvers.mesh import TriMesh
from solvers.model import ClothModel, PinGroup, Pins
from solvers.monitor import fastest_frequency

FPS = 24.0


def hanging(res=9, k=1000.0, kd=0.001, drag=0.0):
    """The reference sheet's physics at ``res``²: 1 m, 0.1 kg, bend springs at k/10, the two
    corners of one edge pinned."""
    model = sheet(res, k=k, kd=kd, gravity=G, drag=drag, pins=[PinGroup(np.array([0, res - 1]))])
    bend = [t for t in model.terms if t.name == "bend"][0]
    bend.ks *= 0.1
    return model


def bake(model, name, frames, tolerance=None, substeps=None, monitor=False, **options):
    """Positions (frames + 1, n, 3), the Stepped run, the per-frame work and the controller
    (``monitor``: with the runner's divergence checks)."""
    from solvers.monitor import StabilityMonitor

    integ = make_integrator(name, model, StabilityMonitor(model) if monitor else None,
                            **options)
    controller = None if tolerance is None else SubstepController(integ, 1 / FPS, tolerance)
    record, works = [model.initial_state().x.copy()], []

    def keep(_f, s, w):
        record.append(s.x.copy())
        works.append(w)

    n = 1 if substeps is None else substeps
    run = step_frames(integ, model.initial_state(), 1 / (FPS * n), range(1, frames + 1), n,
                      on_frame=keep, controller=controller)
    return np.array(record), run, works, controller


@pytest.fixture(scope="module")
def truth9():
    return true_motion(hanging(9), FPS, 60)


def test_truth_is_converged_and_its_window_ends_where_the_motion_stops_being_predictable(truth9):
    t = truth9
    w = t.window
    assert 3 <= w < t.frames
    # inside the window: halving the step moves no frame by more than CONVERGED, a 1e-6 m
    # change of the start no frame by more than WINDOW_DRIFT; the next frame breaks one
    assert t.halving[:w + 1].max() <= CONVERGED and t.drift[:w + 1].max() <= WINDOW_DRIFT
    assert t.drift[w + 1] > WINDOW_DRIFT or t.halving[w + 1] > CONVERGED
    # Verlet converges to it at its order. With errors C/N² from the exact motion, runs at L
    # and 1.5 L substeps are (1 - 1/4) C/L² and (1/2.25 - 1/4) C/L² from the truth at 2 L:
    # a ratio of 3.86, and the truth itself is e(L)/3 from the exact motion
    limit = stability_substeps(hanging(9), FPS)
    assert t.substeps == 2 * limit
    e1, e2 = (t.errors(bake(hanging(9), "verlet", w, substeps=k)[0])["worst"]
              for k in (limit, 3 * limit // 2))
    assert e1 / e2 == pytest.approx((1 - 1 / 4) / (1 / 2.25 - 1 / 4), rel=0.25), (e1, e2)
    assert e1 / 3 < CONVERGED


def test_a_shot_that_comes_to_rest_is_compared_at_its_last_frame_too():
    model = hanging(5, k=200.0, kd=0.05, drag=0.8)
    t = true_motion(model, FPS, 120, to_end=True)
    assert t.at_rest and t.frames == 120
    positions = bake(model, "backward_euler", 120, substeps=4, strain_limit=0.0)[0]
    err = t.errors(positions)
    assert err["final"] is not None and err["final"] == pytest.approx(
        float(rms(positions[-1] - t.positions[-1])))


@pytest.fixture(scope="module")
def damped_truth():
    return true_motion(damped(), FPS, 48)


def damped():
    """The 9² sheet with spring damping and air drag: a perturbation of its start decays, so
    its whole motion is predictable."""
    return hanging(9, kd=0.01, drag=0.3)


@pytest.mark.parametrize("name,tolerance", [("verlet", 0.03), ("verlet", 0.001),
                                            ("leapfrog", 0.03), ("leapfrog", 0.001)])
def test_substeps_auto_keeps_its_tolerance_against_the_truth(truth9, name, tolerance):
    positions, run, works, controller = bake(hanging(9), name, truth9.window, tolerance)
    assert run.divergence is None and not controller.warnings
    assert truth9.errors(positions)["worst"] <= tolerance
    # and every frame reports what it estimated
    assert all(np.isfinite(w.error_estimate) and w.substeps >= 1 for w in works)


@pytest.mark.parametrize("tolerance", [0.03, 0.01, 0.003])
def test_backward_euler_under_substeps_auto_keeps_its_tolerance_on_a_damped_shot(
        damped_truth, tolerance):
    """Backward Euler's error is estimated by step doubling and controlled per frame. That
    holds the tolerance where the motion is predictable; on the undamped sheet's window,
    whose motion amplifies a 1e-6 m change 500-fold, errors made early grow past any local
    budget (README, Accuracy)."""
    assert damped_truth.window == damped_truth.frames
    positions, run, works, controller = bake(damped(), "backward_euler", damped_truth.frames,
                                             tolerance, strain_limit=0.0)
    assert run.divergence is None and not controller.warnings
    assert damped_truth.errors(positions)["worst"] <= tolerance
    assert all(w.substeps % 2 == 0 and w.error_estimate > 0 for w in works)


def test_a_tolerance_the_substep_cap_cannot_meet_is_a_warning_naming_the_frame():
    model = hanging(5)
    integ = make_integrator("backward_euler", model, strain_limit=0.0)
    controller = SubstepController(integ, 1 / FPS, 1e-7, max_substeps=4)
    step_frames(integ, model.initial_state(), 1 / FPS, range(1, 4), 1, controller=controller)
    frames = [f for f, _ in controller.warnings]
    assert frames == [1, 2, 3]
    assert "frame 2:" in controller.warnings[1][1] and "not met" in controller.warnings[1][1]


@pytest.mark.parametrize("name", ["leapfrog", "verlet"])
def test_the_controller_exponent_is_how_a_frames_estimate_scales(name):
    """A frame's summed estimate at n and 2n substeps (damped sheet, dampers included): it
    falls 4-fold for leapfrog too, whose declared order is 1 (the dampers' lag), so the
    controller's exponent is 2 for both; with 1 a rejection asked n·ratio substeps."""
    model = hanging(9, kd=0.05, drag=0.1)
    start = bake(model, name, 3, substeps=400)[1].state
    est = []
    for n in (400, 800, 1600):
        integ = make_integrator(name, model)
        work = []
        step_frames(integ, start, 1 / (FPS * n), [4], n,
                    on_frame=lambda f, s, w: work.append(w.error_estimate))
        est.append(work[0])
    falls = np.log2(np.array(est[:-1]) / np.array(est[1:]))
    assert np.all(np.abs(falls - 2.0) < 0.15), falls
    controller = SubstepController(make_integrator(name, model), 1 / FPS, 0.01)
    assert controller.order == 2
    controller.judge(1, 100, 4.0 * controller.budget)   # rejected: 4x its budget
    assert controller.n == math.ceil(100 * 2.0 * SAFETY)


def test_auto_picks_leapfrog_for_cloth_and_backward_euler_where_its_limit_is_too_costly():
    assert choose_integrator(hanging(9), 1 / FPS, 0.01)[0] == "leapfrog"
    assert choose_integrator(hanging(9, k=1e14), 1 / FPS, 0.01)[0] == "backward_euler"


def test_auto_prices_leapfrog_steps_by_the_kernel_the_mesh_runs_on(monkeypatch):
    """At 1 m asked backward Euler needs ~10 steps a frame: 4,000 per-vertex leapfrog steps
    or 10,000 on offset families. A 1e7 N/m grid needs ~7,100: leapfrog on a grid (its
    kernel), backward Euler where the same springs take the per-vertex kernel."""
    import solvers.integrators as integrators

    model = hanging(9, k=1e7)
    assert integrators.leapfrog_kernel(model) == "families"
    assert choose_integrator(model, 1 / FPS, 1.0)[0] == "leapfrog"
    monkeypatch.setattr(integrators, "leapfrog_kernel", lambda _model: "vertices")
    assert choose_integrator(model, 1 / FPS, 1.0)[0] == "backward_euler"


def test_a_1e9_sheet_under_substeps_auto_falls_as_the_true_motion():
    """1e9 N/m on a 5² sheet: auto takes leapfrog at its (tiny) stability step and follows the
    truth, where backward Euler at one step a frame falls in slow motion."""
    model = hanging(5, k=1e9)
    truth = true_motion(model, FPS, 3)
    frames = truth.window
    assert frames >= 2
    assert choose_integrator(model, 1 / FPS, 0.01)[0] == "leapfrog"
    positions, run, _, controller = bake(model, "leapfrog", frames, 0.01)
    assert run.divergence is None and not controller.warnings
    assert truth.errors(positions)["worst"] <= 0.001
    slow = truth.errors(bake(model, "backward_euler", frames, substeps=1)[0])["worst"]
    assert slow > 0.01


def test_bdf2_is_second_order_on_a_sheet_whose_springs_compress():
    """On a 7² sheet at 20 N/m the compressed springs make the definite Jacobian differ from
    the true one: one linearized solve a step is first order there; a chord correction
    reusing the factorization restores the declared order 2."""
    def run(n, **options):
        model = hanging(7, k=20.0)
        integ = make_integrator("bdf2", model, strain_limit=0.0, **options)
        s = model.initial_state()
        for _ in range(n):
            s = integ.step(s, 0.5 / n)
        return s.x

    ref = run(6144, corrections=3)
    ns = (96, 192, 384)

    def order(**options):
        errs = [float(rms(run(n, **options) - ref)) for n in ns]
        return -np.polyfit(np.log(ns), np.log(errs), 1)[0]

    assert order(corrections=1) > 1.85
    assert order(corrections=0) < 1.5


def test_compiled_verlet_frames_match_its_steps():
    model = hanging(9)
    h, n = 1 / (FPS * 200), 200
    fast = make_integrator("verlet", model)
    assert fast._gather is not None
    whole = fast.advance(model.initial_state(), h, n)
    slow = make_integrator("verlet", model)
    s = model.initial_state()
    for _ in range(n):
        s = slow.step(s, h)
    assert np.abs(whole.x - s.x).max() < 1e-12 and np.abs(whole.v - s.v).max() < 1e-9
    assert fast.counters()["n_steps"] == n


def test_compiled_leapfrog_frames_match_its_steps_and_resume_from_a_checkpoint():
    """The one-pass kernel (reassociated sums, fused multiply-adds) takes the numpy steps'
    path to round-off; a checkpoint of its carried accelerations resumes bit for bit."""
    model = hanging(9)
    h, n = 1 / (FPS * 200), 200
    fast = make_integrator("leapfrog", model)
    assert fast._gather is not None
    whole = fast.advance(model.initial_state(), h, n)
    slow = make_integrator("leapfrog", model)
    s = model.initial_state()
    estimated = 0.0
    for _ in range(n):
        s = slow.step(s, h)
        estimated += slow.error_estimate
    assert np.abs(whole.x - s.x).max() < 1e-12 and np.abs(whole.v - s.v).max() < 1e-9
    assert fast.frame_error == pytest.approx(estimated, rel=1e-6)
    saved = fast.get_state(whole)
    again = make_integrator("leapfrog", model)
    again.set_state(saved, whole)
    a = fast.advance(whole, h, n)
    b = again.advance(whole, h, n)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.v, b.v)


def test_a_grids_springs_fall_into_six_offset_families_and_a_shuffled_mesh_has_none():
    """The family kernel's layout: a 7 x 7 grid's springs sit at offsets 1, 2 (along a row),
    6, 7, 8 (shear and structural across rows) and 14 (bend across two rows), each spring in
    one slot with its constants; two springs on one pair take two families of one offset;
    the same springs on shuffled vertex numbers scatter over many offsets (None: the
    per-vertex kernel takes them)."""
    from solvers.integrators.explicit import offset_families

    g = make_integrator("leapfrog", hanging(7, kd=0.01))._gather
    off, kl, ks, kd = g.families()
    assert sorted(off.tolist()) == [1, 2, 6, 7, 8, 14]
    assert np.count_nonzero(ks) == len(g.ei)
    assert kl.sum() == pytest.approx(float(np.sum(g.ks * g.l0)), rel=1e-14)
    assert kd.sum() == pytest.approx(float(np.sum(g.kd)), rel=1e-14)
    one = np.ones(3)
    twice = offset_families(np.array([0, 1, 1]), np.array([1, 0, 2]), one, one * [1, 2, 3],
                            one, 3)
    assert twice[0].tolist() == [1, 1] and twice[2].tolist() == [[1, 3, 0], [2, 0, 0]]
    perm = np.random.default_rng(0).permutation(len(g.inv_m))
    assert offset_families(perm[g.ei], perm[g.ej], g.l0, g.ks, g.kd, len(perm)) is None


def test_family_kernel_takes_the_per_vertex_kernels_and_the_numpy_steps_path():
    """On a damped, dragged 9 x 9 sheet in motion the family kernel (structure of arrays,
    each spring once) gives the per-vertex kernel's and the numpy steps' positions and
    estimates to round-off, and the same bytes on one thread as on two."""
    from models import perturbed

    model = hanging(9, kd=0.05, drag=0.5)
    start = perturbed(model, dx=0.002, dv=0.3)
    h, n = 1 / (FPS * 300), 300
    runs = {}
    for path in ("families", "slots"):
        integ = make_integrator("leapfrog", model)
        if path == "slots":
            integ._gather._families = ()
        else:
            assert integ._gather.families() is not None
        s = integ.advance(start, h, n)
        runs[path] = (integ.advance(s, h, n), integ.frame_error)
    slow = make_integrator("leapfrog", model)
    s, estimated = start, 0.0
    for k in range(2 * n):
        s = slow.step(s, h)
        estimated += slow.error_estimate if k >= n else 0.0
    for path, (end, frame_error) in runs.items():
        assert np.abs(end.x - s.x).max() < 1e-12, path
        assert np.abs(end.v - s.v).max() < 1e-9, path
        assert frame_error == pytest.approx(estimated, rel=1e-6), path
    numba = pytest.importorskip("numba")
    threads = numba.get_num_threads()
    ends = []
    try:
        for count in sorted({1, min(2, numba.config.NUMBA_NUM_THREADS)}):
            numba.set_num_threads(count)
            ends.append(make_integrator("leapfrog", model).advance(start, h, n).x)
    finally:
        numba.set_num_threads(threads)
    assert all(np.array_equal(ends[0], e) for e in ends)


def _compiled_takes_the_numpy_steps_path(model, start, h=1 / (FPS * 300), n=300):
    """Two compiled frames of ``n`` leapfrog steps from ``start`` against ``2 n`` numpy steps:
    positions to 1e-12 m, velocities to 1e-9 m/s, the second frame's estimate to 1e-6;
    returns the compiled end state."""
    fast = make_integrator("leapfrog", model)
    end = fast.advance(fast.advance(start, h, n), h, n)
    slow = make_integrator("leapfrog", model)
    s, estimated = start, 0.0
    for k in range(2 * n):
        s = slow.step(s, h)
        estimated += slow.error_estimate if k >= n else 0.0
    assert np.abs(end.x - s.x).max() < 1e-12 and np.abs(end.v - s.v).max() < 1e-9
    assert fast.frame_error == pytest.approx(estimated, rel=1e-6)
    return end


def test_compiled_leapfrog_with_discrete_shell_hinges_takes_the_numpy_steps_path():
    """A mesh garment bends by hinges (``HingeBending``), which kept it on the numpy steps
    (2.9 ms a step on a 1,536-vertex Blender grid): the per-vertex kernel now takes the
    hinges (a pass over them a step, each vertex summing its corners) and gives the numpy
    steps' positions and estimates to round-off, the fold-rate damper included; a plastic
    hinge set (its rest angles creep between steps) keeps the numpy steps."""
    from models import perturbed

    from solvers.fem import HingeBending
    from solvers.integrators import leapfrog_kernel
    from solvers.mesh import interior_hinges

    base = sheet(9, k=1000.0, kd=0.05, gravity=G, drag=0.5, sets=("structural", "shear"),
                 pins=[PinGroup(np.array([0, 8]))])
    hinges = interior_hinges(base.mesh.triangles)
    bend = HingeBending(hinges, base.mesh.rest, 2e-4, damping=0.02)
    model = ClothModel(base.mesh, base.mass, base.terms + (bend,), base.pins)
    assert leapfrog_kernel(model) == "vertices"
    start = perturbed(model, dx=0.002, dv=0.3)
    h, n = 1 / (FPS * 300), 300
    end = _compiled_takes_the_numpy_steps_path(model, start, h, n)
    moved = np.abs(end.x - start.x).max()
    assert moved > 1e-3        # (the bending acts: without it the sheet ends elsewhere)
    plain = ClothModel(base.mesh, base.mass, base.terms, base.pins)
    other = make_integrator("leapfrog", plain).advance(make_integrator("leapfrog", plain)
                                                       .advance(start, h, n), h, n)
    assert np.abs(other.x - end.x).max() > 1e-6
    plastic = HingeBending(hinges, base.mesh.rest, 2e-4, yield_angle=0.1, rate=1.0)
    soft = ClothModel(base.mesh, base.mass, base.terms + (plastic,), base.pins)
    assert leapfrog_kernel(soft) is None


def test_compiled_leapfrog_with_wind_takes_the_numpy_steps_path():
    """Wind (a keyed, gusting velocity) kept a sheet on the numpy steps; the per-vertex
    kernel now takes it (the wind at each step's end time, its relative-velocity term with
    the dampers) and gives the numpy steps' positions and estimates to round-off."""
    from models import perturbed

    from solvers.integrators import leapfrog_kernel

    def wind(t):
        return np.array([3.0 + 2.0 * np.sin(7.0 * t), 1.0, 0.5 * np.cos(3.0 * t)])

    model = sheet(9, k=1000.0, kd=0.05, gravity=G, drag=0.5, wind=wind, wind_coefficient=0.8,
                  pins=[PinGroup(np.array([0, 8]))])
    assert leapfrog_kernel(model) == "vertices"
    start = perturbed(model, dx=0.002, dv=0.3)
    h, n = 1 / (FPS * 300), 300
    end = _compiled_takes_the_numpy_steps_path(model, start, h, n)
    calm = sheet(9, k=1000.0, kd=0.05, gravity=G, drag=0.5, pins=[PinGroup(np.array([0, 8]))])
    still = make_integrator("leapfrog", calm).advance(start, h, 2 * n)
    assert np.abs(still.x - end.x).max() > 1e-3      # the wind moves it


def test_leapfrog_is_second_order_without_dampers_and_first_order_with_them():
    """Its declared order is 1: the springs' dampers lag half a step. Undamped, it is
    velocity Verlet (order 2); air drag, taken at the step's end velocity, keeps order 2
    (taken half a step late it was first order and 60x the error: 0.79 mm from the truth at
    1 mm asked on a soft sheet with drag, est. 0.11 mm; now 0.013 mm); with the reference
    sheet's light damping the first-order term is so small that its error at the stability
    limit equals Verlet's."""
    def slope(model, ns, t_end=0.25):
        ref_model = model
        ref = make_integrator("verlet", ref_model)
        s = model.initial_state()
        for _ in range(8 * ns[-1]):
            s = ref.step(s, t_end / (8 * ns[-1]))
        errs = []
        for n in ns:
            integ = make_integrator("leapfrog", model)
            x = integ.advance(model.initial_state(), t_end / n, n).x
            errs.append(float(rms(x - s.x)))
        return -np.polyfit(np.log(ns), np.log(errs), 1)[0], errs

    undamped, _ = slope(hanging(5, kd=0.0), (400, 800, 1600))
    assert abs(undamped - 2.0) < 0.1
    dragged, _ = slope(hanging(5, kd=0.0, drag=2.0), (400, 800, 1600))
    assert abs(dragged - 2.0) < 0.1
    damped_order, _ = slope(hanging(5, kd=0.05), (1600, 3200, 6400))
    assert abs(damped_order - 1.0) < 0.1
    truth = true_motion(hanging(9), FPS, 10)
    limit = stability_substeps(hanging(9), FPS)
    errors = [truth.errors(bake(hanging(9), name, truth.window, substeps=limit)[0])["worst"]
              for name in ("leapfrog", "verlet")]
    assert errors[0] == pytest.approx(errors[1], rel=0.05)


def test_fastest_frequency_of_a_chain_is_the_closed_form():
    """A chain of N free masses m between two pinned ends, springs k: the fastest mode has
    ω = 2 √(k/m) sin(Nπ / (2(N + 1)))."""
    N, m, k = 12, 0.01, 50.0
    x = np.zeros((N + 2, 3))
    x[:, 0] = np.arange(N + 2) * 0.1
    edges = np.array([[i, i + 1] for i in range(N + 1)])
    mesh = TriMesh(x, np.array([[0, 1, 2]]))
    springs = SpringSet.at_rest("structural", edges, x, k, 0.0)
    model = ClothModel(mesh, np.full(N + 2, m), (springs,), Pins(x, [PinGroup([0, N + 1])]))
    omega, _ = fastest_frequency(model, x)
    exact = 2 * math.sqrt(k / m) * math.sin(N * math.pi / (2 * (N + 1)))
    # the Rayleigh quotient approaches from below
    assert exact * (1 - 1e-3) < omega <= exact * (1 + 1e-9)


@pytest.mark.parametrize("c", [0.0, 2.0, 10.0, 40.0])
def test_dampers_shrink_leapfrogs_stable_step_as_the_closed_form_says(c):
    """m u'' = -k u - c u' (ζ = c / 2√(km)): ``mode_damping`` gives ζ, and leapfrog is
    stable just under ``h ω = 2 (√(1 + ζ²) - ζ)`` and grows just over it (ζ = 0.5: 1.24,
    where the undamped limit 2 diverged)."""
    from models import spring_mass

    from solvers.monitor import damped_extent, mode_damping

    m, k = 1.0, 100.0
    model = spring_mass(m, k, c)
    x = model.mesh.rest.copy()
    x[1, 0] += 0.01
    omega, mode = fastest_frequency(model, x)
    assert omega == pytest.approx(10.0, rel=1e-6)
    zeta = mode_damping(model, x, np.zeros_like(x), 0.0, mode, omega)
    assert zeta == pytest.approx(c / (2 * math.sqrt(k * m)), rel=1e-6, abs=1e-12)
    limit = 2.0 * damped_extent(zeta) / omega

    def amplitude(h, steps=4000):
        integ = make_integrator("leapfrog", model)
        s = model.initial_state(x=x)
        for _ in range(steps):
            s = integ.step(s, h)
        return abs(s.x[1, 0] - 1.0) + abs(s.v[1, 0]) / omega

    assert amplitude(0.98 * limit) < 0.011
    assert amplitude(1.02 * limit, 400) > 0.1   # ten times its start


def test_substeps_auto_on_damped_cloth_needs_no_redone_frames(monkeypatch):
    """At 10 % of the springs' critical damping the floor without the dampers diverged every
    frame (each then redone at twice the substeps). A floor that is still wrong (here: the
    dampers ignored) diverges once: later frames start at the count that worked."""
    from solvers.integrators import adaptive

    model = hanging(9, kd=0.2)
    _, run, works, controller = bake(model, "leapfrog", 12, tolerance=0.01, monitor=True)
    assert run.divergence is None and controller.rejected == 0 and not controller.warnings
    assert all(w.attempts == 1 for w in works)
    floor = works[0].substeps
    monkeypatch.setattr(adaptive, "damped_extent", lambda zeta: 1.0)
    _, run, works, controller = bake(model, "leapfrog", 12, tolerance=0.01, monitor=True)
    assert run.divergence is None and controller.rejected == 1 and controller.floor_scale > 1
    assert works[0].attempts == 2 and all(w.attempts == 1 for w in works[1:])
    assert all(w.substeps > floor for w in works)
    # without the monitor the unstable frame is judged on its (huge, finite) estimate: the
    # redone frame takes at most MAX_GROWTH times the substeps (it asked for the cap, 2²⁰)
    _, run, works, controller = bake(model, "leapfrog", 3, tolerance=0.01)
    assert works[0].substeps <= adaptive.MAX_GROWTH * 0.8 * floor


# --------------------------------------------------------------- config, report, bench
def _load(tiny_shot, *overrides):
    from pipeline.config import load_config

    return load_config(tiny_shot, list(overrides))


def test_substeps_auto_defaults_to_the_integrator_auto(tiny_shot):
    cfg = _load(tiny_shot, "substeps=auto", "integrator={error_tolerance: 0.002}")
    assert cfg.integrator.name == "auto" and cfg.integrator.error_tolerance == 0.002
    assert _load(tiny_shot, "substeps=auto", "integrator={name: backward_euler}"
                 ).integrator.tolerance_or_default == 0.01


def test_an_implicit_method_under_substeps_auto_is_told_before_the_bake(tiny_shot, tmp_path):
    """Backward Euler keeps a tolerance on swinging cloth only with hundreds to thousands of
    halved steps a frame (20 s a frame on the hanging sheet, where leapfrog takes 13 ms): the
    scene says so, and says what auto would take, as `muslin validate` does, and `muslin run`
    says it once, before the bake. Where auto would take leapfrog only: not for fixed
    substeps, a method auto could take itself, or cloth so stiff that the implicit steps are
    the cheaper (auto's own backward Euler there)."""
    from click.testing import CliRunner

    from pipeline.api import load_shot
    from pipeline.cli import main

    def advice(*overrides):
        return [w for w in load_shot(tiny_shot, overrides).scene.warnings
                if "substeps: auto" in w]

    for name in ("backward_euler", "implicit_euler_newton"):
        (said,) = advice("substeps=auto", f"integrator={{name: {name}}}")
        assert name in said and "auto would choose leapfrog" in said
    stiff = "garments.0.material.springs.structural.stiffness=1e13"
    assert choose_integrator(load_shot(tiny_shot, [stiff]).scene.model, 1 / FPS,
                             0.01)[0] == "backward_euler"
    for quiet in (["substeps=auto", "integrator={}"],
                  ["substeps=auto", "integrator={name: leapfrog}"],
                  ["integrator={name: backward_euler}"],
                  ["substeps=auto", "integrator={name: implicit_euler_newton}", stiff]):
        assert advice(*quiet) == []
    be = ["--set", "substeps=auto", "--set", "integrator={name: backward_euler}"]
    result = CliRunner().invoke(main, ["validate", str(tiny_shot), *be])
    assert result.exit_code == 0 and "auto would choose leapfrog" in result.output
    result = CliRunner().invoke(main, ["run", str(tiny_shot), *be, "--set", "frames.end=2",
                                       "--out", str(tmp_path / "out"), "--quiet"])
    assert result.exit_code == 0
    assert result.output.count("auto would choose leapfrog") == 1


@pytest.mark.parametrize("overrides,where,says", [
    (["integrator={name: backward_euler, error_tolerance: 0.01}"], "integrator.error_tolerance",
     "substeps: auto only"),
    (["integrator={name: auto}"], "integrator.name", "chooses the method for substeps: auto"),
    (["substeps=auto", "integrator={name: bdf2}"], "substeps", "bdf2 has none"),
    (["substeps=auto", "integrator={error_tolerance: -1}"], "integrator", "greater than 0"),
])
def test_error_control_settings_that_cannot_work_are_config_errors(tiny_shot, overrides, where,
                                                                   says):
    from pipeline.config import ConfigError

    with pytest.raises(ConfigError) as exc:
        _load(tiny_shot, *overrides)
    assert where in str(exc.value) and says in str(exc.value)


def test_report_has_the_error_control_and_each_frames_estimate(tiny_shot, tmp_path):
    import json

    from pipeline.api import run_shot

    report = run_shot(tiny_shot, tmp_path / "out", overrides=["substeps=auto", "integrator={}"])
    assert report["status"] == "ok"
    ec = report["error_control"]
    assert ec["integrator"] == "leapfrog" and ec["tolerance"] == 0.01 and "leapfrog" in \
        ec["chosen_because"]
    frames = report["per_frame"][1:]
    assert all(f["substeps"] >= ec["substeps"]["min"] > 1 and f["error_estimate"] > 0
               for f in frames)
    assert report["per_frame"][0]["error_estimate"] is None
    on_disk = json.loads((tmp_path / "out" / "tiny" / "report.json").read_text())
    assert on_disk["error_control"] == ec


PLASTIC_SHOT = """\
shot: plastic
fps: 24
frames: {start: 1, end: 4}
substeps: auto
integrator: {name: backward_euler}
garments:
  - name: sheet
    grid: {size: [1.0, 1.0], resolution: [9, 9], origin: [0.0, 0.0, 1.0]}
    material:
      preset: wool
      model: continuum
      continuum: {damping: 0.002, plasticity: {yield_angle: 0.05, rate: 5.0}}
    pins: [{corner: [x_min, y_max]}, {corner: [x_max, y_max]}]
outputs: [npz]
"""


def test_frames_taken_twice_leave_the_plastic_creep_of_the_kept_steps_only(tmp_path):
    """Step doubling takes each frame twice and a rejected frame is redone: each pass starts
    from the rest angles of the frame's start, so the creep is that of the kept substeps
    replayed alone (it set 0.129 rad where those give 0.075)."""
    from pipeline.api import load_shot

    path = tmp_path / "plastic.yaml"
    path.write_text(PLASTIC_SHOT)

    def rest_angles(scene):
        return np.concatenate([t.rest_angle for t in scene.model.terms if t.plastic])

    scene = load_shot(path).scene
    integ = scene.make_integrator()
    controller = scene.make_controller(integ)
    kept = []
    run = step_frames(integ, scene.model.initial_state(t=0.0), 1 / FPS, range(2, 5), 1,
                      scene.time_of, lambda f, s, w: kept.append(w.substeps), controller)
    assert controller.doubling and integ.n_steps > sum(kept)   # frames were taken twice
    replay = load_shot(path).scene
    again = replay.make_integrator()
    state = replay.model.initial_state(t=0.0)
    for frame, n in zip(range(2, 5), kept, strict=True):
        state = step_frames(again, state, 1 / (FPS * n), [frame], n, replay.time_of).state
    assert np.abs(rest_angles(scene)).max() > 0.05 + 1e-3   # it did creep
    assert np.array_equal(rest_angles(scene), rest_angles(replay))
    assert np.array_equal(run.state.x, state.x)


def test_truth_cache_is_reused_only_for_the_same_model_and_frames(tmp_path):
    cache = tmp_path / "truth.npz"
    first = true_motion(hanging(5), FPS, 6, cache=cache)
    again = true_motion(hanging(5), FPS, 6, cache=cache)
    assert not first.cached and again.cached
    assert np.array_equal(again.positions, first.positions) and again.window == first.window
    # another damping, another frame count: computed afresh (and the file replaced)
    other = true_motion(hanging(5, kd=0.01), FPS, 6, cache=cache)
    assert not other.cached and not np.array_equal(other.positions, first.positions)
    longer = true_motion(hanging(5, kd=0.01), FPS, 8, cache=cache)
    assert not longer.cached and true_motion(hanging(5, kd=0.01), FPS, 8, cache=cache).cached


def test_truth_resolution_is_a_third_of_its_halving():
    """The finer run's error, by Richardson for a second-order method, against the truth
    of a run at four times its substeps."""
    model = hanging(5)
    truth = true_motion(model, FPS, 6)
    w = truth.window
    assert truth.resolution == pytest.approx(truth.halving[:w + 1].max() / 3)
    finer = true_motion(model, FPS, 6, substeps=4 * truth.substeps)
    own = rms(truth.positions[1:w + 1] - finer.positions[1:w + 1]).max()
    assert 0.5 * truth.resolution < own < 1.5 * truth.resolution


def test_time_at_error_takes_the_first_row_that_reaches_it():
    from pipeline.checks.work_precision import time_at_error

    def rows(*pts):
        return [{"ms_per_frame": t, "error_m": e} for t, e in pts]

    assert time_at_error(rows((1.0, 0.005), (2.0, 0.02), (3.0, 0.008)), 0.01) == 1.0
    # between a row above the target and the next one under it: log-log interpolation
    t = time_at_error(rows((1.0, 0.1), (10.0, 0.001)), 0.01)
    assert t == pytest.approx(10 ** 0.5)
    assert time_at_error(rows((1.0, 0.1), (2.0, 0.05)), 0.01) is None


def test_ratios_count_an_unresolved_error_at_the_truths_resolution():
    """A run as fine as the truth (error 0, or under its resolution) gives "at least" the
    ratio at the resolution, not a division by zero or a 1e5-fold claim."""
    from pipeline.checks.work_precision import COLUMNS, ratios

    def row(method, ms, err, **kw):
        r = dict.fromkeys(COLUMNS, "")
        r.update(size=9, stiffness_n_m=1000.0, method=method, status="ok", ms_per_frame=ms,
                 error_m=err, resolution_m=1e-5, **kw)
        return r

    rows = [row("verlet", 5.0, 0.0, substeps=96), row("leapfrog", 4.0, 2e-6, substeps=48),
            row("blender", 6.0, 0.1, substeps=5), row("blender", 20.0, 0.005, substeps=20)]
    text = "\n".join(ratios(rows))
    assert "at least 10000.0 x lower error (below the truth's resolution, 0.01 mm)" in text
    assert "Blender reaches 10 mm at" in text


def test_work_precision_bench_without_blender(tmp_path, monkeypatch):
    import sys

    from pipeline.checks import work_precision

    # a Python without bpy is found out before any bake, and the bench runs without Blender
    monkeypatch.setenv(work_precision.BLENDER_ENV, sys.executable)
    lines = []
    rows = work_precision.main(sizes=(5,), out_dir=tmp_path, echo=lines.append)
    assert any("Blender: not run" in line and "cannot import bpy" in line for line in lines)
    assert (tmp_path / "work_precision.csv").is_file()
    assert (tmp_path / "work_precision.png").stat().st_size > 0
    methods = {r["method"] for r in rows}
    assert {"backward_euler", "bdf2", "verlet", "leapfrog", "auto"} <= methods
    assert "blender" not in methods
    # every run that finished has an error against the truth, and auto keeps its tolerances
    assert all(r["error_m"] != "" for r in rows if r["status"] == "ok")
    # Verlet at the truth's own step is the truth: noted as unresolved, not as exact
    same = [r for r in rows if r["method"] == "verlet" and r["error_m"] < r["resolution_m"]]
    assert same and all("below the truth's resolution" in r["note"] for r in same)
    assert all(r["error_m"] <= r["tolerance_m"] for r in rows if r["method"] == "auto")


def test_the_budget_row_runs_xpbd_at_blender_q5s_cost(monkeypatch):
    """"At Blender q5's cost" is measured at that cost: xpbd's substeps are priced by its
    ladder row nearest the budget in log cost (320 steps in 200 ms, against 160 in 100 ms,
    for 150 ms), 150 ms × 320 / 200 ms = 240 substeps; no row without a q5 row, nor where the
    count is already a ladder row."""
    from pipeline.checks import work_precision as wp

    calls = []
    monkeypatch.setattr(wp, "_row", lambda *args, **kw: calls.append((args, kw)) or "row")

    def row(method, substeps, ms):
        r = dict.fromkeys(wp.COLUMNS, "")
        r.update(method=method, substeps=substeps, ms_per_frame=ms, status="ok")
        return r

    mine = [row("xpbd", 160, 100.0), row("xpbd", 320, 200.0), row("leapfrog", 500, 120.0)]
    assert wp.budget_row(9, None, mine, [row("blender", 5, 150.0)], 1000.0) == "row"
    (args, kw), = calls
    assert args == (9, 1000.0, None, "xpbd", "xpbd", 240, {}, None)
    assert kw["note"] == "substeps priced at Blender q5's 150 ms"
    assert wp.budget_row(9, None, mine, [row("blender", 10, 150.0)], 1000.0) is None
    assert wp.budget_row(9, None, mine, [row("blender", 5, 200.0)], 1000.0) is None  # 320
    assert len(calls) == 1
