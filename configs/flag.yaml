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
    material: cotton
    pins:
      - edge: x_min
wind:
  direction: [1, 0.3, 0]
  speed: {keys: [[1, 0.0], [24, 8.0], [96, 5.0]], interpolation: smooth}   # m/s keyed by frame
  gusts: {amplitude: 2.0, period: 1.5, seed: 7}
  drag: 0.5                       # kg/(m^2 s)
outputs: [npz, usd, rerun]
