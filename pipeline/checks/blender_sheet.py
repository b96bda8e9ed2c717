"""Bake the bench's reference sheet in Blender on the equivalent physics (run by a Python
that has Blender's ``bpy`` module, not by Muslin's own: ``bpy`` pins its own numpy).

Usage: ``python blender_sheet.py SPEC.json OUT.npz``. SPEC holds ``resolution`` (vertices a
side), ``frames`` (frames 1..F are baked; frame 1 is the start), ``qualities`` (substeps a
frame) and the sheet's physics in SI units (``mass_kg``, ``stiffness``, ``damping``,
``bending_stiffness``, ``fps``, ``gravity``). OUT gets ``positions`` (len(qualities), F, n, 3)
in m, world space, in the grid's vertex order, and ``seconds`` (the bake's wall time per
quality).

The mapping (Blender's cloth time unit is one frame, its stiffness is divided by the mean
spring length, its masses are per vertex): gravity ``g · 1000 / fps²`` (Blender scales it by
0.001), tension = compression = shear stiffness ``k / fps² · h`` (h the grid spacing), spring
damping ``c / fps``, vertex mass ``mass / n``, air damping 0, angular bending (a torsion
spring on each interior edge's dihedral angle, explicit in Blender), collisions off.
"""

import json
import sys
import time

import bpy
import numpy as np


def bake(spec, quality):
    n = int(spec["resolution"])
    fps = float(spec["fps"])
    frames = int(spec["frames"])
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = int(fps)
    scene.render.fps_base = 1.0
    scene.gravity = [g * 1000.0 / fps ** 2 for g in spec["gravity"]]
    scene.frame_start, scene.frame_end = 1, frames
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=n - 1, y_subdivisions=n - 1, size=1.0,
                                    location=(0.5, 0.5, 1.0))
    obj = bpy.context.active_object
    co = np.array([v.co[:] for v in obj.data.vertices])
    ymin, xmin, xmax = co[:, 1].min(), co[:, 0].min(), co[:, 0].max()
    corners = [i for i, c in enumerate(co) if abs(c[1] - ymin) < 1e-9
               and (abs(c[0] - xmin) < 1e-9 or abs(c[0] - xmax) < 1e-9)]
    group = obj.vertex_groups.new(name="pins")
    group.add(corners, 1.0, "REPLACE")
    cloth = obj.modifiers.new("cloth", "CLOTH")
    s = cloth.settings
    h = 1.0 / (n - 1)
    s.quality = int(quality)
    s.mass = float(spec["mass_kg"]) / n ** 2
    k = float(spec["stiffness"]) / fps ** 2 * h
    s.tension_stiffness = s.compression_stiffness = s.shear_stiffness = k
    c = float(spec["damping"]) / fps
    s.tension_damping = s.compression_damping = s.shear_damping = c
    s.air_damping = 0.0
    s.bending_model = "ANGULAR"
    s.bending_stiffness = float(spec["bending_stiffness"])
    s.bending_damping = 0.0
    s.vertex_group_mass = "pins"
    cloth.collision_settings.use_collision = False
    cloth.collision_settings.use_self_collision = False
    cache = cloth.point_cache
    cache.frame_start, cache.frame_end = 1, frames
    t0 = time.perf_counter()
    with bpy.context.temp_override(scene=scene, active_object=obj, object=obj,
                                   point_cache=cache):
        bpy.ops.ptcache.bake(bake=True)
    seconds = time.perf_counter() - t0
    out = []
    matrix = np.array(obj.matrix_world)
    for f in range(1, frames + 1):
        scene.frame_set(f)
        ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
        mesh = ev.to_mesh()
        local = np.array([v.co[:] for v in mesh.vertices])
        ev.to_mesh_clear()
        out.append(local @ matrix[:3, :3].T + matrix[:3, 3])
    return np.array(out), seconds


def main(spec_path, out_path):
    with open(spec_path) as fh:
        spec = json.load(fh)
    positions, seconds = [], []
    for q in spec["qualities"]:
        p, t = bake(spec, q)
        positions.append(p)
        seconds.append(t)
    np.savez(out_path, positions=np.array(positions), seconds=np.array(seconds),
             qualities=np.array(spec["qualities"]))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
