# --perturbation: initial_pose.rotation_deg
name: p
initial_pose:
  rotation_deg: 180.001
