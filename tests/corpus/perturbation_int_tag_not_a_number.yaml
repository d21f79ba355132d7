# --perturbation: cannot read int value
name: p
initial_pose:
  translation_m: !!int abc
