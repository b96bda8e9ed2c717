# A curtain hanging from seven rail hooks (every 4th vertex of the top edge). Between frames
# 12 and 72 the hooks slide toward the wall, bunching the curtain open (hook spacing 0.2 m -> 0.08 m); alternate hooks move 4 cm
# in front of and behind the rail line, so the cloth folds into pleats instead of squashing flat.
shot: curtain
fps: 24
frames: {start: 1, end: 96}
substeps: 1
integrator: {name: backward_euler}
garments:
  - name: curtain
    grid: {size: [1.2, 1.6], resolution: [25, 33], origin: [0, 0, 0.2], plane: xz}
    material:
      density: 0.2                # kg/m^2
      springs:
        structural: {stiffness: 2000, damping: 0.002}
        shear:      {stiffness: 500,  damping: 0.002}
        bend:       {stiffness: 20,   damping: 0.002}
    pins:
      - indices: [800]        # hook at the wall, fixed
      - indices: [804]
        motion: {translate: {keys: [[12, [0, 0, 0]], [72, [-0.12, 0.04, 0]]], interpolation: smooth}}
      - indices: [808]
        motion: {translate: {keys: [[12, [0, 0, 0]], [72, [-0.24, -0.04, 0]]], interpolation: smooth}}
      - indices: [812]
        motion: {translate: {keys: [[12, [0, 0, 0]], [72, [-0.36, 0.04, 0]]], interpolation: smooth}}
      - indices: [816]
        motion: {translate: {keys: [[12, [0, 0, 0]], [72, [-0.48, -0.04, 0]]], interpolation: smooth}}
      - indices: [820]
        motion: {translate: {keys: [[12, [0, 0, 0]], [72, [-0.60, 0.04, 0]]], interpolation: smooth}}
      - indices: [824]
        motion: {translate: {keys: [[12, [0, 0, 0]], [72, [-0.72, -0.04, 0]]], interpolation: smooth}}
outputs: [npz, pc2]
