# Base shot of `muslin study stability`: the reference hanging sheet, smaller (0.5 m, 11 x 11
# vertices) so the whole sweep runs in minutes. The study overrides the spring stiffness
# (structural = shear = k, bend = k/10) and runs every integrator at several steps; the
# integrator options are each method's production defaults (strain limit 0.1 on the linearized
# and Newton implicit methods, off for projective), except those set in `integrator:`, which
# apply to every method that takes them: Newton capped at 8 iterations per step so that stiff
# cases stay affordable. `name` only says which method's options the section is checked against.
shot: study_stability
fps: 24
frames: {start: 1, end: 13}
substeps: 1
gravity: [0, 0, -9.81]
integrator: {name: implicit_euler_newton, max_newton_iterations: 8}
monitor: {max_strain: 1.0, max_speed: 100.0}
garments:
  - name: sheet
    grid: {size: [0.5, 0.5], resolution: [11, 11], origin: [0, 0, 1]}
    material:
      density: 0.1                # kg/m^2
      springs:
        structural: {stiffness: 1000, damping: 0.001}   # N/m, N*s/m
        shear:      {stiffness: 1000, damping: 0.001}
        bend:       {stiffness: 100,  damping: 0.001}
    pins:
      - corner: [x_min, y_min]
      - corner: [x_max, y_min]
outputs: [npz]
