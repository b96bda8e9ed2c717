# A character turning in a T-shirt. The body (configs/assets/character.usdc, made by
# `python -m pipeline.checks.character configs/assets`) is a flattened torso capsule and two
# arm capsules whose points are time-sampled every other frame: the arms rise 25 degrees and
# the body turns 50 degrees about z over frames 1-36. The shirt's shoulder seams and collar
# are attached to the body (bound at frame 1, carried by the animation); the rest is pushed
# by the moving body (a deforming mesh collider) and kept off itself by self-collision.
shot: character_turn
fps: 24
frames: {start: 1, end: 48}
substeps: 3
integrator: {name: backward_euler}
air_drag: 0.05
garments:
  - name: shirt
    mesh: {path: assets/character_shirt.obj}
    material: {preset: cotton}
    attachments:
      - collider: body
        box: {min: [-0.27, -0.2, 1.59], max: [0.27, 0.2, 1.61]}
colliders:
  - {name: body, type: mesh, path: assets/character.usdc, thickness: 0.01, friction: 0.5}
contact:
  self_collision: {thickness: 0.005, friction: 0.3}
outputs: [npz, usd]
