# Stiff cloth (1e6 N/m springs) at one implicit step per frame: stays stable and inextensible.
shot: stiff_sheet
fps: 24
frames: {start: 1, end: 120}
substeps: 1
integrator: {name: backward_euler, strain_limit: 0.03}   # near-inextensible: limit stretch to 3 %
garments:
  - name: sheet
    grid: {size: [1.0, 1.0], resolution: [33, 33], origin: [0, 0, 1]}
    material:
      mass: 0.1
      springs:
        structural: {stiffness: 1.0e6, damping: 0.001}
        shear:      {stiffness: 1.0e6, damping: 0.001}
        bend:       {stiffness: 1.0e5, damping: 0.001}
    pins:
      - corner: [x_min, y_min]
      - corner: [x_max, y_min]
outputs: [npz]
