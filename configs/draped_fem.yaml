# A horizontal wool sheet held at three points (two far corners and the middle of the near
# edge) drapes into folds; bending plasticity lets the folds set as creases.
shot: draped_fem
fps: 24
frames: {start: 1, end: 120}
substeps: 1
gravity: [0.0, 0.0, -9.81]
air_drag: 0.05
integrator:
  name: backward_euler
garments:
  - name: sheet
    grid: {size: [1.0, 1.0], resolution: [33, 33], origin: [0.0, 0.0, 1.0], plane: xy}
    material:
      preset: wool
      model: continuum
      continuum:
        warp: 1200.0           # N/m, warp stiffer than weft as in most wovens
        weft: 800.0            # N/m
        poisson: 0.2
        damping: 0.002         # s
        plasticity: {yield_angle: 0.6, rate: 0.5}   # rad, 1/s
    pins:
      - corner: [x_min, y_max]
      - corner: [x_max, y_max]
      - indices: [16]          # middle of the y_min edge: vertex (16, 0)
outputs: [npz]
