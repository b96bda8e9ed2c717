# The reference scene: a 1 m x 1 m sheet hanging from the two corners of one edge.
shot: hanging_sheet
fps: 24
frames: {start: 1, end: 120}
substeps: 1                       # solver steps per frame
gravity: [0, 0, -9.81]
integrator: {name: backward_euler}
garments:
  - name: sheet
    grid: {size: [1.0, 1.0], resolution: [33, 33], origin: [0, 0, 1]}   # xy plane; vertex j*nx+i
    material:
      mass: 0.1                   # kg in all
      springs:
        structural: {stiffness: 1000, damping: 0.001}   # N/m, N*s/m per spring
        shear:      {stiffness: 1000, damping: 0.001}
        bend:       {stiffness: 100,  damping: 0.001}
    pins:
      - corner: [x_min, y_min]
      - corner: [x_max, y_min]
outputs: [npz, usd, pc2, rerun]
