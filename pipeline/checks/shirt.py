"""The shirt in the wind: a check and a benchmark of self-collision.

A procedural T-shirt (``solvers.mesh.tee_shirt``, about 1,400 vertices) hangs by its shoulder
seams in gusting wind that blows its front onto its back, for 3 s at 24 fps and 4 substeps
(backward Euler). ``shirt_shot`` writes the shirt's OBJ and the shot's YAML into a folder;
``bench_self_collision`` bakes the shot with and without self-collision, times the bakes and
counts the places where the cloth passes through itself at the end
(``solvers.proximity.count_crossings``).

Run it with ``python -m pipeline.checks.shirt [OUT]`` (default ``outputs/bench_shirt``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from pipeline.config import load_config
from pipeline.io.atomic import write_text_atomic
from pipeline.scene import build_scene
from solvers.mesh import tee_shirt
from solvers.proximity import count_crossings

THICKNESS = 0.005   # m, the layer kept between front and back with self-collision on


def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """A Wavefront OBJ of vertices (n, 3) m and faces (m, k), 0-based (written 1-based)."""
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices]
    lines += ["f " + " ".join(str(int(i) + 1) for i in f) for f in faces]
    write_text_atomic(path, "\n".join(lines) + "\n")


def shirt_shot(folder: Path, self_collision: bool = True, seconds: float = 3.0,
               thickness: float = THICKNESS) -> Path:
    """Write ``shirt.obj`` and ``shirt_wind.yaml`` (or ``shirt_wind_free.yaml`` without
    self-collision) into ``folder``; returns the config's path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    mesh, hanger = tee_shirt()
    write_obj(folder / "shirt.obj", mesh.rest, mesh.quads)
    fps, end = 24, 1 + int(round(seconds * 24))
    contact = (f"contact: {{self_collision: {{thickness: {thickness}, friction: 0.3}}}}\n"
               if self_collision else "")
    name = "shirt_wind" if self_collision else "shirt_wind_free"
    text = f"""shot: {name}
fps: {fps}
frames: {{start: 1, end: {end}}}
substeps: 4
integrator: {{name: backward_euler}}
air_drag: 0.05
garments:
  - name: shirt
    mesh: {{path: shirt.obj}}
    material: {{preset: cotton}}
    pins:
      - indices: {[int(i) for i in hanger]}
wind:
  direction: [0.2, -1, 0]
  speed: {{keys: [[1, 0.0], [12, 6.0], [{end}, 4.0]], interpolation: smooth}}
  gusts: {{amplitude: 3.0, period: 0.8, seed: 3}}
  drag: 0.5
{contact}outputs: [npz]
"""
    path = folder / f"{name}.yaml"
    write_text_atomic(path, text)
    return path


def bake(config: Path) -> tuple[np.ndarray, float, object]:
    """Simulate a shot without writing anything: its last positions (n, 3), the CPU seconds
    the steps took (this process's: on a shared machine far steadier than the wall clock; the
    bake runs on one thread), and the scene."""
    cfg = load_config(config)
    scene = build_scene(cfg, str(config))
    integ = scene.make_integrator()
    state = scene.model.initial_state()
    steps = (cfg.frames.end - cfg.frames.start) * cfg.substeps
    start = time.process_time()
    for _ in range(steps):
        state = integ.step(state, scene.dt)
    return state.x, time.process_time() - start, scene


def bench_self_collision(out: Path, seconds: float = 3.0, repeat: int = 3) -> dict:
    """Bake the shirt with and without self-collision, alternately ``repeat`` times each
    (the machine's load changes between bakes; the fastest of each is kept): seconds, the
    crossings at the end, and the ratio of the bake times. A short bake of each first loads
    (or compiles) the kernels and is not timed."""
    out = Path(out)
    configs = {on: shirt_shot(out, on, seconds) for on in (False, True)}
    for on in (False, True):
        bake(shirt_shot(out / "warm", on, 0.6))
    result = {}
    for _ in range(repeat):
        for on in (False, True):
            x, secs, scene = bake(configs[on])
            key = "with" if on else "without"
            if key in result and result[key]["seconds"] <= secs:
                continue
            result[key] = {"seconds": secs, "vertices": scene.model.n,
                           "crossings": count_crossings(x, scene.model.mesh.triangles)}
            if on:
                sc = next(t for t in scene.model.terms if t.name == "self_contact")
                result[key].update(impulses=sc.n_impulses, zone_rounds=sc.n_zone_rounds,
                                   frozen=sc.n_frozen)
    result["ratio"] = result["with"]["seconds"] / result["without"]["seconds"]
    return result


def main(argv: list[str]) -> int:
    out = Path(argv[0]) if argv else Path("outputs/bench_shirt")
    r = bench_self_collision(out)
    for key in ("without", "with"):
        print(f"{key:>8} self-collision: {r[key]['seconds']:.2f} s CPU, {r[key]['crossings']} "
              f"crossings at the end ({r[key]['vertices']} vertices)")
    print(f"ratio {r['ratio']:.2f}; impulses {r['with']['impulses']}, impact-zone rounds "
          f"{r['with']['zone_rounds']}, frozen zones {r['with']['frozen']}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
