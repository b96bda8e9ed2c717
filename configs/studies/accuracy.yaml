# Default shot of `muslin study accuracy`: a small, soft 5 x 5 sheet hanging in its own
# (vertical) plane from its two top corners. Released from rest it sags (about 8 cm) and sways
# smoothly without folding over the study's 1 s horizon. Its springs are soft and damped
# (k_d / k <= 1/200 s), so explicit Euler is stable from 8 substeps (1/192 s) on and every
# explicit method is in its asymptotic regime at the fine steps.
# Integrator options are each method's production defaults, except strain_limit, which the
# study sets to 0 for every method that takes it: the projection is not part of the ODE the
# reference solves. Options set in `integrator:` apply to every method that takes them.
shot: study_accuracy
fps: 24
frames: {start: 1, end: 25}
substeps: 1
gravity: [0, 0, -9.81]
air_drag: 0.05                   # kg/(m^2 s)
integrator: {name: rk4}
garments:
  - name: sheet
    grid: {size: [0.4, 0.4], resolution: [5, 5], origin: [0, 0, 1], plane: xz}
    material:
      density: 0.2               # kg/m^2
      springs:
        structural: {stiffness: 2.0, damping: 0.01}   # N/m
        shear:      {stiffness: 0.5, damping: 0.01}
        bend:       {stiffness: 0.1, damping: 0.01}
    pins:
      - corner: [x_min, y_max]
      - corner: [x_max, y_max]
outputs: [npz]
