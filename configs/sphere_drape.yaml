# A square sheet dropped onto a sphere; it wraps the top and its corners fall free.
shot: sphere_drape
fps: 24
frames: {start: 1, end: 48}
substeps: 4
integrator: {name: backward_euler}
garments:
  - name: sheet
    grid: {size: [1.0, 1.0], resolution: [25, 25], origin: [-0.5, -0.5, 0.6]}
    material:
      density: 0.15
      springs:
        structural: {stiffness: 1500, damping: 0.01}
        shear:      {stiffness: 400,  damping: 0.01}
        bend:       {stiffness: 2,    damping: 0.005}
colliders:
  - {name: ball, type: sphere, center: [0, 0, 0.3], radius: 0.25, thickness: 0.008,
     friction: 0.3}
outputs: [npz, usd, rerun, preview]
