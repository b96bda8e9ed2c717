"""Open a shot's USD and PC2 caches in Blender (the `bpy` module) and compare the vertices
Blender evaluates at several frames with the shot's NPZ cache.

Run with a Python that has bpy (`pip install bpy`, Python 3.11):
    python tests/clients/blender_check.py OUT_DIR SHOT
Prints one line per check and exits 1 if any deviates by more than float32 round-off.
"""

import sys

import bpy
import numpy as np

out, shot = sys.argv[1], sys.argv[2]
base = f"{out}/{shot}/{shot}"
cache = np.load(f"{base}.npz")
positions, frames = cache["positions"], list(cache["frames"])
checks = sorted({frames[0], frames[len(frames) // 2], frames[-1]})
failed = False


def evaluated(obj, frame):
    bpy.context.scene.frame_set(int(frame))
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()
    co = np.empty(len(me.vertices) * 3)
    me.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    world = np.array(ev.matrix_world)
    return (world @ np.c_[co.reshape(-1, 3), np.ones(len(co) // 3)].T).T[:, :3]


def compare(kind, obj):
    global failed
    for f in checks:
        dev = float(np.abs(evaluated(obj, f) - positions[frames.index(f)]).max())
        ok = dev < 1e-6   # float32 storage of metre-scale positions
        failed |= not ok
        print(f"{kind} frame {f}: max |blender - npz| = {dev:.3g} m {'ok' if ok else 'MISMATCH'}")


bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.wm.usd_import(filepath=f"{base}.usdc")
mesh = next(o for o in bpy.context.scene.objects if o.type == "MESH")
scene = bpy.context.scene
print(f"USD: object {mesh.name}, modifiers {[m.type for m in mesh.modifiers]}, "
      f"frames {scene.frame_start}-{scene.frame_end} at {scene.render.fps} fps")
compare("USD", mesh)

bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.wm.obj_import(filepath=f"{base}_rest.obj", forward_axis="Y", up_axis="Z")
mesh = next(o for o in bpy.context.scene.objects if o.type == "MESH")
mod = mesh.modifiers.new("cache", "MESH_CACHE")
mod.cache_format = "PC2"
mod.filepath = f"{base}.pc2"
mod.frame_start = frames[0]
compare("PC2", mesh)
sys.exit(1 if failed else 0)
