# A shirt from GarmentCode's sewing pattern (configs/patterns, MIT), its eight flat panels placed
# around the SMPL-based average female body (configs/bodies, CC BY 4.0): 18 stitches sew the
# side, shoulder, sleeve and centre seams closed and the shirt settles on the shoulders.
shot: shirt
fps: 24
frames: {start: 1, end: 24}
substeps: 4
garments:
  - name: shirt
    pattern: {path: patterns/shirt_mean_specification.json, edge_length: 0.04}
    material: {preset: cotton}
    sewing:
      stiffness: 5000        # N/m per stitch
      max_force: 1.0         # N per stitch
      damping: 0.1           # N s/m: seams close at about 10 m/s
colliders:
  # scaled to 95 %: the pattern was drafted for GarmentCode's own mean body, slimmer than this.
  # friction 0.2 while the seams close: the stitches pull the panels tight around the body,
  # and at 0.5 its friction holds them there (wrapped cloth: the capstan effect), leaving
  # seams 4-23 mm open after the 24 frames
  - {name: body, type: mesh, path: bodies/f_smpl_average_A40.obj, up_axis: Y, scale: 0.95,
     thickness: 0.005, friction: 0.2}
outputs: [npz, usd]
