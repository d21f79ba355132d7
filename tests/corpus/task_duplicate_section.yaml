# --task: duplicate key 'stop'
# The experiment of Zake et al. (RA-L 2020) §VI-D: from the initial platform
# pose to the camera 9 cm above the tag, looking straight down at it.
name: paper
description: >-
  Paper §VI-D: bpp = [0.107, -0.026, 0.35 m, 20, -20, 0 deg] to
  bpp* = [0.30, 0.25, 0.12 m, 0, 0, 0 deg], c*po* = [0, 0, 0.09 m, -180, 0, -180 deg].
dt_s: 0.05
initial_platform_pose: [0.107, -0.026, 0.35, 20.0, -20.0, 0.0]
goal_platform_pose: [0.30, 0.25, 0.12, 0.0, 0.0, 0.0]
# tag on the floor below the goal, axes along the base's (with the acrobot
# hand-eye this makes bpp* the pose where the camera sees c*po*)
tag_pose_base: [0.30, 0.25, 0.0, 0.0, 0.0, 0.0]
desired_tag_pose_camera: [0.0, 0.0, 0.09, -180.0, 0.0, -180.0]
desired_tag_center: [0.0, 0.0]
classic:
  lambda_0: 2.0
  lambda_inf: 0.4
  slope_0: 30.0
  norm: error_l2
tracking:
  gain: 2.0
  # the paper sets t_full to the classic run's execution time; the classic
  # controller takes 8.8 s under V1 and V2 in the acrobot simulation
  t_full_s: 9.0
stop:
  threshold: 0.002
  timeout_s: 60.0
stop:
  threshold: 0.5
  timeout_s: 1.0
