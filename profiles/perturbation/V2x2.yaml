name: V2x2
description: >-
  Twice the magnitudes of the paper's set V2 (same axes): initial pose
  estimate off by 0.26 m and 19 deg, camera pose off by 0.10 m along y and
  25 deg, every exit and anchor point off by 0.01 m in a random direction
  (drawn from the run's seed). Beyond the paper: a robustness margin.
initial_pose:
  translation_m: 0.26
  translation_axis: [-0.57, -0.52, 0.63]
  rotation_deg: 19.0
  rotation_axis: [-0.52, 0.85, -0.04]
hand_eye:
  translation_m: 0.10
  translation_axis: [0.0, 1.0, 0.0]
  rotation_deg: 25.0
  rotation_axis: [0.78, -0.51, -0.35]
geometry:
  exit_point_m: 0.01
  anchor_point_m: 0.01
