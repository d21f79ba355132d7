# --task: dt_s
# YAML reads yes as true; a boolean is not a period (it ran with 1 s)
name: paper
description: "Paper \xA7VI-D: bpp = [0.107, -0.026, 0.35 m, 20, -20, 0 deg] to bpp*\
  \ = [0.30, 0.25, 0.12 m, 0, 0, 0 deg], c*po* = [0, 0, 0.09 m, -180, 0, -180 deg]."
dt_s: yes
initial_platform_pose:
- 0.107
- -0.026
- 0.35
- 20.0
- -20.0
- 0.0
goal_platform_pose:
- 0.3
- 0.25
- 0.12
- 0.0
- 0.0
- 0.0
tag_pose_base:
- 0.3
- 0.25
- 0.0
- 0.0
- 0.0
- 0.0
desired_tag_pose_camera:
- 0.0
- 0.0
- 0.09
- -180.0
- 0.0
- -180.0
desired_tag_center:
- 0.0
- 0.0
classic:
  lambda_0: 2.0
  lambda_inf: 0.4
  slope_0: 30.0
  norm: error_l2
tracking:
  gain: 2.0
  t_full_s: 9.0
smooth:
  shape: depth
  gain: 4.0
  integral_gain: 0.0
  t_full_s: 7.0
stop:
  threshold: 0.002
  timeout_s: 60.0
