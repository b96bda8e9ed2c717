"""XPBD (``solvers.integrators.xpbd``) against what it must solve: backward Euler's
equations when its passes converge, the static stretch of a hanging spring, its own
interpreted kernel, and its whole-frame path against step-by-step. (Free fall, the damped
oscillator's order, momentum and pins: ``tests/test_integrators.py`` and
``tests/test_pins.py``, parametrized over every integrator.)"""

from __future__ import annotations

import numpy as np
import pytest
from models import perturbed, run, sheet, tight

from solvers import kernels
from solvers.forces import Gravity, SpringSet
from solvers.integrators import make_integrator
from solvers.mesh import TriMesh
from solvers.model import ClothModel, PinGroup, Pins, State

G = np.array([0.0, 0.0, -9.81])


def test_converged_passes_are_backward_euler_on_a_line():
    """Many passes solve backward Euler's equations for the springs, M (v' - v) = h f(x', v')
    with x' = x + h v' (stiffness and dampers at the new state), where the springs keep
    their directions: a chain moving along its own line, with skip-one springs and
    dampers, agrees with Newton's converged backward Euler step to round-off; a wrong
    compliance (1/k_s) or damping mapping (β = k_d) would not. (Where springs turn during
    the step, XPBD's fixed point moves each end along the directions of its updates, not the
    final one: close to backward Euler, not equal.)"""
    n = 6
    rest = np.zeros((n, 3))
    rest[:, 0] = np.arange(n) * 0.2
    near = [[i, i + 1] for i in range(n - 1)]
    skip = [[i, i + 2] for i in range(n - 2)]
    mass = np.linspace(0.05, 0.1, n)
    terms = (SpringSet.at_rest("near", near, rest, 700.0, 0.8),
             SpringSet.at_rest("skip", skip, rest, 90.0, 0.2))
    model = ClothModel(TriMesh(rest, np.array([[0, 1, 2]])), mass, terms,
                       Pins(rest, [PinGroup([0])]))
    rng = np.random.default_rng(4)
    x0, v0 = rest.copy(), np.zeros((n, 3))
    x0[1:, 0] += rng.uniform(-0.02, 0.02, n - 1)
    v0[1:, 0] = rng.uniform(-0.5, 0.5, n - 1)
    s0 = model.initial_state(x=x0, v=v0)
    h = 0.01
    want = make_integrator("implicit_euler_newton", model, **tight("implicit_euler_newton"),
                           strain_limit=0.0).step(s0, h)
    got = make_integrator("xpbd", model, iterations=3000, strain_limit=0.0).step(s0, h)
    np.testing.assert_allclose(got.x, want.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.v, want.v, rtol=0, atol=1e-10)
    # one pass is a single Gauss–Seidel sweep: not converged
    one = make_integrator("xpbd", model, strain_limit=0.0).step(s0, h)
    assert np.max(np.abs(one.x - want.x)) > 1e-5


def test_hanging_spring_settles_at_its_static_stretch():
    """A mass on a vertical spring under gravity, damped, comes to rest at l0 + m g / k
    (the compliance 1/k, not a rigid rod), at any step."""
    m, k, c, l0 = 0.2, 50.0, 1.5, 0.3
    rest = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -l0]])
    model = ClothModel(TriMesh(rest, np.array([[0, 1, 1]])), np.array([1.0, m]),
                       (SpringSet("s", [[0, 1]], l0, k, c, 2), Gravity(np.array([1.0, m]), G)),
                       Pins(rest, [PinGroup([0])]))
    for h in (1e-3, 0.02, 0.2):
        s = run(make_integrator("xpbd", model, strain_limit=0.0), model.initial_state(), h,
                round(40.0 / h))
        assert -s.x[1, 2] == pytest.approx(l0 + m * 9.81 / k, rel=1e-9), h
        assert abs(s.v[1, 2]) < 1e-9


def test_stiff_springs_do_not_limit_the_step():
    """1e7 N/m at 240 steps a second, a hundred times leapfrog's stability limit: the sheet
    stays finite and follows the true motion (leapfrog at half its limit, 86,000 steps) to
    within 0.1 m after 0.2 s, while its far edge falls 0.28 m (the whip of a hanging cloth:
    1.4x free fall); more passes a step bring it closer (one pass leaves the sweep's
    residual, which reads as softer cloth and slower motion)."""
    t = 0.2
    model = sheet(res=6, k=1e7, kd=0.0, gravity=G, pins=[PinGroup([0, 5])])
    truth = make_integrator("leapfrog", model)
    n = int(np.ceil(t / (0.5 * truth.suggest_step(1.0)[0])))
    ref = truth.advance(model.initial_state(), t / n, n) if kernels.HAVE_NUMBA else \
        run(truth, model.initial_state(), t / n, n)
    assert np.all(model.mesh.rest[30:, 2] - ref.x[30:, 2] > 0.27)
    errors = []
    for iterations in (1, 64):
        s = run(make_integrator("xpbd", model, iterations=iterations), model.initial_state(),
                t / 48, 48)
        assert np.all(np.isfinite(s.x))
        errors.append(float(np.sqrt(np.mean(np.sum((s.x - ref.x) ** 2, 1)))))
    assert errors[0] < 0.1 and errors[1] < 0.6 * errors[0], errors


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="needs numba")
def test_compiled_kernel_is_the_interpreted_one():
    model = sheet(res=5, k=600.0, kd=0.4, gravity=G, drag=0.05, pins=[PinGroup([0, 4])])
    s0 = perturbed(model)
    integ = make_integrator("xpbd", model, iterations=3)
    h = 1e-3
    args = (integ._ei, integ._ej, integ._l0, *integ._spring_coefficients(h), integ._w)
    base = np.where(model.free[:, None], G, 0.0)
    drag = np.where(model.free, model.terms[-1].c / model.mass, 0.0)   # the AirDrag term's
    out = []
    for fn, project in ((kernels.xpbd_steps, None), (kernels._xpbd_steps, kernels._xpbd_project)):
        x, v = s0.x.copy(), s0.v.copy()
        v[~model.free] = 0.0
        if project is not None:   # the interpreted steps calling the interpreted projection
            saved, kernels.xpbd_project = kernels.xpbd_project, project
        try:
            fn(x, v, np.empty_like(x), 7, h, *args, np.zeros(len(integ._ei)), base, drag, 3,
               integ._limited, 0.9 * integ._lmax,   # tighter limits: some springs at them
               integ._tethers[0], integ._tethers[1], 0.9 * integ._tethers[2],
               integ._cuts, integ._lcuts)
        finally:
            if project is not None:
                kernels.xpbd_project = saved
        out.append((x, v))
    np.testing.assert_allclose(out[0][0], out[1][0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(out[0][1], out[1][1], rtol=0, atol=1e-12)


def test_a_frame_in_one_call_is_the_steps_one_by_one():
    model = sheet(res=6, k=900.0, kd=0.3, gravity=G, drag=0.02, pins=[PinGroup([0, 5])])
    s0 = perturbed(model)
    n, h = 30, 1.0 / (24 * 30)
    fast = make_integrator("xpbd", model)
    framed = fast.advance(s0, h, n)
    if not kernels.HAVE_NUMBA:
        assert framed is None
        return
    slow = make_integrator("xpbd", model)
    stepped = run(slow, State(s0.x.copy(), s0.v.copy(), s0.t), h, n)
    np.testing.assert_allclose(framed.x, stepped.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(framed.v, stepped.v, rtol=0, atol=1e-9)
    assert framed.t == pytest.approx(stepped.t, abs=1e-15)
    assert fast.counters() == slow.counters()


def test_membranes_are_refused():
    from solvers.fem import Membrane

    model = sheet(res=3, gravity=G)
    membrane = Membrane(model.mesh.triangles, model.mesh.rest, 500.0, 500.0, 100.0)
    bad = ClothModel(model.mesh, model.mass, (*model.terms, membrane), model.pins)
    with pytest.raises(ValueError, match="xpbd: .*membrane term.*spring garment"):
        make_integrator("xpbd", bad)


def test_strain_limit_holds_where_the_passes_converge():
    """Soft springs (0.5 N/m) stretch a hanging sheet by far more than 10 %; with
    ``strain_limit: 0.1`` the structural springs end at most 10 % long once the passes
    converge (here 60 a step), and without it they do not."""
    strains = {}
    for limit in (0.0, 0.1):
        model = sheet(res=6, k=0.5, kd=0.01, gravity=G, pins=[PinGroup([0, 5])])
        s = run(make_integrator("xpbd", model, iterations=60, strain_limit=limit),
                model.initial_state(), 1.0 / 240, 240)
        strains[limit] = model.max_strain(s.x)
    assert strains[0.0] > 1.0
    assert strains[0.1] <= 0.1 + 1e-5, strains


def test_tethers_are_the_shortest_rest_paths_to_the_nearest_pin():
    """On a 5² grid of 0.25 m cells (structural, shear and skip-one bend springs) pinned at
    the two ends of its first row, a vertex's shortest rest path to a corner is the octile
    distance (diagonal cells at 0.25√2, straight ones at 0.25), to the nearer corner; the
    tether is 10 % longer (the default strain limit)."""
    from solvers.integrators.xpbd import pin_tethers

    model = sheet(res=5, gravity=G, pins=[PinGroup([0, 4])])
    vertex, pin, longest = pin_tethers(model, 0.1)
    assert set(vertex) == set(np.flatnonzero(model.free))
    row, col = np.divmod(vertex, 5)
    paths = []
    for corner in (0, 4):
        a, b = np.abs(col - corner), row
        paths.append(0.25 * (np.maximum(a, b) - np.minimum(a, b))
                     + 0.25 * np.sqrt(2.0) * np.minimum(a, b))
    near = np.where(paths[0] <= paths[1], 0, 4)
    clear = paths[0] != paths[1]           # a vertex midway may go to either
    np.testing.assert_array_equal(pin[clear], near[clear])
    np.testing.assert_allclose(longest, 1.1 * np.minimum(*paths), rtol=1e-12)


def test_tethers_hold_the_cloth_at_the_pins():
    """A soft sheet (2 N/m) at one pass a step of a frame stretches far from its pins: with
    the tethers no vertex ends a step farther from its pin than its tether (1.1 times the
    rest path), without them the far corner hangs well past it."""
    model = sheet(res=9, k=2.0, gravity=G, pins=[PinGroup([0, 8])])
    stretch = {}
    for tethers in (False, True):
        integ = make_integrator("xpbd", model, tethers=tethers)
        vertex, pin, longest = make_integrator("xpbd", model)._tethers
        s, worst = model.initial_state(), 0.0
        for _ in range(48):
            s = integ.step(s, 1.0 / 24)
            reach = np.linalg.norm(s.x[vertex] - s.x[pin], axis=1)
            worst = max(worst, float(np.max(reach / longest)))
        stretch[tethers] = worst
    assert stretch[True] <= 1.0 + 1e-12, stretch
    assert stretch[False] > 1.3, stretch


def test_a_tether_puts_a_vertex_beyond_it_back_on_its_sphere():
    """The tether projection alone (no springs): a vertex 1.5 m from its pin on a 1 m tether
    ends exactly on the sphere, in the direction it had (0.8, 0.6, 0); one within its tether
    and the pin do not move. (The sheet test above only bounds the reach, which a tether
    that pulled too far would also meet.)"""
    x = np.array([[0.1, 0.2, 0.3], [1.3, 1.1, 0.3], [0.4, 0.6, 0.3]])
    start = x.copy()
    none_i, none_f = np.zeros(0, np.int64), np.zeros(0)
    cuts = np.zeros(4, np.int64)
    kernels.xpbd_project(x, x.copy(), none_i, none_i, none_f, none_f, none_f, none_f,
                         np.array([0.0, 1.0, 1.0]), none_f, 1, none_i, none_f,
                         np.array([1, 2]), np.array([0, 0]), np.array([1.0, 1.0]), cuts, cuts)
    np.testing.assert_allclose(x[1], start[0] + [0.8, 0.6, 0.0], atol=1e-15)
    np.testing.assert_array_equal(x[[0, 2]], start[[0, 2]])


def test_tethers_leave_a_motion_within_them_alone():
    """Where no vertex reaches its tether (a stiff sheet swinging from rest), the tethers do
    nothing: the steps are the same bits with and without them."""
    model = sheet(res=6, k=1000.0, kd=0.2, gravity=G, pins=[PinGroup([0, 5])])
    s0 = perturbed(model, dx=0.005, dv=0.05)
    ends = {}
    for tethers in (False, True):
        integ = make_integrator("xpbd", model, tethers=tethers)
        vertex, pin, longest = make_integrator("xpbd", model)._tethers
        s = s0
        for _ in range(24):
            s = integ.step(s, 1.0 / 480)
            reach = np.linalg.norm(s.x[vertex] - s.x[pin], axis=1)
            assert np.all(reach < longest)
        ends[tethers] = s.x
    np.testing.assert_array_equal(ends[True], ends[False])


def test_the_sweep_is_the_same_bits_on_one_thread_or_two():
    """The parallel sweep's two halves are fixed by the mesh, not the thread count: a frame
    on one thread is the same bits as on two, and the halves share no vertex."""
    from solvers.integrators.xpbd import two_halves

    model = sheet(res=12, k=800.0, kd=0.2, gravity=G, drag=0.02, pins=[PinGroup([0, 11])])
    integ = make_integrator("xpbd", model)
    part = two_halves(model.mesh.rest, integ._ei, integ._ej)
    sides = [set(integ._ei[part == p]) | set(integ._ej[part == p]) for p in (0, 1)]
    assert sides[0] and sides[1] and not sides[0] & sides[1]
    assert np.count_nonzero(part == 2) < len(part) / 4
    # the sweep runs the springs half by half, interface last, where its cuts say
    assert np.all(np.diff(part) >= 0)
    np.testing.assert_array_equal(integ._cuts, np.concatenate([[0], np.cumsum(
        np.bincount(part, minlength=3))]))
    if not kernels.HAVE_NUMBA:
        pytest.skip("numba not installed")
    import numba

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread here")

    threads = numba.get_num_threads()
    s0, out = perturbed(model), []
    try:
        for k in (1, 2):
            numba.set_num_threads(k)
            out.append(make_integrator("xpbd", model).advance(s0, 1.0 / 480, 20).x)
    finally:
        numba.set_num_threads(threads)
    np.testing.assert_array_equal(out[0], out[1])


def test_no_tethers_where_pin_groups_may_move_apart():
    """Two pin groups that move could pull apart, and tethers would then tear the cloth
    between them (the stability study's pins pulled to 3x: strain 11.6): they are built only
    where no pin moves or all pins are one rigid group (which keeps their distances)."""
    def away(sign):
        return lambda t: np.array([sign * 0.5 * t, 0.0, 0.0])

    two = sheet(res=5, gravity=G, pins=[PinGroup([0], motion=away(-1.0)),
                                        PinGroup([4], motion=away(1.0))])
    one = sheet(res=5, gravity=G, pins=[PinGroup([0, 4], motion=away(1.0))])
    still = sheet(res=5, gravity=G, pins=[PinGroup([0]), PinGroup([4])])
    assert len(make_integrator("xpbd", two)._tethers[0]) == 0
    assert len(make_integrator("xpbd", one)._tethers[0]) == 23
    assert len(make_integrator("xpbd", still)._tethers[0]) == 23
    # one group whose vertices move apart (points bound to a deforming body) gets none
    spread = sheet(res=5, gravity=G, pins=[PinGroup(
        [0, 4], motion=lambda t: np.array([[-0.5 * t, 0, 0], [0.5 * t, 0, 0]]), rigid=False)])
    assert len(make_integrator("xpbd", spread)._tethers[0]) == 0


@pytest.mark.parametrize("second, tethered", [("[0.2, 0, 0]", True), ("[0, 0.2, 0]", False)])
def test_pin_entries_with_one_motion_move_as_one(tmp_path, second, tethered):
    """Two pin entries of a shot given the same keyframes share one motion, so the pins keep
    their distances and XPBD ties the cloth to them; with different keyframes they may pull
    apart, and it does not (and the shot's warnings say so)."""
    from models import sheet_shot

    from pipeline.config import load_config
    from pipeline.scene.build import build_scene

    def moved(to):
        return f"motion: {{translate: {{keys: [[1, [0, 0, 0]], [6, {to}]]}}}}"

    text = sheet_shot("moved", 5, integrator="xpbd").replace(
        "- corner: [x_min, y_min]", "- {corner: [x_min, y_min], " + moved("[0.2, 0, 0]") + "}"
    ).replace("- corner: [x_max, y_min]", "- {corner: [x_max, y_min], " + moved(second) + "}")
    path = tmp_path / "moved.yaml"
    path.write_text(text)
    scene = build_scene(load_config(path), str(path))
    model = scene.model
    assert len(model.pins.groups) == 2 and model.pins.moving
    assert model.pins.rigid is tethered
    assert len(make_integrator("xpbd", model)._tethers[0]) == (23 if tethered else 0)
    # and the shot warns where it gets none
    assert any("no tethers" in w for w in scene.warnings) is not tethered


@pytest.mark.parametrize("integrator", ["{name: xpbd}", "{name: xpbd, tethers: false}",
                                        "{name: xpbd, strain_limit: 0}", "{name: leapfrog}"])
def test_the_tether_warning_only_where_tethers_were_asked(tmp_path, integrator):
    """One corner moved, the other fixed: the pins may move apart. The shot warns that it has
    no tethers only where xpbd would have built them: not with tethers off, with no strain
    limit, or under another integrator."""
    from models import sheet_shot

    from pipeline.config import load_config
    from pipeline.scene.build import build_scene

    text = sheet_shot("apart", 5, integrator="xpbd").replace(
        "- corner: [x_min, y_min]",
        "- {corner: [x_min, y_min], motion: {translate: [0.1, 0, 0]}}").replace(
        "{name: xpbd}", integrator)
    path = tmp_path / "apart.yaml"
    path.write_text(text)
    scene = build_scene(load_config(path), str(path))
    assert scene.model.pins.moving and not scene.model.pins.rigid
    warned = any("no tethers" in w for w in scene.warnings)
    assert warned is (integrator == "{name: xpbd}")


def test_a_pair_joined_by_two_springs_is_one_edge_of_its_shortest_rest_length():
    """Where two spring sets join the same pair of vertices (a bend spring over a structural
    edge), the tether's path takes the shorter spring once: along a chain of 0.2 m links,
    with a second set over the same links at 0.3 m, the path to vertex i is 0.2 i m (the
    links' lengths summed pair by pair would give 0.5 i)."""
    from solvers.integrators.xpbd import pin_tethers

    n = 5
    rest = np.zeros((n, 3))
    rest[:, 0] = np.arange(n) * 0.2
    links = np.array([[i, i + 1] for i in range(n - 1)])
    terms = (SpringSet("long", links[:, ::-1], np.full(n - 1, 0.3), 100.0, 0.0, n),
             SpringSet.at_rest("near", links, rest, 100.0, 0.0))
    model = ClothModel(TriMesh(rest, np.array([[0, 1, 2]])), np.full(n, 0.01), terms,
                       Pins(rest, [PinGroup([0])]))
    vertex, pin, longest = pin_tethers(model, 0.1)
    np.testing.assert_array_equal(vertex, np.arange(1, n))
    np.testing.assert_array_equal(pin, 0)
    np.testing.assert_allclose(longest, 1.1 * 0.2 * np.arange(1, n), rtol=1e-12)


# --------------------------------------------------------------------------- zero-length springs
def _stitched_pair(gap: float = 0.5, m: float = 1e-3):
    from solvers.mesh import TriMesh
    from solvers.model import ClothModel, Pins
    from solvers.tethers import Stitches

    rest = np.array([[0.0, 0.0, 0.0], [gap, 0.0, 0.0]])
    stitch = Stitches([[0, 1]], 5000.0, 0.5, 2, damping=0.5)
    return ClothModel(TriMesh(rest, np.array([[0, 1, 1]])), np.array([m, m]), (stitch,),
                      Pins(rest))


def test_an_open_seam_closes_under_xpbd_as_under_backward_euler():
    """Two free 1 g vertices 0.5 m apart, one stitch (k = 5000 N/m, its pull capped at F =
    0.5 N, damper c = 0.5 N·s/m) at 96 steps a second: the seam closes at about F / c = 1
    m/s as under backward Euler (gap within 2 cm of it at 0.25 s) and then stays closed (gap
    under 0.1 mm at 1 s, never past closed). Explicit (before), one step moved each vertex
    by up to F h² / m = 5 cm past its partner: the pair flew apart."""
    model = _stitched_pair()
    h = 1.0 / 96
    gaps = {}
    for name in ("xpbd", "backward_euler"):
        integ = make_integrator(name, model)
        s, seen = model.initial_state(), []
        for _ in range(96):
            s = integ.step(s, h)
            seen.append(s.x[1, 0] - s.x[0, 0])
        gaps[name] = np.array(seen)
    assert gaps["xpbd"][23] == pytest.approx(gaps["backward_euler"][23], abs=0.02)
    assert gaps["backward_euler"][23] == pytest.approx(0.5 - 0.25, abs=0.03)
    assert abs(gaps["xpbd"][-1]) < 1e-4 and gaps["xpbd"].min() > -1e-4
