# Two flat panels sewn into a tube around a bar: the loose edges of the mesh pull the panels'
# sides together (zero-length stitches, at most 0.5 N each, closing at about 1 m/s), the seams close within a second and
# the tube hangs on the bar as cloth, its seams bending like the panels.
shot: sewn_tube
fps: 24
frames: {start: 1, end: 36}
substeps: 4
garments:
  - name: tube
    mesh: {path: meshes/sewn_tube_panels.obj}
    material: {preset: cotton}
    sewing:
      stiffness: 5000        # N/m per stitch
      max_force: 0.5         # N per stitch
      damping: 0.5           # N s/m: seams close at about 1 m/s
      seams: [{loose_edges: true}]
colliders:
  - {name: bar, type: capsule, a: [-0.3, 0, 1], b: [0.3, 0, 1], radius: 0.08, thickness: 0.005,
     friction: 0.4}
outputs: [npz, usd, pc2]
