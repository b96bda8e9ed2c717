# The reference hanging sheet with the continuum model (solvers.fem): orthotropic StVK membrane
# plus dihedral hinge bending, moduli from the cotton preset (warp = weft = stretch).
shot: hanging_sheet_fem
fps: 24
frames: {start: 1, end: 120}
substeps: 1
gravity: [0.0, 0.0, -9.81]
integrator:
  name: backward_euler
garments:
  - name: sheet
    grid: {size: [1.0, 1.0], resolution: [33, 33], origin: [0.0, 0.0, 1.0], plane: xy}
    material:
      preset: cotton
      model: continuum
      continuum:
        damping: 0.002         # s, stiffness-proportional
    pins:
      - corner: [x_min, y_min]
      - corner: [x_max, y_min]
outputs: [npz]
