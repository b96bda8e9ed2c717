# A flag on its pole (the x_min edge), in gusting wind.
shot: flag
fps: 24
frames: {start: 1, end: 96}
substeps: 2
gravity: [0, 0, -9.81]
air_drag: 0.05                    # kg/(m^2 s)
integrator: {name: backward_euler}
garments:
  - name: flag
    grid: {size: [1.5, 1.0], resolution: [31, 21], origin: [0, 0, 2], plane: xz}
    # heavy flag cotton (bunting): bending rigidity 3e-4 N*m, KES B ~3 gf cm^2/cm; shirting
    # cotton's 1e-5 cannot hold off the wind's short-wave flutter at this grid spacing
    material: {preset: cotton, moduli: {bend: 3.0e-4}}
    pins:
      - edge: x_min
wind:
  direction: [1, 0.3, 0]
  speed: {keys: [[1, 0.0], [24, 8.0], [96, 5.0]], interpolation: smooth}   # m/s keyed by frame
  gusts: {amplitude: 2.0, period: 1.5, seed: 7}
  drag: 0.5                       # kg/(m^2 s)
outputs: [npz, usd, rerun]
