"""The one stepping loop (``pipeline.run.stepping.step_frames``): exact frame times, the
frame and substep of a divergence, the per-frame callback and solver work, time spent in the
steps only; and the shot runner, the bench and the studies stepping through it."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from models import G, particles, perturbed, sheet, sheet_shot

from pipeline.checks import bench
from pipeline.checks.study_runs import run_integrator
from pipeline.config import load_config
from pipeline.run.runner import run_shot, simulate
from pipeline.run.stepping import step_frames
from pipeline.scene.build import build_scene
from solvers.integrators import make_integrator
from solvers.model import PinGroup
from solvers.monitor import DivergenceError

FPS, SUBSTEPS = 24.0, 3
H = 1.0 / (FPS * SUBSTEPS)   # s


def frame_time(frame: int) -> float:
    return frame / FPS


class TripAt:
    """A monitor that reports a divergence at one step (0-based), after ``delay`` s."""

    def __init__(self, step: int, delay: float = 0.0):
        self.step, self.delay = step, delay

    def check(self, state, step, dt, integrator):
        if step == self.step:
            time.sleep(self.delay)
            raise DivergenceError(step, state.t, "strain", "tripped on purpose", 0.5, dt, None)


def test_frame_times_are_exact_and_steps_continue_between_them():
    model = particles()
    integ = make_integrator("symplectic_euler", model)
    times, sums = [], []
    t_sum = 0.0

    def on_frame(frame, state, work):
        nonlocal t_sum
        for _ in range(SUBSTEPS):
            t_sum += H
        times.append(state.t)
        sums.append(t_sum)

    frames = range(1, 25)
    run = step_frames(integ, model.initial_state(), H, frames, SUBSTEPS, frame_time, on_frame)
    assert times == [frame_time(f) for f in frames]      # exactly, not approximately
    # which they would not be from the steps alone: the additions of h drift
    assert any(s != frame_time(f) for s, f in zip(sums, frames))
    assert run.frames == len(frames) and run.divergence is None and not run.stopped
    assert integ.n_steps == SUBSTEPS * len(frames)
    # free fall, symplectic Euler: x_n = x0 + g h² n(n+1)/2 after n steps
    n = SUBSTEPS * len(frames)
    np.testing.assert_allclose(run.state.x, model.initial_state().x + G * H * H * n * (n + 1) / 2,
                               rtol=0, atol=1e-12)


def test_without_frame_times_the_state_is_the_integrators():
    model = particles()
    integ = make_integrator("symplectic_euler", model)
    seen = []
    run = step_frames(integ, model.initial_state(), H, range(4), SUBSTEPS,
                      on_frame=lambda f, s, w: seen.append(s))
    t = 0.0
    for _ in range(4 * SUBSTEPS):
        t += H
    assert run.state is seen[-1] and run.state.t == t


def test_divergence_is_attributed_to_frame_and_substep():
    model = particles()
    # step 7 (0-based) with 3 substeps a frame is the third frame's second substep
    integ = make_integrator("symplectic_euler", model, TripAt(7, delay=0.05))
    called = []
    run = step_frames(integ, model.initial_state(), H, range(11, 16), SUBSTEPS, frame_time,
                      lambda f, s, w: called.append(f))
    exc = run.divergence
    assert isinstance(exc, DivergenceError) and exc.step == 7
    assert (exc.frame, exc.substep) == (13, 1)
    assert run.frames == 2 and called == [11, 12] and not run.stopped
    assert run.state.t == frame_time(12)       # the last completed frame's state
    assert run.seconds >= 0.05                 # the step that raised is timed too


def test_callback_counts_work_and_stop():
    model = sheet(res=4, k=500.0, kd=0.3, gravity=G, pins=[PinGroup([0, 3])])
    integ = make_integrator("backward_euler", model, linear_solver="cg")
    works, per_step = [], []
    orig = integ.step

    def step(state, h):              # the solver work of every step, as the loop must sum it
        new = orig(state, h)
        per_step.append((integ.last_iterations, integ.last_residual))
        return new

    integ.step = step

    def on_frame(frame, state, work):
        works.append(work)
        return frame == 4            # stop after the fourth frame

    run = step_frames(integ, perturbed(model), H, range(1, 10), SUBSTEPS, frame_time, on_frame)
    assert run.stopped and run.frames == 4 and len(works) == 4
    assert integ.n_steps == 4 * SUBSTEPS
    for k, w in enumerate(works):
        sub = per_step[k * SUBSTEPS:(k + 1) * SUBSTEPS]
        assert w.iterations == sum(i for i, _ in sub) > SUBSTEPS   # cg: several a solve
        assert w.residual == max(r for _, r in sub)
    assert sum(w.iterations for w in works) == integ.counters()["linear_iterations"]
    assert run.seconds == pytest.approx(sum(w.seconds for w in works))


def test_only_the_steps_are_timed():
    model = particles()
    integ = make_integrator("symplectic_euler", model)
    nap = 0.05

    def slow(frame, state, work):
        time.sleep(nap)

    run = step_frames(integ, model.initial_state(), H, range(5), on_frame=slow)
    assert 0 < run.seconds < 5 * nap


# ----------------------------------------------------------------- the callers

@pytest.fixture
def small(tmp_path):
    p = tmp_path / "small.yaml"
    p.write_text(sheet_shot("small", 7))
    return p


@pytest.mark.parametrize("name", ["backward_euler", "bdf2"])
def test_runner_steps_through_the_loop(small, name):
    cfg = load_config(small, [f"integrator.name={name}", "substeps=3"])
    scene = build_scene(cfg)
    by_runner, stats = [], []

    def on_frame(frame, state, s):
        by_runner.append((frame, state.t, state.x.copy()))
        stats.append(s)

    integ = simulate(scene, on_frame)
    direct = [(cfg.frames.start, 0.0, scene.model.initial_state(t=0.0).x)]
    works = []

    def on_direct(frame, state, work):
        direct.append((frame, state.t, state.x.copy()))
        works.append(work)

    step_frames(scene.make_integrator(), scene.model.initial_state(t=0.0), scene.dt,
                range(cfg.frames.start + 1, cfg.frames.end + 1), cfg.substeps, scene.time_of,
                on_direct)
    assert [f for f, _, _ in by_runner] == list(range(cfg.frames.start, cfg.frames.end + 1))
    assert [t for _, t, _ in by_runner] == [scene.time_of(f) for f, _, _ in by_runner]
    for (fa, ta, xa), (fb, tb, xb) in zip(by_runner, direct, strict=True):
        assert (fa, ta) == (fb, tb)
        np.testing.assert_array_equal(xa, xb)
    assert [s["solver_iterations"] for s in stats[1:]] == [w.iterations for w in works]
    assert all(s["wall_time"] > 0 for s in stats[1:])
    assert integ.n_steps == cfg.substeps * (cfg.frames.end - cfg.frames.start)


def test_bdf2_keeps_its_history_across_frames(small):
    # The runner gives each frame's last state the exact frame time; BDF2 must still take
    # that state as its own and step on with its two-step formula. On this sheet nothing
    # depends on t (static pins, no wind), so the runner's frames equal stepping without any
    # frame-time rebuild bit for bit, and they differ from backward Euler's.
    cfg = load_config(small, ["integrator.name=bdf2", "substeps=2"])
    scene = build_scene(cfg)
    by_runner = []
    simulate(scene, lambda f, s, st: by_runner.append(s.x.copy()))
    integ = scene.make_integrator()
    free = [scene.model.initial_state(t=0.0).x.copy()]
    step_frames(integ, scene.model.initial_state(t=0.0), scene.dt,
                range(cfg.frames.start + 1, cfg.frames.end + 1), cfg.substeps, None,
                lambda f, s, w: free.append(s.x.copy()))
    np.testing.assert_array_equal(np.array(by_runner), np.array(free))
    be = []
    simulate(build_scene(load_config(small, ["integrator.name=backward_euler", "substeps=2"])),
             lambda f, s, st: be.append(s.x.copy()))
    assert np.max(np.abs(np.array(by_runner) - np.array(be))) > 1e-4   # m


def test_report_work_is_the_counters(small, tmp_path):
    cfg = load_config(small, ["integrator.name=implicit_euler_newton"])
    rep = json.loads(Path(run_shot(cfg, tmp_path).report).read_text())
    assert rep["work"] == simulate(build_scene(cfg)).counters()
    assert rep["work"]["n_newton"] > 0 and rep["work"]["n_steps"] == 5


def test_runner_report_names_frame_and_substep_of_a_divergence(small, tmp_path):
    # explicit Euler on stiff springs: this one blows up within a frame, not at its start
    cfg = load_config(small, ["integrator.name=explicit_euler", "substeps=3",
                              "garments.0.material.springs.structural.stiffness=1e4"])
    res = run_shot(cfg, tmp_path)
    assert res.status == "diverged"
    div = json.loads(Path(res.report).read_text())["divergence"]
    assert div["substep"] > 0
    assert div["step"] == (div["frame"] - cfg.frames.start - 1) * 3 + div["substep"]
    assert f"frame {div['frame']}, substep {div['substep']}" in res.message


def test_bench_steps_through_the_loop():
    model = bench.reference_sheet(5)
    record: list[np.ndarray] = []
    run = bench._simulate(model, make_integrator("backward_euler", model), 4, record)
    integ = make_integrator("backward_euler", model)
    state, expected = model.initial_state(), [model.initial_state().x]
    for _ in range(4):
        state = integ.step(state, bench.DT)
        expected.append(state.x)
    np.testing.assert_array_equal(np.array(record), np.array(expected))
    np.testing.assert_array_equal(run.state.x, state.x)
    assert run.frames == 4 and run.divergence is None and run.seconds > 0
    # a divergence ends the run and is returned with its frame (one step a frame)
    run = bench._simulate(model, make_integrator("backward_euler", model, TripAt(2)), 4)
    assert run.frames == 2 and run.divergence.frame == 3


def test_studies_record_divergence_rather_than_raise():
    model = particles()
    run = run_integrator(model, "symplectic_euler", {}, H, 10, TripAt(6))
    assert run.diverged.startswith("diverged at step 6") and run.diverged_step == 6
    assert run.steps == 6 and run.x is None
    assert run.counters == {"n_steps": 6, "n_force_evals": 7, "n_unconverged": 0,
                            "n_assemblies": 0}
    # without a monitor, a non-finite state is the divergence: explicit Euler on a stiff
    # undamped sheet at a large step overflows
    stiff = sheet(res=4, k=1e7)
    x0 = perturbed(stiff).x
    run = run_integrator(stiff, "explicit_euler", {}, 0.1, 500, None, x0)
    assert run.diverged == "positions or velocities are not finite"
    assert 0 < run.diverged_step < 500 and run.steps == run.diverged_step
    assert run.counters["n_steps"] == run.diverged_step + 1     # the step that overflowed
    # a run that finishes takes every step and reports the counters by their names
    run = run_integrator(model, "bdf2", {"linear_solver": "direct"}, H, 10, None, energy=True)
    # (one solve a step, and one back-substitution for each BDF2 step's chord correction)
    assert run.diverged is None and run.steps == 10 and run.counters["n_linear_solves"] == 19
    assert np.isfinite(run.energy_excess) and run.wall > 0
