# --perturbation: duplicate key 'rotation_deg' (lines 5 and 6)
name: p
initial_pose:
  translation_m: 0.1
  rotation_deg: 5.0
  rotation_deg: 50.0
