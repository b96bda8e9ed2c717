# A tablecloth dropped onto a table (a box) and draping over its edges; a floor below.
# Contact: penalty layer of `thickness` per collider, stiffness m/dt^2 per vertex by default,
# Coulomb friction `friction` (see pipeline/colliders.py and solvers/collisions.py).
shot: tablecloth
fps: 24
frames: {start: 1, end: 60}
substeps: 4
integrator: {name: backward_euler}
garments:
  - name: cloth
    grid: {size: [1.4, 1.0], resolution: [29, 21], origin: [-0.7, -0.5, 0.9]}
    material:
      density: 0.2                # kg/m^2
      springs:
        structural: {stiffness: 2000, damping: 0.01}
        shear:      {stiffness: 500,  damping: 0.01}
        bend:       {stiffness: 5,    damping: 0.005}
colliders:
  - {name: table, type: box, center: [0, 0, 0.7], size: [0.9, 0.6, 0.1], thickness: 0.01,
     friction: 0.4}
  - {name: floor, type: plane, point: [0, 0, 0], normal: [0, 0, 1], friction: 0.5}
air_drag: 0.05
outputs: [npz, usd, rerun, preview]
