"""Small cloth models for the solver tests, built directly from ``solvers`` (no config).

Every builder returns a frozen ``ClothModel``; none of them does I/O.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from solvers.forces import AirDrag, Gravity, SpringSet, Wind, dense_jacobian
from solvers.integrators import options_for
from solvers.mesh import TriMesh, grid, grid_springs, lumped_masses, vertex_areas
from solvers.model import ClothModel, PinGroup, Pins

G = np.array([0.0, 0.0, -9.81])  # m/s²


def particles(n: int = 4, g=G, seed: int = 0) -> ClothModel:
    """``n`` unconnected particles (one degenerate triangle only to satisfy TriMesh) under
    gravity, no pins."""
    rng = np.random.default_rng(seed)
    rest = rng.uniform(-1.0, 1.0, (n, 3))
    tris = np.array([[0, 1, 2]])
    mass = rng.uniform(0.5, 2.0, n)
    return ClothModel(TriMesh(rest, tris), mass, (Gravity(mass, g),), Pins(rest))


def spring_mass(m: float = 1.0, k: float = 100.0, c: float = 2.0, l0: float = 1.0) -> ClothModel:
    """Vertex 0 pinned at the origin, vertex 1 of mass ``m`` on a spring along x (rest at
    ``x = l0``), stiffness ``k`` N/m, damping ``c`` N·s/m, no gravity.

    The triangle (0, 1, 1) is degenerate: TriMesh requires one, nothing here uses areas.
    """
    rest = np.array([[0.0, 0.0, 0.0], [l0, 0.0, 0.0]])
    mesh = TriMesh(rest, np.array([[0, 1, 1]]))
    spring = SpringSet("structural", [[0, 1]], [l0], k, c, 2)
    return ClothModel(mesh, np.array([m, m]), (spring,), Pins(rest, [PinGroup([0])]))


def damped_oscillator(t, u0, v0, m, k, c):
    """Closed form of ``m u'' = -k u - c u'`` (underdamped): displacement and velocity.

    ``u = e^{-γt} (u0 cos ω_d t + B sin ω_d t)``, ``γ = c / 2m``, ``ω_d = √(k/m - γ²)``,
    ``B = (v0 + γ u0) / ω_d``.
    """
    gam = c / (2.0 * m)
    wd = np.sqrt(k / m - gam**2)
    B = (v0 + gam * u0) / wd
    e = np.exp(-gam * t)
    cs, sn = np.cos(wd * t), np.sin(wd * t)
    u = e * (u0 * cs + B * sn)
    du = e * (-gam * (u0 * cs + B * sn) + (-u0 * wd * sn + B * wd * cs))
    return u, du


def sheet(res: int = 5, size: float = 1.0, k: float = 1000.0, kd: float = 0.0,
          total_mass: float = 0.1, gravity=None, pins=(), drag: float = 0.0,
          wind=None, wind_coefficient: float = 1.0, sets=("structural", "shear", "bend"),
          plane: str = "xy") -> ClothModel:
    """A square ``res × res`` sheet of side ``size`` m with lumped (area) masses summing to
    ``total_mass`` kg, spring sets at rest with stiffness ``k`` N/m and damping ``kd`` N·s/m.

    pins : PinGroups. gravity : (3,) m/s² or None. drag : air-drag coefficient kg/(m²·s).
    wind : callable t -> (3,) m/s or None.
    """
    mesh = grid((size, size), (res, res), plane=plane)
    mass = lumped_masses(mesh, total_mass / size**2)
    n = mesh.n_vertices
    edges = grid_springs(res, res)
    terms = [SpringSet.at_rest(name, edges[name], mesh.rest, k, kd,
                               limit_strain=name == "structural") for name in sets]
    if gravity is not None:
        terms.append(Gravity(mass, gravity))
    if drag:
        terms.append(AirDrag(vertex_areas(mesh), drag))
    if wind is not None:
        terms.append(Wind(mesh.triangles, wind, wind_coefficient, n))
    return ClothModel(mesh, mass, tuple(terms), Pins(mesh.rest, pins))


def perturbed(model: ClothModel, dx: float = 0.01, dv: float = 0.1, seed: int = 1,
              drift=(0.0, 0.0, 0.0)):
    """An initial state: rest positions plus uniform noise of ``dx`` m, random velocities of
    ``dv`` m/s plus a common ``drift`` (m/s); pins at their prescribed values."""
    rng = np.random.default_rng(seed)
    x = model.mesh.rest + rng.uniform(-dx, dx, model.mesh.rest.shape)
    v = rng.uniform(-dv, dv, x.shape) + np.asarray(drift)
    return model.initial_state(x=x, v=v)


def run(integrator, state, h: float, n_steps: int, each=None):
    """``n_steps`` steps of ``h`` s; ``each(state)`` after every step if given."""
    for _ in range(n_steps):
        state = integrator.step(state, h)
        if each is not None:
            each(state)
    return state


# Options that make implicit methods solve tightly (direct solver, converged Newton and
# projective iterations), so the observed error is the time discretization's.
TIGHT = {"linear_solver": "direct", "tolerance": 1e-12, "newton_tolerance": 1e-12,
         "min_relative_decrease": 1e-12}


def tight(name: str) -> dict:
    """The options of ``TIGHT`` that integrator ``name`` takes."""
    return options_for(name, TIGHT)


def dense_terms(model, x, v, t):
    """Σ of the terms' dense df/dx (definite part, as assembled) and df/dv."""
    n = model.n
    K, D = np.zeros((3 * n, 3 * n)), np.zeros((3 * n, 3 * n))
    for term in model.terms:
        if term.pattern_x is not None:
            K += dense_jacobian(term.pattern_x, term.jacobian_x(x, v, t), n)
        if term.pattern_v is not None:
            D += dense_jacobian(term.pattern_v, term.jacobian_v(x, v, t), n)
    return K, D


def sheet_shot(shot: str, resolution: int, end: int = 6, integrator: str = "backward_euler",
               outputs: str = "npz") -> str:
    """The YAML text of a small shot: a 1 m sheet of ``resolution``² vertices hanging from two
    corners, 1000/1000/100 N/m springs, ``integrator`` (default backward Euler), frames
    1-``end``, ``outputs`` (a comma-separated list) out."""
    return f"""\
shot: {shot}
fps: 24
frames: {{start: 1, end: {end}}}
integrator: {{name: {integrator}}}
garments:
  - name: sheet
    grid: {{size: [1.0, 1.0], resolution: [{resolution}, {resolution}], origin: [0, 0, 1]}}
    material:
      mass: 0.1
      springs:
        structural: {{stiffness: 1000, damping: 0.001}}
        shear: {{stiffness: 1000, damping: 0.001}}
        bend: {{stiffness: 100, damping: 0.001}}
    pins:
      - corner: [x_min, y_min]
      - corner: [x_max, y_min]
outputs: [{outputs}]
"""


# --------------------------------------------------------------------------- config files
DATA = Path(__file__).parent / "data"


def write_config(folder: Path, text: str, name: str = "shot.yaml") -> Path:
    """Write a config next to a copy of the quad mesh fixture (so relative paths resolve)."""
    shutil.copy(DATA / "two_quads.obj", folder / "two_quads.obj")
    path = folder / name
    path.write_text(text)
    return path


def edit_line(text: str, line: int, new: str) -> str:
    """Replace 1-based ``line`` of ``text`` (keeping its indentation) by ``new``."""
    lines = text.splitlines()
    old = lines[line - 1]
    lines[line - 1] = old[: len(old) - len(old.lstrip())] + new
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- a dressed body
def _revolve(z, r, n_around: int, depth: float = 0.65, bottom: bool = True, top: bool = True):
    """A surface of revolution about the z axis with an elliptic section (x radius r, y
    radius depth r): vertices (n, 3) and counter-clockwise (outward) triangles."""
    th = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    v = np.stack([np.outer(r, np.cos(th)).ravel(), depth * np.outer(r, np.sin(th)).ravel(),
                  np.repeat(z, n_around)], axis=1)
    i = np.arange(len(z) - 1)[:, None] * n_around
    j = np.arange(n_around)[None, :]
    a, b = (i + j).ravel(), (i + (j + 1) % n_around).ravel()
    faces = [np.stack([a, b, b + n_around], 1), np.stack([a, b + n_around, a + n_around], 1)]
    if bottom:
        v = np.vstack([v, [0, 0, z[0]]])
        faces.append(np.stack([np.full(n_around, len(v) - 1), (j.ravel() + 1) % n_around,
                               j.ravel()], 1))
    if top:
        v = np.vstack([v, [0, 0, z[-1]]])
        o = (len(z) - 1) * n_around
        faces.append(np.stack([np.full(n_around, len(v) - 1), o + j.ravel(),
                               o + (j.ravel() + 1) % n_around], 1))
    return v, np.concatenate(faces)


def _write_obj(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    lines = [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in v]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def _torso_radius(z):
    """Hips, waist, chest, shoulders and neck of a mannequin [m] at heights z [m]."""
    return np.interp(z, [0.90, 1.00, 1.10, 1.30, 1.42, 1.47, 1.50, 1.53, 1.58],
                     [0.17, 0.17, 0.14, 0.17, 0.19, 0.15, 0.07, 0.06, 0.06])


def shirt_on_body(folder: Path, frames: int = 48) -> Path:
    """A shirt on a 14 041-vertex mannequin (torso, neck and head as one closed surface of
    revolution), written as ``body.obj``, ``shirt.obj`` (a 3 168-vertex tube 3 cm outside
    the torso, open at the neck) and ``shirt_on_body.yaml`` (outputs npz and preview) in
    ``folder``; returns the config's path. The preview benchmark scene of the README."""
    zt = np.linspace(0.90, 1.58, 84)
    ang = np.linspace(-np.pi / 2 + 0.5, np.pi / 2, 34)[1:]
    z = np.concatenate([zt, 1.68 + 0.11 * np.sin(ang)])
    r = np.concatenate([_torso_radius(zt), 0.11 * np.cos(ang)])
    r[-1] = 1e-3
    _write_obj(folder / "body.obj", *_revolve(z, r, 120, top=False))
    zs = np.linspace(0.95, 1.50, 44)
    rs = _torso_radius(zs) + 0.03
    rs[-3:] = [0.16, 0.13, 0.11]
    _write_obj(folder / "shirt.obj", *_revolve(zs, rs, 72, bottom=False, top=False))
    path = folder / "shirt_on_body.yaml"
    path.write_text(f"""\
shot: shirt_on_body
fps: 24
frames: {{start: 1, end: {frames}}}
substeps: 2
integrator: {{name: backward_euler}}
air_drag: 0.05
garments:
  - name: shirt
    mesh: {{path: shirt.obj}}
    material:
      density: 0.15
      springs:
        structural: {{stiffness: 1500, damping: 0.01}}
        shear:      {{stiffness: 400,  damping: 0.01}}
        bend:       {{stiffness: 2,    damping: 0.005}}
colliders:
  - {{name: body, type: mesh, path: body.obj, thickness: 0.008, friction: 0.4}}
outputs: [npz, preview]
""")
    return path
